"""Start-up: how long `sma-hil run` takes to reach its banner (the line it prints once the run
is assembled, its estimator built and the kernel loaded, before the rig's stream starts), on
both backends side by side, and what the compiled backend's first run on a fresh install
costs (numba compiling the kernel into an empty cache, ``NUMBA_CACHE_DIR``).

Runs ``sma-hil run --lockstep --duration 0.01`` as a real process, alternating the backends,
and prints the median seconds to the banner and to the exit of each, and their difference.

    python tools/bench/startup.py [--runs N] [--fresh]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _run(backend: str, log: Path, cache: Path | None = None) -> tuple[float, float]:
    """Seconds from the start to the banner and to the exit of one run."""
    env = {**os.environ, "SMA_HIL_BACKEND": backend}
    if cache is not None:
        env["NUMBA_CACHE_DIR"] = str(cache)
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "sma_hil", "run", "--lockstep",
                             "--duration", "0.01", "--log", str(log), "--force"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env)
    assert proc.stdout is not None
    banner = float("nan")
    for line in proc.stdout:
        if line.startswith("sma-hil run:") and banner != banner:
            banner = time.perf_counter() - t0
    if proc.wait() != 0:
        raise SystemExit(f"startup: the {backend} run failed")
    return banner, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7, help="runs per backend (alternating)")
    ap.add_argument("--fresh", action="store_true",
                    help="also time a compiled run into an empty numba cache (a fresh install)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "startup.mcap"
        _run("compiled", log)   # the cache is there for the timed runs
        times: dict[str, list[tuple[float, float]]] = {"python": [], "compiled": []}
        for i in range(args.runs):
            for backend in ("python", "compiled") if i % 2 == 0 else ("compiled", "python"):
                times[backend].append(_run(backend, log))
        med = {b: (statistics.median(t[0] for t in v), statistics.median(t[1] for t in v))
               for b, v in times.items()}
        print(f"to the banner (median of {args.runs}): python {med['python'][0]:.2f} s, "
              f"compiled {med['compiled'][0]:.2f} s ({med['compiled'][0] - med['python'][0]:+.2f}"
              f" s); to the exit: python {med['python'][1]:.2f} s, compiled "
              f"{med['compiled'][1]:.2f} s")
        if args.fresh:
            cache = Path(tmp) / "numba-cache"
            cache.mkdir()
            first = _run("compiled", log, cache)
            again = _run("compiled", log, cache)
            shutil.rmtree(cache)
            print(f"a fresh install's first compiled run: banner at {first[0]:.1f} s "
                  f"({first[0] - med['compiled'][0]:+.1f} s: numba compiling the kernel into an "
                  f"empty cache); the next run: banner at {again[0]:.2f} s")


if __name__ == "__main__":
    main()
