"""Plant step cost: microseconds per sample at dt = 1 ms with the default substeps.

Prints the median over repeated batches and the real-time factor (simulated seconds per wall
second). Target: at least 50x faster than real time (at most 20 us a 1 ms sample).

    python tools/bench/model.py [--samples N] [--repeats R]
"""

from __future__ import annotations

import argparse
import statistics

import benchkit

from sma_hil import config
from sma_hil.plant import model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=30000, help="samples per batch (30 s)")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    p = model.Params.from_config(config.Config())
    per = benchkit.plant_step_us(args.samples, args.repeats)
    med = statistics.median(per)
    print(f"plant step, dt 1 ms, {model.substeps_for(p, 0.001)} substeps, switching-step profile")
    print(f"  us/sample: median {med:.2f}  min {min(per):.2f}  max {max(per):.2f} "
          f"({args.repeats} x {args.samples} samples)")
    print(f"  real-time factor: {1000.0 / med:.0f}x  (target >= 50x, <= 20 us/sample)")


if __name__ == "__main__":
    main()
