"""``sma-hil replay``: an estimator re-run offline over a run's log."""

from __future__ import annotations

import argparse
import sys

from .. import outputs
from .common import NewParser


def add(new: NewParser) -> None:
    p = new("replay", help="re-run an estimator offline over a run's log")
    p.add_argument("file", metavar="FILE.mcap", help="the log")
    p.add_argument("--estimator", choices=("paper", "coupled"),
                   help="the estimator to replay (default: the run's)")
    p.add_argument("--out", metavar="FILE.mcap", help="write a log with the replayed estimates")
    p.add_argument("--force", action="store_true",
                   help="overwrite an existing --out file (never the input)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..log import reader, replay

    if args.out:                    # bad output is bad input: before any work or output
        replay.check_out(args.out, args.file, force=args.force)
    progress = sys.stderr.isatty()
    log = reader.read_log(args.file, progress=progress)
    if log.recovery is not None:
        print(f"sma-hil replay: warning: {log.recovery.describe()}", file=sys.stderr)
    result = replay.replay(log, args.estimator, progress=progress)
    outputs.console(highlight=False).print(replay.table(result, log))
    if args.out:
        replay.write(result, log, args.out)
        print(f"wrote {args.out}")
    return 0
