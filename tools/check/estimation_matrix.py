"""Run a study file's estimation matrix on the study runner and write its table and summary.

Every cell (input x truth x initial temperature error x estimator x seed, and the consistency
runs) is one offline run of :func:`sma_hil.runtime.offline.run` on the study runner
(:mod:`sma_hil.studies`, the runner of ``sma-hil study``: a Dask LocalCluster or any scheduler;
rows stream into DIR/table.csv, a cell already in the table is not run again). Then
DIR/summary.md tabulates, per cell, the mean over seeds of each filter's RMS errors, the
coupled/paper temperature ratio against the claims (at most 1/3 with an initial error or a
parameter mismatch; at most 0.5 degC above the paper's otherwise), the rejections, catch-ups and
trips; and, for the consistency runs, the coupled filter's NEES (its four coordinates, and each
logged state's term) and NIS against the two-sided 95 % chi-square bounds for that number of
runs (docs/estimation-matrix.md is this file for studies/estimation.toml).

    python tools/check/estimation_matrix.py studies/estimation.toml --out DIR [--workers N |
        --scheduler tcp://HOST:PORT] [--seeds N] [--only INPUT,...] [--summary-only]
"""

from __future__ import annotations

import argparse
import math
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import chi2  # type: ignore[import-untyped]

from sma_hil import outputs
from sma_hil.errors import InputError
from sma_hil.runtime import offline
from sma_hil.studies import report, runner, spec
from sma_hil.studies import table as tables

MATRIX, CONSISTENCY = "matrix", "consistency"

INTRO = """the shipped defaults; truth is the emulator's plant and its encoder. Figures are
means over the seeds of each cell. `ratio` is the coupled filter's temperature RMS over the
paper filter's; the claim is at most 1/3 wherever the filter starts off the truth or the
truth's parameters differ from the filter's, and at most 0.5 degC above the paper's in the
exact cells with no initial error. `rej` / `catch-ups` / `trips` count the coupled filter's
gated samples, its catch-ups and safety trips over all seeds."""


def _mean(rows: list[dict], field: str) -> float:
    return float(np.mean([float(r[field]) for r in rows]))


def summarise(data: dict[str, Any], rows: list[dict], seconds: float) -> str:
    """The markdown summary of the table's rows (``data``: the study file's TOML)."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        groups[(r["matrix"], r["input"], r["truth"], float(r["temp_error_C"]),
                r["estimator"])].append(r)
    matrix = data["matrix"][MATRIX]
    took = f" (the last invocation: {seconds / 60:.0f} min)" if seconds else ""
    intro = (f"{len(rows)} runs of `tools/check/estimation_matrix.py`{took}; "
             + " ".join(INTRO.split()))
    lines = [f"# Estimation matrix: {data['study']['name']}", "", intro, "",
             "| input | truth | T0 error | seeds | T RMS paper | T RMS coupled | ratio | claim "
             "| sigma RMS paper / coupled (MPa) | theta RMS paper / coupled (mrad) | rej | "
             "catch-ups | trips |", "|" + "---|" * 13]
    failures = missing = 0
    for name in data["inputs"]:
        for truth in matrix["truths"]:
            for err in matrix["temp_error_C"]:
                p = groups.get((MATRIX, name, truth, float(err), "paper"), [])
                c = groups.get((MATRIX, name, truth, float(err), "coupled"), [])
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
    consistency = [k for k in groups if k[0] == CONSISTENCY]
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
        for key in sorted(consistency, key=lambda k: (list(data["inputs"]).index(k[1]), k[2])):
            rs = groups[key]
            n = len(rs)
            lo, hi = chi2.ppf([0.025, 0.975], 4 * n) / n
            terms = " / ".join(f"{_mean(rs, f'nees_{s}'):.2f}" for s in offline.STATES)
            lines.append(f"| {key[1]} | {key[2]} | {n} | {_mean(rs, 'nees_mean'):.2f} | "
                         f"{_mean(rs, 'nees_median'):.2f} | "
                         f"{lo:.2f} .. {hi:.2f} | {terms} | {_mean(rs, 'nis_mean'):.3f} |")
        lines.append("")
    return "\n".join(lines)


def restrict(data: dict[str, Any], seeds: int | None, only: set[str] | None) -> None:
    """The study file's TOML with ``seeds`` seeds per cell and only the inputs ``only``."""
    for matrix in data["matrix"].values():
        if seeds:
            matrix["seeds"] = seeds
        if only:
            matrix["inputs"] = [name for name in data["inputs"] if name in only]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, help="local cluster size (default: the CPUs)")
    where.add_argument("--scheduler", help="a Dask scheduler's address, tcp://HOST:PORT")
    ap.add_argument("--seeds", type=int, help="seeds per cell instead of the study's")
    ap.add_argument("--only", help="only these inputs (comma-separated names)")
    ap.add_argument("--summary-only", action="store_true",
                    help="write DIR/summary.md from the table as it is, running nothing")
    args = ap.parse_args()
    try:
        data = spec.read(args.study)
        restrict(data, args.seeds, set(args.only.split(",")) if args.only else None)
        cells = spec.parse(data, args.study)
        if {MATRIX, CONSISTENCY} - set(cells.matrices):
            raise InputError(f"{args.study}: needs [matrix.{MATRIX}] and [matrix.{CONSISTENCY}]")
        if args.summary_only:
            rows = tables.read_rows(cells, args.out)
            try:
                with outputs.atomic(args.out / report.SUMMARY_MD) as tmp:
                    tmp.write_text(summarise(data, rows, 0.0), encoding="utf-8")
            except OSError as exc:
                raise InputError(f"cannot write {args.out / report.SUMMARY_MD}: "
                                 f"{exc.strerror or exc}") from None
            print(f"wrote {args.out / report.SUMMARY_MD} from {len(rows)} runs")
            return 0
        with outputs.raise_on_signals():
            outcome = runner.execute(
                cells, args.out, scheduler=args.scheduler, workers=args.workers, plot=False,
                summarise=lambda s, rows, o: summarise(data, rows, o.elapsed_s), out=sys.stderr)
    except InputError as exc:
        print(f"estimation_matrix: {exc}", file=sys.stderr)
        return 2
    except outputs.Interrupted as exc:
        print(f"estimation_matrix: interrupted by {exc}", file=sys.stderr)
        return 128 + exc.signum
    print(f"ran {outcome.ran} cells in {outcome.elapsed_s:.0f} s ({outcome.retried} re-run "
          f"after their worker died, {len(outcome.failed)} failed); wrote "
          f"{args.out / tables.TABLE} and {args.out / report.SUMMARY_MD}")
    return outcome.exit_code


if __name__ == "__main__":
    sys.exit(main())
