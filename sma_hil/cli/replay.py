"""``sma-hil replay``: an estimator re-run offline over a run's log."""

from __future__ import annotations

import argparse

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
    from ..log import replay

    return replay.main(args.file, args.estimator, args.out, force=args.force)
