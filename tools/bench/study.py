"""Benchmark the study runner: cells per second on a LocalCluster of 1 and of 2 worker processes
against a plain loop over the same cells in one process, and the parallel efficiency.

The cells are 30 s runs (``--duration``) of the coupled filter on the switching-step input,
one seed each (the estimation matrix's kind of cell). Each round times, side by side:

- ``plain``: ``for cell in cells: runner.run_cell(cell)`` in this process (no table, no Dask);
- ``dask 1`` and ``dask 2``: :func:`sma_hil.studies.runner.execute` on a LocalCluster of 1 or 2
  worker processes as ``sma-hil study`` makes it (:func:`sma_hil.studies.cluster.connect`), the
  table written; the cluster is started and its workers have imported the model before the
  clock starts (the start-up is printed on its own).

Prints every round, then the medians of the rates and of the per-round ratios (speed-up over
the plain loop; efficiency = speed-up / workers), and the CPU seconds a cell took in each mode
(this process's for the plain loop, the workers' for Dask), which the machine's other load
does not change the way it changes the wall clock. The target is a speed-up of at least 1.7 with
2 workers on a 2-core machine. The machine is shared: read the medians and the ratios, and the
load average each round prints (with other work on both cores, 2 workers cannot get 2 cores).

    python tools/bench/study.py [--cells 8] [--duration 30] [--rounds 3]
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

from sma_hil.studies import cluster, runner, spec


def _cells(n: int, duration_s: float) -> spec.Study:
    data = {"study": {"name": "bench", "figures": list(spec.FIGURES["offline"])},
            "inputs": {"step": {"profile": "switching-step", "duration_s": duration_s}},
            "matrix": {"bench": {"estimators": ["coupled"], "seeds": n}}}
    return spec.parse(data, Path("bench.toml"))


def _warm() -> None:
    """On a worker: import what a cell needs, so the first cell does not pay for it."""


def _cpu_s() -> float:
    """On a worker: the CPU time its process has used, s."""
    return time.process_time()


def plain(s: spec.Study) -> tuple[float, float]:
    """(wall seconds, CPU seconds) for every cell, one after another, in this process."""
    t0, c0 = time.perf_counter(), time.process_time()
    for cell in s.cells:
        runner.run_cell(cell)
    return time.perf_counter() - t0, time.process_time() - c0


def on_cluster(s: spec.Study, workers: int) -> tuple[float, float, float]:
    """(wall seconds for every cell on a LocalCluster of ``workers``, the CPU seconds its
    workers spent on them, its start-up in seconds)."""
    t0 = time.perf_counter()
    with cluster.connect(workers=workers) as (client, _), \
            tempfile.TemporaryDirectory() as tmp:
        client.run(_warm)
        started = time.perf_counter() - t0
        before = client.run(_cpu_s)
        t1 = time.perf_counter()
        outcome = runner.execute(s, Path(tmp), client=client, plot=False, show_progress=False,
                                out=io.StringIO())
        elapsed = time.perf_counter() - t1
        cpu = sum(client.run(_cpu_s)[w] - before[w] for w in before)
    assert outcome.ran == len(s.cells) and not outcome.failed
    return elapsed, cpu, started


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=8, help="cells per mode (default 8)")
    ap.add_argument("--duration", type=float, default=30.0, help="seconds per cell (30)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds (3)")
    args = ap.parse_args()
    s = _cells(args.cells, args.duration)
    print(f"{args.cells} cells of {args.duration:g} s (coupled filter, switching-step), "
          f"{args.rounds} interleaved rounds")
    rates: dict[str, list[float]] = {"plain": [], "dask 1": [], "dask 2": []}
    speedup: dict[str, list[float]] = {"dask 1": [], "dask 2": []}
    cpu: dict[str, list[float]] = {"plain": [], "dask 1": [], "dask 2": []}
    starts: list[float] = []
    for r in range(args.rounds):
        t_plain, c_plain = plain(s)
        t1, c1, st1 = on_cluster(s, 1)
        t2, c2, st2 = on_cluster(s, 2)
        starts += [st1, st2]
        n = len(s.cells)
        for mode, c in (("plain", c_plain), ("dask 1", c1), ("dask 2", c2)):
            cpu[mode].append(c / n)
        rates["plain"].append(n / t_plain)
        rates["dask 1"].append(n / t1)
        rates["dask 2"].append(n / t2)
        speedup["dask 1"].append(t_plain / t1)
        speedup["dask 2"].append(t_plain / t2)
        print(f"round {r + 1}: plain {t_plain:.1f} s, dask 1 worker {t1:.1f} s, 2 workers "
              f"{t2:.1f} s (cluster start {st1:.1f} / {st2:.1f} s); speed-up "
              f"{t_plain / t1:.2f} / {t_plain / t2:.2f}; load average "
              f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs", flush=True)
    print("\nmedians")
    for mode, values in rates.items():
        line = (f"  {mode:<7} {statistics.median(values):.3f} cells/s, "
                f"{statistics.median(cpu[mode]):.2f} CPU s a cell")
        if mode in speedup:
            workers = int(mode.split()[1])
            up = statistics.median(speedup[mode])
            line += f"   speed-up {up:.2f}x   parallel efficiency {100 * up / workers:.0f} %"
        print(line)
    print(f"  cluster start-up (not in the rates) {statistics.median(starts):.1f} s")
    print("  (CPU s a cell: the cells' own cost where they ran, the workers' processes for "
          "dask; equal figures mean the runner adds nothing and a speed-up short of the "
          "worker count is the CPUs the machine did not give)")
    target = statistics.median(speedup["dask 2"])
    print(f"target: 2 workers >= 1.7x the plain loop: {'met' if target >= 1.7 else 'NOT met'} "
          f"({target:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
