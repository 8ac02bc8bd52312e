"""Replay speed on a real run's log: read it, re-run each estimator over it.

Records a lockstep run of --minutes (10 by default: 600,000 cycles at 1 kHz) on the embedded
rig, then times ``reader.read_log`` (messages/s) and ``replay.replay`` with the run's coupled
filter and with the paper's (cycles/s), checking that the coupled replay reproduces the online
estimates exactly.

    python tools/bench/replay.py [--minutes M] [--keep FILE.mcap]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from sma_hil import config
from sma_hil.log import reader
from sma_hil.log.replay import replay
from sma_hil.runtime import session


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--keep", metavar="FILE.mcap", help="keep the recorded log here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(args.keep) if args.keep else Path(tmp) / "run.mcap"
        t0 = time.perf_counter()
        outcome = session.execute(config.Config(), session.RunOptions(
            lockstep=True, duration_s=args.minutes * 60, log=str(path)))
        print(f"recorded {outcome.stats.cycles:,} cycles in lockstep in "
              f"{time.perf_counter() - t0:.1f} s ({path.stat().st_size / 1e6:.0f} MB)")
        t0 = time.perf_counter()
        log = reader.read_log(path)
        read_s = time.perf_counter() - t0
        print(f"  read_log: {read_s:.1f} s ({log.messages / read_s:,.0f} messages/s)")
        for kind in ("coupled", "paper"):
            t0 = time.perf_counter()
            result = replay(log, kind)
            elapsed = time.perf_counter() - t0
            diff = result.max_diff_online
            exact = kind == "coupled" and diff is not None and all(v == 0.0 for v in diff.values())
            print(f"  replay {kind:8s}: {elapsed:.1f} s, {len(result.seq) / elapsed:,.0f} "
                  f"cycles/s ({len(result.seq) / elapsed / 1000:.0f}x real time)"
                  + ("; reproduces the online estimates exactly" if exact else ""))


if __name__ == "__main__":
    main()
