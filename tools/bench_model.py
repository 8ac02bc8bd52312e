"""Plant step cost: microseconds per sample at dt = 1 ms with the default substeps.

Prints the median over repeated batches and the real-time factor (simulated seconds per wall
second). Target: at least 50x faster than real time (at most 20 us a 1 ms sample).

    python tools/bench_model.py [--samples N] [--repeats R]
"""

from __future__ import annotations

import argparse
import statistics
import time

from sma_hil import config
from sma_hil.control import profiles
from sma_hil.plant import model


def bench(samples: int, repeats: int, dt: float = 0.001) -> list[float]:
    """Microseconds per sample for each of ``repeats`` batches over a switching-step run."""
    p = model.Params.from_config(config.Config())
    voltage = profiles.voltage_profile("switching-step")
    volts = [voltage((k * dt) % 30.0) for k in range(samples)]
    out = []
    for _ in range(repeats):
        s = model.initial_state(p)
        t0 = time.perf_counter()
        for v in volts:
            s = model.step(p, s, v, dt)
        out.append((time.perf_counter() - t0) / samples * 1e6)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=30000, help="samples per batch (30 s)")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    p = model.Params.from_config(config.Config())
    per = bench(args.samples, args.repeats)
    med = statistics.median(per)
    print(f"plant step, dt 1 ms, {model.substeps_for(p, 0.001)} substeps, switching-step profile")
    print(f"  us/sample: median {med:.2f}  min {min(per):.2f}  max {max(per):.2f} "
          f"({args.repeats} x {args.samples} samples)")
    print(f"  real-time factor: {1000.0 / med:.0f}x  (target >= 50x, <= 20 us/sample)")


if __name__ == "__main__":
    main()
