"""The whole loop: real-time latency, misses and per-stage split; lockstep speed.

Real time at the configured rate (1 kHz) for --seconds (60 by default), the default profile and
the coupled EKF, with the recorder writing its log, in two set-ups: the emulator in-process on
the embedded pair bus (pumped in the loop's thread, as `sma-hil run` does), and the emulator in
its own process over the SLCAN pseudo-terminal. Both run as `sma-hil run` does: the loop pinned
to one CPU with the log writer off it (unless --no-pin; the emulator process is left to the
scheduler: on two CPUs there is none to spare for it) and under SCHED_FIFO where permitted (unless
--no-fifo). For each: latency from frame received to command sent (p50, p99, p99.9, max),
deadline misses, and the per-stage split (decode, estimator correction, control and safety,
encode and send, then after the send the estimator's prediction and the recorder hand-off),
medians and p99 in microseconds. Beside them, the machine's floor for the same length of time:
cyclictest's 1 kHz wake-ups (tools/bench/floor.py), and the loop's misses as a multiple of its.
Then lockstep: simulated seconds per wall second for the whole stack with logging (embedded
rig: the whole `sma-hil run --lockstep` process from its banner to its exit, summary included,
the median of three runs, beside the plant model step's cost measured just before as a
reference of the machine's speed, which drifts; and the SLCAN process). Then the live view
(``sma-hil run --live``) side by side: real-time in-process runs of --live-seconds without it,
serving with no client, and serving a slow client (a websockets client in its own process that
subscribes to every channel and takes a message every 10 ms, a 70th of what a run sends), the
three interleaved --live-repeats times (encoder timeout and rig watchdog 0.5 s: a loaded
machine's stall must not end a run early): latency percentiles, the cycle's own work (frame
received to recorder hand-off done) and its hand-off, misses; medians, and each against the
run without. Every run is assembled by :class:`sma_hil.runtime.session.Run`, as the command
line's.

    python tools/bench/loop.py [--seconds S] [--lockstep-seconds S] [--no-pin] [--no-fifo]
                               [--no-floor] [--live-seconds S] [--live-repeats N]
                               [--only realtime|lockstep|live ...]
"""

from __future__ import annotations

import argparse
import gc
import io
import shlex
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import benchkit
import numpy as np

from sma_hil import config, rt
from sma_hil.runtime import session
from sma_hil.runtime.loop import Loop
from sma_hil.runtime.probe import StageProbe

STAGES = ("decode", "correct", "control+safety", "encode+send", "predict",
          "recorder hand-off")


def _report(name: str, loop: Loop, probe: StageProbe, floor_pct: float | None) -> None:
    log = probe.rows()
    lat = (log[:, 4] - log[:, 0]) * 1e6
    p50, p99, p999 = np.percentile(lat, [50, 99, 99.9])
    n = loop.stats.cycles
    pct = 100 * loop.stats.deadline_misses / max(n, 1)
    ratio = f", {pct / floor_pct:.2f}x cyclictest's" if floor_pct else ""
    print(f"  {name}: {n} cycles, latency p50 {p50:.1f}  p99 {p99:.1f}  p99.9 {p999:.1f}  "
          f"max {lat.max():.1f} us; misses {loop.stats.deadline_misses} ({pct:.3f} %{ratio})")
    # Where the misses come from: a frame that arrives most of a period after its slot in the
    # rig's schedule (phase: the earliest arrival, as the loop counts) leaves no time to answer.
    period = loop.dt_s
    k = np.arange(len(log))
    phase = np.min(log[:, 0] - k * period)
    slot = phase + k * period
    missed = log[:, 4] - slot > period
    late = log[:, 0] - slot > 0.9 * period
    print(f"    recounted from the stage times: {int(missed.sum())} misses, of which "
          f"{int((missed & late).sum())} answered frames that came more than 0.9 periods late "
          "(the process was not running, or the rig sent late)")
    split = np.diff(log, axis=1) * 1e6
    cells = "  ".join(f"{s} {np.median(split[:, i]):.1f}/{np.percentile(split[:, i], 99):.1f}"
                      for i, s in enumerate(STAGES))
    print(f"    per stage, median/p99 us: {cells}")


def _bench_run(cfg: config.Config, opts: session.RunOptions, floor_pct: float | None,
               name: str) -> None:
    """One real-time run as ``sma-hil run`` assembles and schedules it (:class:`session.Run`:
    pinned and SCHED_FIFO as the configuration says), with the loop's stage times kept."""
    gc.collect()
    with session.Run(cfg, opts, out=io.StringIO()) as run:
        loop = run.loop
        assert loop is not None
        probe = StageProbe().attach(loop)
        run.execute()
    _report(f"{name}; {run.scheduling}", loop, probe, floor_pct)


def realtime_in_process(cfg: config.Config, tmp: Path, floor_pct: float | None) -> None:
    _bench_run(cfg, session.RunOptions(log=str(tmp / "rt.mcap")), floor_pct,
               "in-process (pair bus, pumped rig)")


