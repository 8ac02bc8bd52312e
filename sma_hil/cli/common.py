"""What the commands share: the parser that errs in one line, option types, the bus options,
the help texts and the end of a reader (``| head``)."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from typing import NoReturn

from .. import config

#: A command's parser made (``sub.add_parser`` of the command line's subcommands).
NewParser = Callable[..., argparse.ArgumentParser]


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line and exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def positive_float(text: str) -> float:
    """An option's value that must be a number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0: {text!r}")
    return value


def load_config(args: argparse.Namespace) -> config.Config:
    """The configuration ``--config`` names (the defaults without)."""
    return config.load(args.config)


def add_bus_options(p: argparse.ArgumentParser, default: str) -> None:
    """python-can's -i/-c/-b, and --can-config for its own configuration."""
    g = p.add_argument_group(f"bus (python-can conventions; default: {default})")
    g.add_argument("-i", "--interface", help="python-can interface (socketcan, slcan, ...)")
    g.add_argument("-c", "--channel", help="channel (can0, vcan0, /dev/ttyACM0, /dev/pts/N, ...)")
    g.add_argument("-b", "--bitrate", type=int, help="bitrate in bit/s")
    g.add_argument("--can-config", action="store_true",
                   help="take the bus from python-can's own configuration (CAN_INTERFACE, "
                        "CAN_CHANNEL, ~/.canrc), which is otherwise never used")


PROFILES_HELP = """\
voltage profiles (--profile), effective volts:
  constant:volts=V
  switching-step[:high=9,low=6,t_high=10,t_low=20]   high V until t_high s, low until t_low, 0 V
  sinusoid[:amplitude=10,omega=0.5,offset=0]         |offset + amplitude sin(omega t)|
  csv:path=FILE                                      columns t_s, voltage_V
  ident[:high=8.2,low=7.2,seed=0]                    the identification input (60 s)
"""
REFERENCES_HELP = """\
angle references (--reference, with --controller pid), rad:
  step:theta=R[,t=S]   constant:theta=R   sinusoid:amplitude=R,omega=W[,offset=R]
  csv:path=FILE        columns t_s, theta_rad
"""
FAULTS_HELP = """\
faults (--faults key=value,...; rates per sample, seeded):
  drop=R delay=R[,delay_periods=N] duplicate=R reorder=R corrupt=R replay=R[,replay_age=N]
  spike=R[,spike_counts=N] stuck_at_s=T[,stuck_for_s=D] slip_at_s=T[,slip_counts=N]
  sag_at_s=T[,sag_for_s=D,sag_V=V] cmd_drop=R stop_after=N seed=S
"""


def stdout_gone() -> None:
    """The reader of stdout went away: nothing more can be printed there, and Python's own
    flush at exit would fail again; stdout goes to /dev/null."""
    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
