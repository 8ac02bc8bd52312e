"""``sma-hil study``: many runs from a study file, on Dask."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from ..errors import InputError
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


def out_dir(given: str | None, name: str) -> Path:
    """The study's directory (``--out``, default runs/study-NAME), created if it is not there;
    :class:`InputError` (one line) where it cannot be."""
    target = Path(given) if given else Path("runs") / f"study-{name}"
    if not target.parent.is_dir() and given:
        raise InputError(f"--out {target}: the directory {target.parent} does not exist")
    if target.exists() and not target.is_dir():
        raise InputError(f"--out {target} is not a directory")
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--out {target}: cannot create it: {exc.strerror or exc}") from None
    if not os.access(target, os.W_OK | os.X_OK):
        raise InputError(f"--out {target}: the directory is not writable")
    return target


def run(args: argparse.Namespace) -> int:
    """Run the study file and print what it did; 0 when every cell is in the table, 1 when
    some failed."""
    from ..studies import runner, spec

    study = spec.load(args.file)
    if args.scheduler is not None and args.workers is not None:
        raise InputError("--workers sizes the local cluster; a --scheduler's workers are its own")
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers must be at least 1 (got {args.workers})")
    target = out_dir(args.out, study.name)
    outcome = runner.execute(study, target, scheduler=args.scheduler, workers=args.workers,
                             out=sys.stderr)
    rate = outcome.ran / outcome.elapsed_s if outcome.elapsed_s > 0 else 0.0
    retried = "not known" if outcome.retried is None else str(outcome.retried)
    print(f"study {study.name}: ran {outcome.ran} cells in {outcome.elapsed_s:.1f} s "
          f"({rate:.2f} cells/s); {outcome.skipped} were in the table already; "
          f"{retried} re-run after their worker died; {len(outcome.failed)} failed")
    for cell, why in outcome.failed[:5]:
        print(f"  failed: {' / '.join(cell.key())}: {why}")
    print(f"wrote {', '.join(str(p) for p in outcome.wrote)}")
    return outcome.exit_code
