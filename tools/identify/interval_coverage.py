"""Seeded repetitions of the identification (docs/IDENTIFY.md's claims).

Each repetition logs the ``ident:seed=S`` profile (60 s, lockstep) on the emulated rig whose
plant has the perturbed truth (perturbed.py: h0 x1.3, h2 x0.7, A_s +3 degC, M_s -2 degC, k_s
x0.9) while the run's configuration is the shipped one, identifies the default parameters
from that log, and records the estimates, their intervals and whether each interval covers the
truth. Each repetition's Jacobian and residuals are kept (``DIR/seed-S.npz``), so the
intervals can be recomputed without refitting. Resumable: a seed whose file exists is not run again.

    tools/identify/interval_coverage.py --out DIR [--seeds 1-20] [--starts 1]
    tools/identify/interval_coverage.py --out DIR --summary      # the table over the seeds done
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from perturbed import PERTURBED

from sma_hil import config
from sma_hil.identify import fit, problem, records


def truth_values(names: tuple[str, ...], truth: config.Config) -> np.ndarray:
    """The truth's value of each parameter (their units)."""
    return np.array([float(getattr(getattr(truth, problem.PARAMETERS[n].table),
                                   problem.PARAMETERS[n].key)) for n in names])


def one(seed: int, out: Path, starts: int) -> None:
    """Log, identify and store repetition ``seed``."""
    cfg = config.Config()
    truth = cfg.replace(**PERTURBED)
    log = out / f"seed-{seed}.mcap"
    t0 = time.perf_counter()
    records.emulated_log(cfg, truth, log, profile=f"ident:seed={seed}", force=True,
                          out=io.StringIO())
    t_log = time.perf_counter() - t0
    rec = records.load_record(log)
    t0 = time.perf_counter()
    f = fit.fit([rec], starts=starts, seed=seed)
    t_fit = time.perf_counter() - t0
    names = f.names
    want = truth_values(names, truth)
    np.savez(out / f"seed-{seed}.npz", names=np.array(names), value=f.value, std=f.std,
             low=f.low, high=f.high, truth=want, jac=f.jacobian, residuals=f.residuals,
             u_scale=f.dq_du, seconds=np.array([t_log, t_fit]),
             evaluations=np.array([s.evaluations for s in f.starts]
                                  + [f.polish.evaluations if f.polish else 0]))
    log.unlink()
    print(f"seed {seed}: log {t_log:.0f} s, fit {t_fit:.0f} s; error / std: "
          + ", ".join(f"{n} {(v - t) / s:+.2f}" for n, v, t, s in
                      zip(names, f.value, want, f.std, strict=True)), flush=True)


def summary(out: Path) -> dict[str, Any]:
    """Coverage and errors over the repetitions done."""
    runs = [np.load(p) for p in sorted(out.glob("seed-*.npz"))]
    if not runs:
        raise SystemExit(f"no repetitions in {out}")
    names = [str(n) for n in runs[0]["names"]]
    err = np.array([r["value"] - r["truth"] for r in runs])
    covered = np.array([(r["low"] <= r["truth"]) & (r["truth"] <= r["high"]) for r in runs])
    rel = np.array([np.abs(r["value"] - r["truth"]) / np.abs(r["truth"]) for r in runs])
    z = np.array([(r["value"] - r["truth"]) / r["std"] for r in runs])
    parameters: dict[str, dict[str, float]] = {}
    out_d: dict[str, Any] = {"repetitions": len(runs), "parameters": parameters}
    for i, n in enumerate(names):
        parameters[n] = {
            "coverage": float(covered[:, i].mean()),
            "max_abs_error": float(np.abs(err[:, i]).max()),
            "max_rel_error": float(rel[:, i].max()),
            "z_rms": float(np.sqrt(np.mean(z[:, i] ** 2))),
            "median_std": float(np.median([r["std"][i] for r in runs]))}
    out_d["all_covered"] = float(covered.all(axis=1).mean())
    out_d["fit_seconds_median"] = float(np.median([r["seconds"][1] for r in runs]))
    return out_d


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--seeds", default="1-20", help="A-B or a comma list")
    ap.add_argument("--starts", type=int, default=1)
    ap.add_argument("--summary", action="store_true")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.summary:
        if "-" in args.seeds:
            a, b = (int(x) for x in args.seeds.split("-"))
            seeds = list(range(a, b + 1))
        else:
            seeds = [int(x) for x in args.seeds.split(",")]
        for s in seeds:
            if not (args.out / f"seed-{s}.npz").exists():
                one(s, args.out, args.starts)
    json.dump(summary(args.out), sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
