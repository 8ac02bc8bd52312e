"""The ``sma-hil`` command line: one module per command, each a thin layer over library
functions the tests call too. This package is the only code that prints to the terminal or
exits.

Bad input (an unknown option, a malformed or out-of-range configuration, a bad profile, a
missing file) prints one line to stderr and exits with code 2, never a traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from .. import __version__, outputs
from ..errors import InputError
from . import config, emulate, export, identify, replay, review, run, simulate, study
from .common import Parser, stdout_gone

#: the commands, in the order ``sma-hil --help`` lists them
COMMANDS = (config, simulate, run, emulate, review, replay, study, export, identify)


def build_parser() -> Parser:
    """The full argument parser (also used by tests and the README's usage)."""
    parser = Parser(prog="sma-hil", description="The sma-hil command line: the real-time loop, "
                    "the emulated rig, logs, studies and identification.")
    parser.add_argument("--version", action="version", version=f"sma-hil {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for command in COMMANDS:
        command.add(sub.add_parser)
    return parser


def _named(argv: Sequence[str]) -> str | None:
    """The command ``argv`` names (its first word that is one), before it is parsed."""
    names = {command.__name__.rsplit(".", 1)[-1] for command in COMMANDS}
    return next((word for word in argv if word in names), None)


def _who(command: str) -> str:
    """The start of a message line: ``sma-hil COMMAND`` (``sma-hil`` before one is known)."""
    return f"sma-hil {command}" if command else "sma-hil"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code.

    SIGINT and SIGTERM end a command with one line and 128 + the signal (a run's loop handles
    them itself and stops at 0 V); an output file is then not left half-written. One that
    comes while the command line is still being read names the command and says so. A
    reader that closes our stdout early (``| head``) is not an error of the command. Bare
    ``sma-hil`` prints the usage and exits with code 2.
    """
    words = sys.argv[1:] if argv is None else list(argv)
    command, started = _named(words) or "", False
    try:
        with outputs.raise_on_signals():
            parser = build_parser()
            if not words:
                parser.print_usage(sys.stderr)
                print("sma-hil: name a command (sma-hil --help lists them)", file=sys.stderr)
                return 2
            args = parser.parse_args(words)
            command, started = args.command, True
            return int(args.func(args))
    except InputError as exc:
        text = exc.for_cli()    # the library names its command too: said once
        print(f"{_who(command)}: {text.removeprefix(f'{command}: ')}", file=sys.stderr)
        return 2
    except outputs.Interrupted as exc:
        during = "" if started else " during start-up"
        print(f"{_who(command)}: interrupted by {exc}{during}", file=sys.stderr)
        return 128 + exc.signum
    except BrokenPipeError:
        stdout_gone()
        return 0
