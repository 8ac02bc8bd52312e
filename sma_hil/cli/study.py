"""``sma-hil study``: many runs from a study file, on Dask."""

from __future__ import annotations

import argparse

from .common import NewParser


def add(new: NewParser) -> None:
    p = new("study", help="many runs from a study file, on Dask (resumable)")
    p.add_argument("file", metavar="FILE.toml", help="the study file (see studies/)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="a running Dask scheduler (default: a local cluster of processes)")
    p.add_argument("--workers", type=int, metavar="N",
                   help="worker processes of the local cluster (default: one per CPU)")
    p.add_argument("--out", metavar="DIR",
                   help="the table's directory, resumed if it holds one "
                        "(default: runs/study-NAME)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .. import study

    return study.main(args.file, scheduler=args.scheduler, workers=args.workers,
                      out_dir=args.out)
