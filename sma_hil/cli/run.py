"""``sma-hil run``: the real-time loop (default: the embedded emulated rig), its live status
line on a terminal, and the summary at the end."""

from __future__ import annotations

import argparse
import sys
import threading
from typing import TextIO

from .. import api, outputs
from ..errors import InputError
from ..runtime.session import RunOutcome
from ..runtime.stats import Status
from .common import (
    FAULTS_HELP,
    PROFILES_HELP,
    REFERENCES_HELP,
    NewParser,
    add_bus_options,
    load_config,
    positive_float,
    stdout_gone,
)


def add(new: NewParser) -> None:
    from ..log.live import DEFAULT_ADDRESS

    p = new("run", help="the real-time loop (default: the embedded emulated rig)",
                       epilog=PROFILES_HELP + REFERENCES_HELP + FAULTS_HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_bus_options(p, "the embedded emulated rig; a real bus only when named")
    p.add_argument("--embedded", action="store_true",
                   help="the embedded emulated rig, whatever bus the --config file names")
    p.add_argument("--config", metavar="F", help="TOML configuration file")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--profile", metavar="P", help="open-loop voltage profile")
    src.add_argument("--controller", choices=("none", "pid"), help="closed-loop controller")
    p.add_argument("--reference", metavar="R", help="angle reference profile for --controller")
    p.add_argument("--duration", type=positive_float, metavar="S", help="seconds")
    p.add_argument("--rate", type=positive_float, metavar="HZ", help="sample rate, 100-2000 Hz")
    p.add_argument("--estimator", choices=("paper", "coupled"), help="state estimator")
    p.add_argument("--lockstep", action="store_true",
                   help="deterministic, faster than real time (the rig advances per command)")
    p.add_argument("--log", metavar="FILE.mcap", help="log file (default: runs/<time>.mcap)")
    p.add_argument("--faults", metavar="SPEC",
                   help="faults for the embedded emulated rig (below)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --log file")
    p.add_argument("-q", "--quiet", action="store_true", help="no live status line")
    p.add_argument("--live", nargs="?", const=DEFAULT_ADDRESS, dest="live_view",
                   metavar="HOST:PORT",
                   help="serve the run over the Foxglove WebSocket protocol (default "
                        f"{DEFAULT_ADDRESS}: this machine only; another host only when named)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    err = sys.stderr
    watch = None if args.quiet or not err.isatty() else \
        (lambda status, duration_s: StatusLine(status, duration_s, err))
    outcome = api.run(
        load_config(args), controller=args.controller, log=args.log, out=err, watch=watch,
        interface=args.interface,
        channel=args.channel, bitrate=args.bitrate, profile=args.profile,
        reference=args.reference, duration_s=args.duration, rate_Hz=args.rate,
        estimator=args.estimator, lockstep=args.lockstep, faults=args.faults, force=args.force,
        can_config=args.can_config, embedded=args.embedded, live_view=args.live_view)
    try:
        print_summary(outcome, sys.stdout)
        sys.stdout.flush()
    except BrokenPipeError:          # `| head`: the run's outcome stands
        stdout_gone()
    return outcome.exit_code


class StatusLine:
    """A live status line on a terminal, from its own thread (never on the cycle)."""

    def __init__(self, status: Status, duration_s: float, out: TextIO,
                 every_s: float = 0.2) -> None:
        self.status, self.duration_s, self.out, self.every_s = status, duration_s, out, every_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sma-hil-status", daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            s = self.status
            self.out.write(f"\r t {s.t_s:7.2f} / {self.duration_s:g} s  "
                           f"theta {s.theta_rad:+.4f} rad  "
                           f"V {s.volts:5.2f}  T_est {s.temp_C:6.1f} C  "
                           f"misses {s.misses} (late arrivals {s.late_arrivals})  "
                           f"cycles {s.cycles} ")
            self.out.flush()

    def __enter__(self) -> StatusLine:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.out.write("\r" + " " * 100 + "\r")
        self.out.flush()


def print_summary(outcome: RunOutcome, out: TextIO) -> None:
    """The end-of-run summary: how it ended, then the log's review (the same figures as
    ``sma-hil review``, estimate-against-truth RMS included when the rig is emulated). The
    figures are the ones the recorder's writer kept as it wrote the file; only when it could
    not (the log is incomplete) is the file read back for them."""
    from ..log import reader, review

    console = outputs.console(out, highlight=False)
    s = outcome.stats
    console.print(f"[bold]sma-hil run {outcome.reason}[/bold] after {s.cycles} cycles "
                  f"(exit code {outcome.exit_code}); bus: {outcome.bus}")
    if outcome.log_error:
        console.print(f"[bold red]the log is incomplete: the recorder stopped "
                      f"({outcome.log_error})[/bold red]; {outcome.log_path} holds what it wrote "
                      "before")
    figures = outcome.figures
    if figures is None:
        try:
            figures = review.summarize(reader.read_log(outcome.log_path))
        except InputError as exc:  # a recorder that stopped before its first chunk
            console.print(f"[red]no review: {exc}[/red]")
            return
    if figures["events"].get("safe_stop_failed"):
        left = "the final 0 V could not be sent: the rig's own watchdog drives 0 V"
    else:
        left = "the rig was left at 0 V"
    if outcome.trip:
        console.print(f"[bold red]safety trip: {outcome.trip}[/bold red]: {outcome.trip_detail}; "
                      f"{left}")
    console.print(review.table(figures, outcome.log_path.name))
    console.print(f"log: {outcome.log_path}")
