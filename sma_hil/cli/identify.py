"""``sma-hil identify``: the plant's parameters fitted to logs."""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import sys
from pathlib import Path

from .. import outputs
from ..errors import InputError
from .common import NewParser

#: Exit code of a log (or logs) that cannot identify the asked parameters: nothing written.
EXIT_NOT_IDENTIFIABLE = 5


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


def _probe(path: Path) -> None:
    """InputError now, before the fit, if a file cannot be created beside ``path``."""
    probe = path.with_name(f".{path.stem}.probe-{os.getpid()}")
    try:
        probe.touch(exist_ok=False)
        probe.unlink()
    except OSError as exc:
        raise InputError(f"identify: cannot write {path}: {exc.strerror or exc}") from None


def run(args: argparse.Namespace) -> int:
    """Bad input raises :class:`InputError` before any work; logs without the excitation the
    parameters need, or a fit that leaves an asked parameter undetermined, return
    :data:`EXIT_NOT_IDENTIFIABLE` with one line on stderr and write nothing."""
    from ..identify import fit, problem, records, report

    names = problem.parse_params(args.params)
    if args.starts < 1:
        raise InputError("identify: --starts must be at least 1")
    jobs = args.jobs
    if jobs is None:
        jobs = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
    if jobs < 1:
        raise InputError("identify: --jobs must be at least 1")
    out, plot_path = args.out, args.plot
    outs = [outputs.check(p, opt, force=args.force, inputs=tuple(args.logs))
            for p, opt in ((out, "--out"), (plot_path, "--plot")) if p]
    if out and Path(out).suffix.lower() != ".toml":
        raise InputError(f"identify: --out must end in .toml (got {out})")
    if plot_path and Path(plot_path).suffix.lower() != ".png":
        raise InputError(f"identify: --plot must end in .png (got {plot_path})")
    for o in outs:
        _probe(o)
    logs = [records.load_record(p) for p in args.logs]
    for rec in logs:
        if rec.recovered:
            print(f"sma-hil identify: warning: {rec.path}: {rec.recovered}", file=sys.stderr)
    why = records.check_excitation(logs, names)
    if why is not None:
        print(f"sma-hil identify: not identifiable: {why}", file=sys.stderr)
        return EXIT_NOT_IDENTIFIABLE
    show = sys.stderr.isatty()
    result = fit.fit(logs, names, starts=args.starts, jobs=min(jobs, len(names)),
                     scheduler=args.scheduler,
                     report=lambda line: print(f"sma-hil identify: {line}", file=sys.stderr)
                     if show else None)
    if args.json:
        print(json.dumps(result.figures(), indent=2, allow_nan=False))
    else:
        print(report.table(result))
    if result.not_identified:
        print(f"sma-hil identify: not identifiable: the 95 % intervals of "
              f"{', '.join(result.not_identified)} are wider than their plausible spread: "
              "this log does not determine them; log the ident profile, or leave them out of "
              "--params", file=sys.stderr)
        return EXIT_NOT_IDENTIFIABLE
    try:
        if out:
            text = report.config_text(result, logs, dt.datetime.now(dt.UTC))
            with outputs.atomic(outs[0]) as tmp:
                tmp.write_text(text, encoding="utf-8")
            print(f"sma-hil identify: wrote {out}", file=sys.stderr)
        if plot_path:
            with outputs.atomic(outs[-1]) as tmp:
                report.plot(result, logs, tmp)
            print(f"sma-hil identify: wrote {plot_path}", file=sys.stderr)
    except OSError as exc:
        raise InputError(f"identify: cannot write: {exc}") from None
    return 0
