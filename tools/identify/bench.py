"""Benchmark of ``sma-hil identify``: a 60 s log at 1 kHz (the target:
under 2 minutes here).

Logs the ident profile (60 s, lockstep, the loop's 1 kHz) on the emulated rig with the perturbed
truth (perturbed.py), then identifies the default parameters from it with the shipped settings
(``--starts 3``, ``--jobs`` one per CPU), ``--repeats`` times. Prints, per repetition, each
start's evaluations, time and time per evaluation, the polish's, the whole fit's wall time;
then the medians, and the
cost of one model evaluation of the log (the fit's 1 ms substep and the log's own 0.5 ms,
median of five). The machine is shared: medians, and the load average is printed beside them.

    tools/identify/bench.py [--repeats 3] [--starts 3] [--jobs N] [--log FILE.mcap]
"""

from __future__ import annotations

import argparse
import io
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from perturbed import PERTURBED

from sma_hil import config
from sma_hil.identify import fit, problem, records
from sma_hil.plant import model


def model_seconds(rec: records.Record, substep_s: float | None) -> float:
    """One evaluation of the model over the log (s), median of five."""
    cfg = rec.cfg if substep_s is None else problem.fit_params(rec.cfg, substep_s)
    p = model.Params.from_config(cfg)
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        problem.simulate_angles(p, rec.volts, rec.dt_s, rec.seq)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--starts", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=len(os.sched_getaffinity(0)),
                    help="worker processes (default, as sma-hil identify's: one per CPU)")
    ap.add_argument("--log", type=Path, help="an existing log (default: make one)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = args.log
        if path is None:
            cfg = config.Config()
            t0 = time.perf_counter()
            path = records.emulated_log(cfg, cfg.replace(**PERTURBED), Path(tmp) / "b.mcap",
                                         out=io.StringIO())
            print(f"logged 60 s of ident at 1 kHz in {time.perf_counter() - t0:.1f} s")
        rec = records.load_record(path)
        print(f"{len(rec.seq)} samples; one model evaluation: "
              f"{model_seconds(rec, problem.FIT_SUBSTEP_S):.3f} s at the fit's 1 ms substep, "
              f"{model_seconds(rec, None):.3f} s at the log's own "
              f"{rec.cfg.plant.max_substep_s * 1e3:g} ms (load {os.getloadavg()[0]:.1f})")
        print(f"{args.starts} starts, {args.jobs} jobs")
        totals, polish = [], []
        for k in range(args.repeats):
            t0 = time.perf_counter()
            f = fit.fit([rec], starts=args.starts, jobs=args.jobs)
            total = time.perf_counter() - t0
            totals.append(total)
            for i, s in enumerate(f.starts):
                print(f"repeat {k + 1} start {i + 1}: {s.evaluations} evaluations, "
                      f"{s.seconds:.1f} s ({s.seconds / max(s.evaluations, 1):.3f} s each), "
                      f"cost {s.cost:.6g}")
            if f.polish is not None:
                polish.append(f.polish.seconds)
                print(f"repeat {k + 1} polish: {f.polish.evaluations} evaluations, "
                      f"{f.polish.seconds:.1f} s")
            print(f"repeat {k + 1}: whole fit {total:.1f} s (load {os.getloadavg()[0]:.1f}); "
                  "estimate - truth: " + ", ".join(
                      f"{n} {v - t:+.3g}" for n, v, t in zip(
                          f.names, f.value, [float(getattr(getattr(rec.cfg.replace(
                              **PERTURBED), problem.PARAMETERS[n].table),
                              problem.PARAMETERS[n].key)) for n in f.names], strict=True)),
                  flush=True)
        print(f"median whole fit {statistics.median(totals):.1f} s over {args.repeats} "
              f"(min {min(totals):.1f}, max {max(totals):.1f})"
              + (f"; median polish {statistics.median(polish):.1f} s" if polish else ""))
        print("verdict: " + ("under" if float(np.median(totals)) < 120.0 else "OVER")
              + " the target of 2 minutes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
