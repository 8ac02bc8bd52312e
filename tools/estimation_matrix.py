"""Run a study file's estimation matrix and write its table and summary.

Every cell (input x truth x initial temperature error x seed x estimator) is one offline run of
:func:`sma_hil.scenario.run`: the emulator's plant as truth, the estimator and controller with
the shipped defaults. Rows stream into DIR/runs.csv as cells finish; a cell already in the
table is not run again (an interrupted study resumes). Then DIR/summary.md tabulates, per cell,
the mean over seeds of each filter's RMS errors, the coupled/paper temperature ratio against
the claims (at most 1/3 with an initial error or a parameter mismatch; at most 0.5 degC above
the paper's otherwise), the rejections, catch-ups and trips; and, for the consistency runs, the
coupled filter's NEES (its four coordinates, and each logged state's term) and NIS against
the two-sided 95 % chi-square bounds for that number of runs.

    python tools/estimation_matrix.py studies/estimation.toml --out DIR [--workers N]
        [--seeds N] [--only INPUT,...] [--summary-only]

A stand-in for ``sma-hil study`` (Dask), which will run the same cells.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import sys
import time
import tomllib
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import chi2

from sma_hil import config, outputs, scenario

KEY = ("kind", "input", "truth", "temp_error_C", "estimator", "seed")
FIGURES = ("rms_theta_rad", "rms_omega_rad_s", "rms_sigma_MPa", "rms_temp_C", "nees_mean",
           "nees_median", "nees_theta_rad", "nees_omega_rad_s", "nees_sigma_MPa", "nees_temp_C",
           "nis_mean", "rejected", "longest_rejected_run", "catch_ups", "trip", "rms_tracking_rad")


INTRO = """the shipped defaults; truth is the emulator's plant and its encoder. Figures are
means over the seeds of each cell. `ratio` is the coupled filter's temperature RMS over the
paper filter's; the claim is at most 1/3 wherever the filter starts off the truth or the
truth's parameters differ from the filter's, and at most 0.5 degC above the paper's in the
exact cells with no initial error. `rej` / `catch-ups` / `trips` count the coupled filter's
gated samples, its catch-ups and safety trips over all seeds."""


def load_study(path: Path) -> dict[str, Any]:
    """The study file, with profile paths made relative to it."""
    study = tomllib.loads(path.read_text(encoding="utf-8"))
    for spec in study["inputs"].values():
        for key in ("profile", "reference"):
            if spec.get(key, "").startswith("csv:path="):
                spec[key] = f"csv:path={path.parent / spec[key][len('csv:path='):]}"
    return study


def cells(study: dict[str, Any], seeds: int | None, only: set[str] | None) -> list[dict]:
    """Every run the study asks for, as plain dicts (picklable, one row key each)."""
    s = study["study"]
    n_seeds = seeds or s["seeds"]
    out = []
    for name in study["inputs"]:
        if only and name not in only:
            continue
        for truth in study["truths"]:
            for err in study["initial_errors"]["temp_C"]:
                for kind in s["estimators"]:
                    out.extend({"kind": "matrix", "input": name, "truth": truth,
                                "temp_error_C": float(err), "estimator": kind, "seed": seed}
                               for seed in range(n_seeds))
        c = study.get("consistency")
        if c:
            for truth in c["truths"]:
                out.extend({"kind": "consistency", "input": name, "truth": truth,
                            "temp_error_C": 0.0, "estimator": "coupled", "seed": seed}
                           for seed in range(seeds or c["seeds"]))
    return out


def run_cell(study: dict[str, Any], cell: dict) -> dict:
    """One run; returns the cell's key and figures."""
    spec = dict(study["inputs"][cell["input"]])
    duration = float(spec.pop("duration_s"))
    base = config.Config().replace(loop={"rate_Hz": study["study"]["rate_Hz"]})
    cfg = base.replace(estimator={"x0_error_temp_C": cell["temp_error_C"]})
    truth_cfg = None
    disturbed = False
    if cell["kind"] == "matrix":
        changes = study["truths"][cell["truth"]]
        truth_cfg = base.replace(**changes) if changes else None
    else:
        disturbed = cell["truth"] == "disturbed"
    result = scenario.run(scenario.Scenario(cfg=cfg, duration_s=duration, truth_cfg=truth_cfg,
                                            estimator=cell["estimator"], seed=cell["seed"],
                                            disturbed=disturbed, **spec))
    return {**cell, **result.figures()}


def _key(row: dict) -> tuple:
    return tuple(str(row[k]) if k != "temp_error_C" else str(float(row[k])) for k in KEY)


def read_table(path: Path) -> list[dict]:
    """The rows already in the table (none if there is no table)."""
    if not path.exists():
        return []
    with path.open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _mean(rows: list[dict], field: str) -> float:
    return float(np.mean([float(r[field]) for r in rows]))


