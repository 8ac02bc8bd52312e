"""``sma-hil export``: a run's log for the lab's other tools."""

from __future__ import annotations

import argparse
import sys

from .common import NewParser


def add(new: NewParser) -> None:
    p = new("export", help="a run's log for other tools: CAN frames or signals")
    p.add_argument("file", metavar="LOG.mcap", help="the log")
    p.add_argument("--to", required=True, metavar="FILE",
                   help="FILE.log (candump), .asc, .blf, .mf4: the CAN frames; "
                        "FILE.csv, .parquet: the signals and events")
    p.add_argument("--force", action="store_true",
                   help="overwrite an existing --to file (never the input)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..log import export

    result = export.export(args.file, args.to, force=args.force, progress=sys.stderr.isatty())
    if result.recovery is not None:
        print(f"sma-hil export: warning: {args.file}: {result.recovery}", file=sys.stderr)
    print(f"wrote {result.rows} {result.what} to {result.path}", file=sys.stderr)
    return 0
