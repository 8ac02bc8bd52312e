"""``sma-hil simulate``: the plant model alone, offline, no bus."""

from __future__ import annotations

import argparse
import sys

from .. import api, outputs
from ..errors import InputError
from .common import PROFILES_HELP, NewParser, load_config, positive_float


def add(new: NewParser) -> None:
    p = new("simulate", help="the plant model alone, offline, no bus",
                       epilog=PROFILES_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", metavar="F", help="TOML configuration file")
    p.add_argument("--profile", metavar="P", help="voltage profile (default: loop.profile)")
    p.add_argument("--duration", type=positive_float, metavar="S", help="seconds")
    p.add_argument("--dt", type=positive_float, metavar="S", help="sample time in seconds")
    p.add_argument("--out", default="-", metavar="FILE",
                   help="FILE.csv or FILE.mcap (default: CSV on stdout)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..log import simulation

    cfg = load_config(args)
    spec = args.profile or cfg.loop.profile
    duration = args.duration if args.duration is not None else cfg.loop.duration_s
    dt = args.dt if args.dt is not None else 1.0 / cfg.loop.rate_Hz
    out = args.out
    if out == "-":
        rows = api.simulate(cfg, profile=spec, duration_s=duration, dt_s=dt, out=sys.stderr)
        simulation.write_csv(sys.stdout, rows)
        return 0
    path = outputs.check(out, "{out}", force=args.force)
    if path.suffix.lower() not in (".csv", ".mcap"):
        raise InputError(f"simulate: --out must end in .csv or .mcap (got {out})")
    rows = api.simulate(cfg, profile=spec, duration_s=duration, dt_s=dt, out=sys.stderr)
    with outputs.atomic(path) as tmp:
        if path.suffix.lower() == ".mcap":
            simulation.write_mcap(tmp, cfg, rows, spec)
        else:
            simulation.write_csv_file(tmp, rows)
    print(f"wrote {len(rows)} samples ({duration:g} s at dt {dt:g} s, {spec}) to {out}",
          file=sys.stderr)
    return 0