def summarise(study: dict[str, Any], rows: list[dict], seconds: float) -> str:
    """The markdown summary of a finished table."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        groups[(r["kind"], r["input"], r["truth"], float(r["temp_error_C"]),
                r["estimator"])].append(r)
    took = f" (the last invocation: {seconds / 60:.0f} min)" if seconds else ""
    intro = (f"{len(rows)} runs of `tools/estimation_matrix.py`{took}; "
             + " ".join(INTRO.split()))
    lines = [f"# Estimation matrix: {study['study']['name']}", "", intro, "",
             "| input | truth | T0 error | seeds | T RMS paper | T RMS coupled | ratio | claim "
             "| sigma RMS paper / coupled (MPa) | theta RMS paper / coupled (mrad) | rej | "
             "catch-ups | trips |", "|" + "---|" * 13]
    failures = missing = 0
    for name in study["inputs"]:
        for truth in study["truths"]:
            for err in study["initial_errors"]["temp_C"]:
                p = groups.get(("matrix", name, truth, float(err), "paper"), [])
                c = groups.get(("matrix", name, truth, float(err), "coupled"), [])
                if not p or not c:
                    missing += 1
                    continue
                tp, tc = _mean(p, "rms_temp_C"), _mean(c, "rms_temp_C")
                exact = truth == "exact" and float(err) == 0.0
                ok = tc <= tp + 0.5 if exact else tc <= tp / 3
                failures += not ok
                claim = ("<= paper + 0.5" if exact else "<= 1/3") + (" yes" if ok else " **no**")
                trips = sum(1 for r in c if r["trip"])
                lines.append(
                    f"| {name} | {truth} | {float(err):+g} | {len(c)} | {tp:.3f} | {tc:.3f} | "
                    f"{tc / tp if tp > 0 else math.inf:.3g} | {claim} | "
                    f"{_mean(p, 'rms_sigma_MPa'):.1f} / {_mean(c, 'rms_sigma_MPa'):.2f} | "
                    f"{_mean(p, 'rms_theta_rad') * 1e3:.3f} / "
                    f"{_mean(c, 'rms_theta_rad') * 1e3:.3f} | "
                    f"{sum(int(r['rejected']) for r in c)} | "
                    f"{sum(int(r['catch_ups']) for r in c)} | {trips} |")
    lines += ["", f"Cells failing their temperature claim: {failures}."]
    if missing:
        lines.append(f"Cells not in the table yet: {missing} (the study was interrupted; running "
                     "it again with the same --out fills them).")
    lines.append("")
    consistency = [k for k in groups if k[0] == "consistency"]
    if consistency:
        lines += ["## Consistency", "",
                  "The coupled filter in the exact-model cells with no initial error. NEES is "
                  "over the filter's four coordinates (angle, rate, temperature, xi's offset "
                  "from its branch) averaged over the run and then over the runs (`median`: "
                  "the mean over the runs of each run's median over time, blind to the rare "
                  "spikes); the bounds are the two-sided 95 % chi-square bounds of a run "
                  "average for that number of runs. The terms are each logged state's squared "
                  "error over its variance (1 is consistent). `deterministic` is the emulator "
                  "as it is; `disturbed` drives it with the heat and torque noise of the "
                  "filter's error budget and draws the filter's initial error from P0.", "",
                  "| input | truth | runs | NEES mean | median | bounds | terms theta / omega / "
                  "sigma / T | NIS mean |", "|" + "---|" * 8]
        for key in sorted(consistency, key=lambda k: (list(study["inputs"]).index(k[1]), k[2])):
            rs = groups[key]
            n = len(rs)
            lo, hi = chi2.ppf([0.025, 0.975], 4 * n) / n
            terms = " / ".join(f"{_mean(rs, f'nees_{s}'):.2f}" for s in scenario.STATES)
            lines.append(f"| {key[1]} | {key[2]} | {n} | {_mean(rs, 'nees_mean'):.2f} | "
                         f"{_mean(rs, 'nees_median'):.2f} | "
                         f"{lo:.2f} .. {hi:.2f} | {terms} | {_mean(rs, 'nis_mean'):.3f} |")
        lines.append("")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--seeds", type=int, help="seeds per cell instead of the study's")
    ap.add_argument("--only", help="only these inputs (comma-separated names)")
    ap.add_argument("--summary-only", action="store_true",
                    help="write DIR/summary.md from the table as it is, running nothing")
    args = ap.parse_args()
    try:
        study = load_study(args.study)
    except (OSError, tomllib.TOMLDecodeError, KeyError) as exc:
        print(f"estimation_matrix: cannot read {args.study}: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    table = args.out / "runs.csv"
    done = read_table(table)
    if args.summary_only:
        (args.out / "summary.md").write_text(summarise(study, done, 0.0), encoding="utf-8")
        print(f"wrote {args.out / 'summary.md'} from {len(done)} runs in {table}")
        return 0
    have = {_key(r) for r in done}
    todo = [c for c in cells(study, args.seeds, set(args.only.split(",")) if args.only else None)
            if _key(c) not in have]
    print(f"{len(done)} runs in {table}, {len(todo)} to go on {args.workers} workers",
          flush=True)
    started = time.perf_counter()
    new_file = not table.exists()
    with table.open("a", newline="", encoding="utf-8") as fh, \
            ProcessPoolExecutor(args.workers) as pool:
        writer = csv.DictWriter(fh, fieldnames=[*KEY, *FIGURES])
        if new_file:
            writer.writeheader()
        futures = {pool.submit(run_cell, study, c): c for c in todo}
        with outputs.progress(len(futures), "cells") as progress:
            for i, fut in enumerate(as_completed(futures), 1):
                try:
                    row = fut.result()
                except Exception as exc:
                    pool.shutdown(cancel_futures=True)
                    print(f"estimation_matrix: cell {futures[fut]} failed: {exc!r}",
                          file=sys.stderr)
                    return 1
                writer.writerow({k: row[k] for k in (*KEY, *FIGURES)})
                fh.flush()
                done.append({k: str(row[k]) for k in (*KEY, *FIGURES)})
                progress(i)
                if not sys.stderr.isatty() and (i % 50 == 0 or i == len(futures)):
                    print(f"  {i}/{len(futures)} in {time.perf_counter() - started:.0f} s",
                          flush=True)
    elapsed = time.perf_counter() - started
    summary = args.out / "summary.md"
    summary.write_text(summarise(study, done, elapsed), encoding="utf-8")
    print(f"wrote {table} and {summary}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
