"""What the benchmarks share: the machine's speed, its real-time floor, a Foxglove client.

- :func:`plant_step_us`: the plant model's step per 1 ms sample, the reference of this
  machine's speed (it drifts by more than half with the machine's phase, so a benchmark prints
  it beside its own figures: a slow phase is told from a slow change);
- :func:`run_cyclictest`, :func:`cpu_times`, :func:`figures`: the machine's real-time floor,
  cyclictest's 1 kHz wake-ups and their figures (floor.py prints them beside a Python loop's,
  loop.py beside the loop's misses);
- :func:`printed`: what a child process printed (a device path, a port), or a clear exit;
- :func:`start_client`: a Foxglove WebSocket client in a process of its own, for the
  live-view benchmarks (loop.py, emulator.py). It is this file run as a script: it connects to
  the server on 127.0.0.1:PORT (subprotocol ``foxglove.sdk.v1``), subscribes to every channel
  it advertises and prints ``subscribed``; then takes the binary messages (waiting
  ``--delay-s`` after each: a slow client, its receive queue one message deep, so the server's
  queue fills and drops) until the server closes, and prints how many it took.

    python tools/bench/benchkit.py PORT [--delay-s S]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

import numpy as np
import websockets
from websockets.typing import Subprotocol

from sma_hil import config
from sma_hil.control import profiles
from sma_hil.plant import model


def plant_step_us(samples: int, repeats: int, dt_s: float = 0.001) -> list[float]:
    """Microseconds per sample of the plant step (the shipped parameters, ``dt_s`` a sample)
    for each of ``repeats`` batches of ``samples`` over a switching-step run."""
    p = model.Params.from_config(config.Config())
    voltage = profiles.voltage_profile("switching-step")
    volts = [voltage((k * dt_s) % 30.0) for k in range(samples)]
    out = []
    for _ in range(repeats):
        s = model.initial_state(p)
        t0 = time.perf_counter()
        for v in volts:
            s = model.step(p, s, v, dt_s)
        out.append((time.perf_counter() - t0) / samples * 1e6)
    return out


INTERVAL_US = 1000
#: A 1 kHz loop that wakes this late misses its deadline (us).
MISS_US = 900.0
#: A wake this late is a stall (us).
STALL_US = 3000.0
#: cyclictest's privileged options, best first: locked memory and SCHED_FIFO 80, then less.
PRIVILEGE_LADDER = (("-m", "-p", "80"), ("-p", "80"), ("--policy=other",))
SAMPLE_LINE = re.compile(r"^\s*0:\s*\d+:\s*(-?\d+)\s*$")


@dataclass
class Figures:
    """One run's wake figures: latencies in us, the longest stall in ms, shares in %."""

    samples: int
    periods: int
    p50: float
    p99: float
    p999: float
    max: float
    missed: int
    miss_pct: float
    stalls: int
    longest_ms: float
    steal_pct: float
    busy_pct: float


def cpu_times() -> np.ndarray:
    """Cumulative (busy, idle, steal) CPU ticks of all cores, from /proc/stat."""
    with open("/proc/stat") as fh:
        user, nice, system, idle, iowait, irq, softirq, steal = map(int, fh.readline().split()[1:9])
    return np.array([user + nice + system + irq + softirq, idle + iowait, steal])


def figures(late_us: np.ndarray, cpu: np.ndarray) -> Figures:
    """The figures of one run from its per-sample latencies and its CPU ticks (busy, idle,
    steal) over the run."""
    skipped = int(np.floor(late_us / INTERVAL_US).sum())
    periods = len(late_us) + skipped
    missed = int((late_us > MISS_US).sum()) + skipped
    stalls = late_us[late_us > STALL_US]
    p50, p99, p999 = np.percentile(late_us, [50, 99, 99.9])
    total = max(int(cpu.sum()), 1)
    return Figures(len(late_us), periods, p50, p99, p999, float(late_us.max()), missed,
                   100.0 * missed / periods, len(stalls),
                   float(stalls.max()) / 1000 if len(stalls) else 0.0,
                   100.0 * cpu[2] / total, 100.0 * cpu[0] / total)


def run_cyclictest(seconds: int) -> tuple[list[str], np.ndarray | None, str]:
    """Run cyclictest with the most privileged options that work: (command line, latencies in
    us, the last error line if no option set worked)."""
    error = ""
    for extra in PRIVILEGE_LADDER:
        cmd = ["cyclictest", "-t", "1", "-i", str(INTERVAL_US), "-D", str(seconds), "-v",
               "--default-system", *extra]
        with tempfile.TemporaryFile("w+") as out:
            proc = subprocess.run(cmd, stdout=out, stderr=subprocess.PIPE, text=True)
            out.seek(0)
            late = [int(m.group(1)) for m in map(SAMPLE_LINE.match, out) if m]
        if proc.returncode == 0 and late:
            return cmd, np.array(late, dtype=float), ""
        lines = proc.stderr.strip().splitlines()
        error = lines[0] if lines else f"exit status {proc.returncode}"
    return cmd, None, error


def printed(pattern: str, line: str, who: str, group: int = 0) -> str:
    """``group`` of ``pattern``'s first match in ``line``, a line a child process printed
    (``who``: its name for the message); SystemExit naming the line where it does not match."""
    m = re.search(pattern, line)
    if m is None:
        raise SystemExit(f"{who} did not print what was expected ({pattern!r}): {line.strip()!r}")
    return m.group(group)


def start_client(port: int, delay_s: float = 0.0) -> subprocess.Popen[str]:
    """A Foxglove client (this file) in another process on the server at 127.0.0.1:``port``,
    waiting ``delay_s`` after each message; its stdout is a pipe: ``subscribed``, then at the
    server's close the number of messages it took."""
    return subprocess.Popen([sys.executable, __file__, str(port), "--delay-s", str(delay_s)],
                            stdout=subprocess.PIPE, text=True)


async def take(port: int, delay_s: float) -> int:
    """Subscribe to everything on ``port``; the number of messages taken until it closed."""
    n = 0
    async with websockets.connect(f"ws://127.0.0.1:{port}",
                                  subprotocols=[Subprotocol("foxglove.sdk.v1")],
                                  max_size=None, max_queue=1 if delay_s > 0 else 16) as ws:
        try:
            async for frame in ws:
                if isinstance(frame, str):
                    op = json.loads(frame)
                    if op["op"] == "advertise":
                        subs = [{"id": c["id"], "channelId": c["id"]} for c in op["channels"]]
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                        print("subscribed", flush=True)
                else:
                    n += 1
                    if delay_s > 0:
                        await asyncio.sleep(delay_s)
        except websockets.ConnectionClosed:
            pass
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description="a Foxglove WebSocket client for the live-view "
                                 "benchmarks, run as its own process")
    ap.add_argument("port", type=int)
    ap.add_argument("--delay-s", type=float, default=0.0,
                    help="wait after each message (a slow client)")
    args = ap.parse_args()
    print(asyncio.run(take(args.port, args.delay_s)), flush=True)


if __name__ == "__main__":
    main()