def _slcan_emulator(*args: str) -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen([sys.executable, "-m", "sma_hil", "emulate", "--slcan-pty", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert proc.stdout is not None
    return proc, benchkit.printed(r"/dev/pts/\d+", proc.stdout.readline(), "sma-hil emulate")


def realtime_own_process(cfg: config.Config, tmp: Path, floor_pct: float | None) -> None:
    proc, device = _slcan_emulator()
    try:
        _bench_run(cfg, session.RunOptions(interface="slcan", channel=device,
                                           log=str(tmp / "rt-slcan.mcap")),
                   floor_pct, "own process (SLCAN pty)")
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(10)


def machine_floor(seconds: float) -> float | None:
    """cyclictest's miss percentage over ``seconds`` (tools/bench/floor.py), or None."""
    if shutil.which("cyclictest") is None:
        print("  machine floor: cyclictest not on PATH (apt-get install rt-tests); skipped")
        return None
    cpu0 = benchkit.cpu_times()
    cmd, late, error = benchkit.run_cyclictest(max(1, round(seconds)))
    if late is None:
        print(f"  machine floor: cyclictest could not run ({error}); skipped")
        return None
    f = benchkit.figures(late, benchkit.cpu_times() - cpu0)
    print(f"  machine floor, {shlex.join(cmd)}: wake latency p50 {f.p50:.0f}  p99 {f.p99:.0f}  "
          f"max {f.max:.0f} us; misses {f.missed} ({f.miss_pct:.3f} %), stalls > 3 ms "
          f"{f.stalls} (longest {f.longest_ms:.1f} ms)")
    return f.miss_pct or None


def _whole_process(args: list[str]) -> float:
    """Seconds from ``sma-hil run ARGS -q``'s banner (the set-up done, the rig answering) to
    the process's exit (the cycle, the log's close and the printed summary)."""
    proc = subprocess.Popen([sys.executable, "-m", "sma_hil", "run", *args, "-q"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    line = proc.stderr.readline()
    t0 = time.perf_counter()
    if not line.startswith("sma-hil run:"):
        proc.kill()
        raise SystemExit(f"bench/loop.py: sma-hil run did not start: {line.strip()}")
    proc.stderr.read()
    proc.wait()
    return time.perf_counter() - t0


def lockstep(cfg: config.Config, tmp: Path, repeats: int = 3) -> None:
    # This machine's speed drifts by half over minutes: the plant step's cost, measured here,
    # tells a slow phase from a slow change (tools/bench/model.py; 4.47 us on 2026-12-14).
    step_us = statistics.median(benchkit.plant_step_us(20000, 3))
    print(f"  machine reference: plant model step {step_us:.2f} us/sample (benchkit.plant_step_us)")
    factors = []
    for _ in range(repeats):
        wall = _whole_process(["--lockstep", "--duration", f"{cfg.loop.duration_s:g}",
                               "--log", str(tmp / "ls.mcap"), "--force"])
        factors.append(cfg.loop.duration_s / wall)
    print(f"  embedded rig, logging, the whole `sma-hil run --lockstep` process: median "
          f"{statistics.median(factors):.1f}x real time (runs: "
          f"{', '.join(f'{f:.1f}' for f in factors)}; {cfg.loop.duration_s:g} s simulated "
          "each, from its banner to its exit: start-up excluded, summary and close included)")
    proc, device = _slcan_emulator()
    try:
        t0 = time.perf_counter()
        outcome = session.execute(cfg, session.RunOptions(
            interface="slcan", channel=device, lockstep=True, log=str(tmp / "ls-slcan.mcap")),
            out=io.StringIO())
        wall = time.perf_counter() - t0
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(10)
    sim = outcome.stats.cycles / cfg.loop.rate_Hz
    print(f"  SLCAN process, logging: {sim:.1f} s simulated in {wall:.2f} s wall: "
          f"{sim / wall:.1f}x real time")


LIVE_MODES = ("without --live", "--live, no client", "--live, slow client")


def _live_run(cfg: config.Config, tmp: Path, mode: str) -> tuple[np.ndarray, int, int, str]:
    """One real-time in-process run in ``mode`` (:data:`LIVE_MODES`): its latency p50, p99 and
    p99.9, the median of the cycle's whole work (frame received to recorder hand-off done) and
    of its hand-off (us); deadline misses, cycles and how it ended."""
    opts = session.RunOptions(log=str(tmp / "live.mcap"), force=True,
                              live_view=None if mode == LIVE_MODES[0] else "127.0.0.1:0")
    gc.collect()
    client = None
    with session.Run(cfg, opts, out=io.StringIO()) as run:
        try:
            assert run.loop is not None and run.recorder is not None
            loop = run.loop
            if mode == LIVE_MODES[2]:
                address = run.recorder.live_address
                assert address is not None
                # a slow client: subscribes to every channel, takes a message every 10 ms
                client = benchkit.start_client(address[1], delay_s=0.01)
                rt.keep_off(client.pid, run.cpu)    # as the writer: off the cycle's CPU
                if client.stdout is None or client.stdout.readline().strip() != "subscribed":
                    raise SystemExit("bench/loop.py: the slow client did not subscribe")
            probe = StageProbe().attach(loop)
            outcome = run.execute()
        finally:
            if client is not None:
                client.kill()
                client.wait()
    log = probe.rows()
    lat = (log[:, 4] - log[:, 0]) * 1e6
    work = np.median(log[:, -1] - log[:, 0]) * 1e6          # received to handed off
    hand_off = np.median(log[:, -1] - log[:, -2]) * 1e6
    return np.array([*np.percentile(lat, [50, 99, 99.9]), work, hand_off]), \
        loop.stats.deadline_misses, loop.stats.cycles, outcome.reason


def live_side_by_side(cfg: config.Config, tmp: Path, repeats: int) -> None:
    got: dict[str, list[tuple[np.ndarray, int, int, str]]] = {m: [] for m in LIVE_MODES}
    for r in range(repeats):
        for mode in LIVE_MODES if r % 2 == 0 else LIVE_MODES[::-1]:
            got[mode].append(_live_run(cfg, tmp, mode))
    base = np.median([g[0] for g in got[LIVE_MODES[0]]], axis=0)
    for mode, runs in got.items():
        p = np.median([g[0] for g in runs], axis=0)
        runs_text = ", ".join(f"{g[1]}/{g[2]}{'' if g[3] == 'completed' else ' ' + g[3]}"
                              for g in runs)
        print(f"  {mode:20s}: latency p50 {p[0]:6.1f}  p99 {p[1]:6.1f}  p99.9 {p[2]:7.1f} us "
              f"({p[0] / base[0]:.2f} / {p[1] / base[1]:.2f} / {p[2] / base[2]:.2f}x without); "
              f"cycle's work p50 {p[3]:.1f} us, its hand-off {p[4]:.2f} us "
              f"({p[3] / base[3]:.2f} / {p[4] / base[4]:.2f}x); misses/cycles {runs_text}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="real-time run length")
    ap.add_argument("--lockstep-seconds", type=float, default=30.0)
    ap.add_argument("--no-pin", action="store_true",
                    help="leave the loop and the log writer to the scheduler (loop.pin_cpu off)")
    ap.add_argument("--no-fifo", action="store_true",
                    help="normal scheduling for the real-time runs (loop.rt_priority 0)")
    ap.add_argument("--no-floor", action="store_true", help="skip the cyclictest floor")
    ap.add_argument("--live-seconds", type=float, default=15.0,
                    help="length of each run of the live view's comparison")
    ap.add_argument("--live-repeats", type=int, default=3)
    ap.add_argument("--only", nargs="+", choices=("realtime", "lockstep", "live"),
                    default=("realtime", "lockstep", "live"), help="the parts to run")
    args = ap.parse_args()
    base = config.Config()
    if args.no_pin:
        base = base.replace(loop={"pin_cpu": False})
    if args.no_fifo:
        base = base.replace(loop={"rt_priority": 0})
    cpu = rt.cycle_cpu(base.loop.cpu) if base.loop.pin_cpu else None
    with tempfile.TemporaryDirectory() as tmp:
        placement = 'unpinned' if cpu is None else f'on CPU {cpu}, log writer off it'
        if "realtime" in args.only:
            cfg = base.replace(loop={"duration_s": args.seconds})
            print(f"real time at {cfg.loop.rate_Hz:g} Hz for {args.seconds:g} s, "
                  f"{cfg.loop.profile}, {cfg.estimator.kind} EKF, logging, loop {placement}; "
                  f"targets: p99 latency < {0.1e6 / cfg.loop.rate_Hz:.0f} us, misses < 0.1 %")
            floor_pct = None if args.no_floor else machine_floor(args.seconds)
            realtime_in_process(cfg, Path(tmp), floor_pct)
            realtime_own_process(cfg, Path(tmp), floor_pct)
        if "lockstep" in args.only:
            print(f"lockstep, {args.lockstep_seconds:g} s simulated (target >= 10x real time)")
            lockstep(base.replace(loop={"duration_s": args.lockstep_seconds}), Path(tmp))
        if "live" in args.only:
            print(f"live view, real time in-process, {args.live_seconds:g} s each, loop "
                  f"{placement}; {args.live_repeats} rounds interleaved, medians")
            # the timing is the subject, not the timeouts: a loaded machine's stall must not
            # end a run early (the shipped 50 ms are for a bench machine)
            live_side_by_side(base.replace(loop={"duration_s": args.live_seconds},
                                           safety={"encoder_timeout_s": 0.5},
                                           emulator={"watchdog_s": 0.5}), Path(tmp),
                              args.live_repeats)


if __name__ == "__main__":
    main()
