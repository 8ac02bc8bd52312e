"""``sma-hil review``: a run's summary, as a table or JSON, and its figure."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .. import outputs
from .common import NewParser


def add(new: NewParser) -> None:
    p = new("review", help="summarise (and plot) a run's MCAP log")
    p.add_argument("file", metavar="FILE.mcap", help="the log")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--plot", metavar="FILE.png", help="also draw the review figure")
    p.add_argument("--force", action="store_true", help="overwrite an existing --plot file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..log import reader, review

    if args.plot:
        outputs.check(args.plot, "{plot}", force=args.force, inputs=(args.file,))
    log = reader.read_log(args.file, progress=sys.stderr.isatty())
    if log.recovery is not None:
        print(f"sma-hil review: warning: {args.file}: {log.recovery.describe()}",
              file=sys.stderr)
    figures = review.summarize(log)
    if args.plot:
        from ..log.plot import plot

        plot(log, figures, args.plot)
        print(f"wrote {args.plot}", file=sys.stderr)
    if args.json:
        print(json.dumps(figures, indent=2))
    else:
        outputs.console().print(review.table(figures, Path(args.file).name))
    return 0
