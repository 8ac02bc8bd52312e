"""Real-time floor: how late the best periodic 1 kHz loop on this machine wakes, beside Python's.

Two loops with absolute 1 ms deadlines, run one after the other (alternating when repeated):

- cyclictest (Debian package rt-tests): one thread, 1000 us interval, memory locked and
  SCHED_FIFO 80 where allowed, falling back to fewer privileges; ``--default-system`` so that,
  like the Python loop, it leaves power management (/dev/cpu_dma_latency) alone. Its per-sample
  latencies are read from ``-v``. Note that cyclictest refuses to start at all without the right
  to use SCHED_FIFO (root, CAP_SYS_NICE or RLIMIT_RTPRIO >= 1), even with ``--policy=other``;
- a plain Python loop on :func:`sma_hil.rt.wait_until` (sleep to 150 us before the deadline,
  spin the rest), with the gc frozen and disabled, recording lateness = wake - deadline.

:func:`sma_hil.rt.tighten_timer_slack` is called first, so cyclictest (which inherits it)
sleeps with the same 1 us slack if it falls back to SCHED_OTHER. Both loops treat an overrun as
cyclictest does: a wake more than a period late skips the deadlines already past, so a stall is
one sample plus floor(latency / 1 ms) skipped periods.

Prints per run (and the medians when repeated): the wake latency p50, p99, p99.9 and max in us
over the samples; the missed periods (woken > 900 us late, or skipped), as a count and a percent
of all periods; the stalls (latency > 3 ms), as a count and the longest; the CPU steal time over
the run (the host running something else while this VM wanted a CPU, from /proc/stat) and how
busy the guest's CPUs were (tick-sampled, so a guide to other load on the guest: a 1 kHz loop's
own spinning aliases with the tick). Last, the Python loop's miss fraction over cyclictest's.

    python tools/bench/floor.py [--seconds S] [--repeats R]
"""

from __future__ import annotations

import argparse
import gc
import shlex
import shutil
import statistics
import time
from dataclasses import fields

import numpy as np
from benchkit import INTERVAL_US, MISS_US, STALL_US, Figures, cpu_times, figures, run_cyclictest

from sma_hil import rt


def python_loop(seconds: int) -> np.ndarray:
    """Lateness (us) of each wake of a 1 kHz loop on rt.wait_until, for ``seconds``."""
    period = INTERVAL_US * 1e-6
    late = np.empty(seconds * 1000 + 1)
    i = k = 0
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        start = time.perf_counter() + period
        end = start + seconds
        deadline = start
        while deadline < end:
            now = rt.wait_until(deadline)
            late[i] = (now - deadline) * 1e6
            i += 1
            k += 1 + int((now - deadline) // period)
            deadline = start + k * period
    finally:
        gc.enable()
        gc.unfreeze()
    return late[:i]


def row(name: str, f: Figures) -> str:
    return (f"  {name:<18} {f.samples:>7.0f} {f.p50:>7.1f} {f.p99:>7.1f} {f.p999:>8.1f} "
            f"{f.max:>9.1f} {f.missed:>7.0f} {f.miss_pct:>7.3f} {f.stalls:>6.0f} "
            f"{f.longest_ms:>8.1f} {f.steal_pct:>7.2f} {f.busy_pct:>6.1f}")


def median_figures(runs: list[Figures]) -> Figures:
    return Figures(*(statistics.median(getattr(r, f.name) for r in runs) for f in fields(Figures)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=int, default=60, help="seconds per run of each loop")
    ap.add_argument("--repeats", type=int, default=1, help="runs of each loop, alternating")
    args = ap.parse_args()
    slack = rt.tighten_timer_slack()
    have_cyclictest = shutil.which("cyclictest") is not None
    if not have_cyclictest:
        print("cyclictest: not on PATH, no floor measured; install it with "
              "`apt-get install -y rt-tests` (Debian/Ubuntu)")
    results: dict[str, list[Figures]] = {"cyclictest": [], "python": []}
    command = ""
    for _ in range(args.repeats):
        if have_cyclictest:
            cpu0 = cpu_times()
            cmd, late, error = run_cyclictest(args.seconds)
            command = shlex.join(cmd)
            if late is None:
                print(f"cyclictest: could not run ({error}); it needs the right to use "
                      "SCHED_FIFO: run as root or raise RLIMIT_RTPRIO to >= 1")
                have_cyclictest = False
            else:
                results["cyclictest"].append(figures(late, cpu_times() - cpu0))
        cpu0 = cpu_times()
        late = python_loop(args.seconds)
        results["python"].append(figures(late, cpu_times() - cpu0))

    print(f"1 kHz loop wake latency (wake - deadline), {args.seconds} s a run, "
          f"{args.repeats} run(s) each")
    if results["cyclictest"]:
        print(f"  cyclictest: {command}")
    print(f"  python: rt.wait_until (sleep to {rt.SPIN_S * 1e6:.0f} us before, spin), timer "
          f"slack 1 us {'set' if slack else 'NOT set'}, gc frozen and disabled")
    print(f"  latencies in us; missed: periods woken > {MISS_US:.0f} us late or skipped; "
          f"stalls: wakes > {STALL_US / 1000:.0f} ms late,")
    print("  longest in ms; steal, busy: % of all cores' time over the run")
    print(f"  {'':<18} {'samples':>7} {'p50':>7} {'p99':>7} {'p99.9':>8} {'max':>9} "
          f"{'missed':>7} {'miss %':>7} {'stalls':>6} {'longest':>8} {'steal %':>7} {'busy %':>6}")
    medians = {}
    for name, runs in results.items():
        for r, f in enumerate(runs, 1):
            print(row(f"{name} #{r}", f))
        if runs:
            medians[name] = median_figures(runs)
            if len(runs) > 1:
                print(row(f"{name} median", medians[name]))
    if "cyclictest" not in medians:
        print("  ratio of miss fractions python / cyclictest: n/a (no cyclictest run)")
    elif medians["cyclictest"].miss_pct == 0:
        bound = medians["python"].miss_pct / 100 * medians["cyclictest"].periods
        print(f"  ratio of miss fractions python / cyclictest: > {bound:.0f} (cyclictest missed "
              f"none of {medians['cyclictest'].periods:.0f} periods: taken as under one)")
    else:
        print(f"  ratio of miss fractions python / cyclictest: "
              f"{medians['python'].miss_pct / medians['cyclictest'].miss_pct:.2f}"
              f"{'  (medians)' if args.repeats > 1 else ''}")


if __name__ == "__main__":
    main()
