"""``sma-hil identify``: the plant's parameters fitted to logs."""

from __future__ import annotations

import argparse

from .common import NewParser


def add(new: NewParser) -> None:
    p = new("identify", help="fit the plant's parameters to logs (docs/IDENTIFY.md)")
    p.add_argument("logs", nargs="+", metavar="LOG.mcap", help="the logs (e.g. of --profile ident)")
    p.add_argument("--params", metavar="NAME,...",
                   help="the parameters to fit (default: h0,h2,A_s,A_f,M_s,M_f,k_s)")
    p.add_argument("--out", metavar="FILE.toml",
                   help="write the configuration with the fitted values (for run --config)")
    p.add_argument("--plot", metavar="FILE.png", help="draw the encoder against the fit")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--starts", type=int, default=3, metavar="N",
                   help="least-squares starts (default 3)")
    p.add_argument("--jobs", type=int, metavar="N",
                   help="worker processes for the finite differences (default: one per CPU)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="evaluate on a running Dask scheduler's workers instead (as study's)")
    p.add_argument("--force", action="store_true",
                   help="overwrite existing --out / --plot files (never an input)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .. import identify

    return identify.main(args.logs, args.params, args.out, args.plot, args.json, args.force,
                         starts=args.starts, jobs=args.jobs, scheduler=args.scheduler)
