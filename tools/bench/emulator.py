"""Emulator timing: the schedule of its ENCODER frames in real time, and lockstep speed.

Real time at the configured rate (1 kHz) for --seconds (60 by default): each ENCODER frame's
arrival at a trivial responder (which answers every sample with a PWM_CMD) against the rig's
schedule t0 + k dt (t0 from the earliest arrivals), as p50 / p99 / max deviation, and the
period between frames, for the emulator in-process (virtual bus, its own thread) and as its own
process (`sma-hil emulate --slcan-pty`). Lockstep: samples per second through the bus with the
same responder, in-process (threaded and pumped) and across processes.

The live view (``--only live``, what ``sma-hil emulate --live`` adds): the rig pumped in
lockstep with the responder, in wall-clock us a sample, without a view, with a view no client
watches and with one a client (another process) subscribed to every channel of, interleaved,
medians of --repeats; then the real-time schedule of ``sma-hil emulate --slcan-pty`` without
``--live``, with it and no client, and with it and that client watching (twice, interleaved).

    python tools/bench/emulator.py [--seconds S] [--lockstep-samples N] [--only SECTION]
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import threading
import time

import benchkit
import can
import numpy as np

from sma_hil import config
from sma_hil.rig import protocol
from sma_hil.rig.buses import Frame, open_bus, virtual_channel
from sma_hil.rig.emulator import Emulator


class Responder:
    """Answers each ENCODER frame with PWM_CMD at duty 0 and records arrival times."""

    def __init__(self, bus: can.BusABC, codec: protocol.Codec, period_us: float) -> None:
        self.bus, self.codec, self.period_us = bus, codec, period_us
        self.enc, self.cmd = codec["ENCODER"], codec["PWM_CMD"]
        self.arrivals: list[tuple[int, float]] = []
        self.counter = 0
        self.counter_range = self.cmd.counter_range()
        self.seq_modulus = 1 << self.cmd.bit_length("answers_seq")

    def start(self, lockstep: bool) -> None:
        status = None
        while status is None:
            msg = self.bus.recv(1.0)
            if msg is not None and msg.arbitration_id == self.codec["RIG_STATUS"].frame_id:
                got = self.codec.decode(msg.arbitration_id, bytes(msg.data))
                status = got.values if isinstance(got, protocol.Decoded) else None
        ctl = self.codec["RIG_CONTROL"]
        data = ctl.encode({"command": ctl.choice("command", "start"),
                           "mode": int(lockstep)}, counter=status["control_counter"] + 1)
        self.bus.send(Frame(arbitration_id=ctl.frame_id, data=data, is_extended_id=False))

    def serve(self, samples: int, pump=None) -> None:
        unwrap = protocol.Unwrapper(self.enc.bit_length("rig_time_us"))
        recv, clock = self.bus.recv, time.perf_counter
        while len(self.arrivals) < samples:
            if pump is not None:
                pump()
            msg = recv(0 if pump else 1.0)
            if msg is None:
                if pump is None:
                    raise TimeoutError("the emulator went silent")
                continue
            t = clock()
            if msg.arbitration_id != self.enc.frame_id:
                continue
            got = self.enc.decode(bytes(msg.data))
            if not isinstance(got, protocol.Decoded):
                raise ValueError(f"the emulator sent a bad ENCODER frame ({got.check})")
            seq = protocol.sample_index(unwrap.unwrap(int(got.values["rig_time_us"])),
                                        self.period_us)
            self.arrivals.append((seq, t))
            self.counter = (self.counter + 1) % self.counter_range
            data = self.cmd.encode({"duty": 0.0, "enable": 1,
                                    "answers_seq": seq % self.seq_modulus}, counter=self.counter)
            self.bus.send(Frame(arbitration_id=self.cmd.frame_id, data=data,
                                is_extended_id=False))


def schedule_figures(arrivals: list[tuple[int, float]], dt: float) -> dict[str, float]:
    seq = np.array([a[0] for a in arrivals], dtype=float)
    t = np.array([a[1] for a in arrivals])
    offset = np.min(t - seq * dt)
    dev_us = (t - seq * dt - offset) * 1e6
    period_us = np.diff(t) * 1e6
    return {"dev_p50": np.percentile(dev_us, 50), "dev_p99": np.percentile(dev_us, 99),
            "dev_max": dev_us.max(), "period_p50": np.percentile(period_us, 50),
            "period_p1": np.percentile(period_us, 1), "period_p99": np.percentile(period_us, 99),
            "lost": int(seq[-1] - seq[0] + 1 - len(seq))}


def in_process(cfg: config.Config, samples: int, lockstep: bool, pumped: bool = False,
               observer=None):
    codec = protocol.load()
    channel = virtual_channel()
    rig, host = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    emulator = Emulator(cfg, rig, codec=codec, lockstep=lockstep, observer=observer,
                        on_event=None if observer is None else observer.event,
                        host_thread=pumped)
    stop = threading.Event()
    thread = None
    if not pumped:
        thread = threading.Thread(target=emulator.serve, args=(stop,), daemon=True)
        thread.start()
    responder = Responder(host, codec, 1e6 / cfg.loop.rate_Hz)
    if pumped:
        while emulator.last_status_wall is None:      # its first RIG_STATUS, for start()
            emulator.pump()
    responder.start(lockstep)
    t0 = time.perf_counter()
    responder.serve(samples, pump=emulator.pump if pumped else None)
    elapsed = time.perf_counter() - t0
    stop.set()
    if thread is not None:
        thread.join(2)
    rig.shutdown()
    host.shutdown()
    return responder.arrivals, elapsed


def own_process(cfg: config.Config, samples: int, lockstep: bool, live: bool = False,
                client: bool = True):
    args = [sys.executable, "-m", "sma_hil", "emulate", "--slcan-pty"]
    args += ["--live", "127.0.0.1:0"] if live else []
    proc = subprocess.Popen(args + (["--lockstep"] if lockstep else []),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    watcher = None
    try:
        assert proc.stdout is not None and proc.stderr is not None
        device = benchkit.printed(r"/dev/pts/\d+", proc.stdout.readline(), "sma-hil emulate")
        if live:
            port = int(benchkit.printed(r"ws://127.0.0.1:(\d+)", proc.stderr.readline(),
                                        "sma-hil emulate --live", group=1))
            watcher = watch(port) if client else None
        bus = open_bus("slcan", device, 1_000_000)
        responder = Responder(bus, protocol.load(), 1e6 / cfg.loop.rate_Hz)
        responder.start(lockstep)
        t0 = time.perf_counter()
        responder.serve(samples)
        elapsed = time.perf_counter() - t0
        bus.shutdown()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=10)
        if watcher is not None:
            print(f"    (the client took {unwatch(watcher)} messages)")
    return responder.arrivals, elapsed


def watch(port: int) -> subprocess.Popen:
    """A Foxglove WebSocket client in another process, subscribed to every channel of the
    server on ``port`` (once it prints ``subscribed``) until the server goes away."""
    proc = benchkit.start_client(port)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "subscribed"
    time.sleep(0.2)
    return proc


def unwatch(client: subprocess.Popen) -> int:
    """How many messages ``client`` took, once its server went away."""
    out, _ = client.communicate(timeout=30)
    return int(out.split()[-1])


def live_cost(cfg: config.Config, samples: int, repeats: int) -> None:
    """The rig pumped in lockstep: us a sample without a view, with one unwatched and watched."""
    from sma_hil.log import live

    def pumped(view) -> tuple[float, float]:
        cpu = time.thread_time()
        _arrivals, elapsed = in_process(cfg, samples, True, pumped=True, observer=view)
        return elapsed / samples * 1e6, (time.thread_time() - cpu) / samples * 1e6

    def unwatched() -> tuple[float, float]:
        view = live.start_rig(("127.0.0.1", 0), cfg)
        try:
            return pumped(view)
        finally:
            view.close()

    def watched() -> tuple[float, float]:
        view = live.start_rig(("127.0.0.1", 0), cfg)
        client = watch(view.port)
        try:
            return pumped(view)
        finally:
            view.close()
            taken.append(unwatch(client))

    taken: list[int] = []
    cases = {"no view": lambda: pumped(None), "view, no client": unwatched,
             "view, a client on every topic": watched}
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in cases}
    for _ in range(repeats):
        for name, case in cases.items():
            times[name].append(case())
    base = np.median(times["no view"], axis=0)
    print(f"emulator lockstep pumped with a trivial responder, {samples} samples, "
          f"medians of {repeats} (us a sample: wall clock; CPU of the rig's thread)")
    for name, ts in times.items():
        wall, cpu = np.median(ts, axis=0)
        print(f"  {name:30s} wall {wall:7.2f} (+{wall - base[0]:6.2f})  cpu {cpu:7.2f} "
              f"(+{cpu - base[1]:6.2f}); walls {', '.join(f'{t[0]:.1f}' for t in ts)}")
    print(f"  the client took {', '.join(map(str, taken))} messages "
          f"({np.median(taken) / samples:.1f} a sample)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="real-time run length")
    ap.add_argument("--lockstep-samples", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=5, help="the live section's repetitions")
    ap.add_argument("--only", choices=("schedule", "lockstep", "live"))
    args = ap.parse_args()
    cfg = config.Config()
    dt = 1.0 / cfg.loop.rate_Hz
    n = int(args.seconds / dt)
    if args.only == "live":
        live_cost(cfg, args.lockstep_samples, args.repeats)
        print(f"emulator real time at {cfg.loop.rate_Hz:g} Hz for {args.seconds:g} s, own "
              "process, without --live and with it and a client on every topic (us)")
        for _ in range(2):
            for name, live, client in (("without --live", False, False),
                                       ("--live, no client", True, False),
                                       ("--live, a client", True, True)):
                arrivals, _ = own_process(cfg, n, False, live=live, client=client)
                f = schedule_figures(arrivals, dt)
                print(f"  {name:20s} deviation p50 {f['dev_p50']:7.1f}  p99 {f['dev_p99']:7.1f}"
                      f"  max {f['dev_max']:8.1f} | period p1 {f['period_p1']:7.1f}  p99 "
                      f"{f['period_p99']:7.1f} | lost {f['lost']}")
        return
    if args.only in (None, "schedule"):
        print(f"emulator real time at {cfg.loop.rate_Hz:g} Hz for {args.seconds:g} s "
              "(ENCODER arrival at a trivial responder; deviation from the rig's schedule, us)")
        for name, run in (("in-process (virtual bus)", lambda: in_process(cfg, n, False)),
                          ("own process (SLCAN pty)", lambda: own_process(cfg, n, False))):
            arrivals, _ = run()
            f = schedule_figures(arrivals, dt)
            print(f"  {name:26s} deviation p50 {f['dev_p50']:7.1f}  p99 {f['dev_p99']:7.1f}  "
                  f"max {f['dev_max']:8.1f} | period p1 {f['period_p1']:7.1f}  p50 "
                  f"{f['period_p50']:7.1f}  p99 {f['period_p99']:7.1f} | lost {f['lost']}")
    if args.only == "schedule":
        return
    m = args.lockstep_samples
    print(f"emulator lockstep, {m} samples with a trivial responder")
    for name, run in (("in-process, pumped", lambda: in_process(cfg, m, True, pumped=True)),
                      ("in-process, own thread", lambda: in_process(cfg, m, True)),
                      ("own process (SLCAN pty)", lambda: own_process(cfg, m, True))):
        arrivals, elapsed = run()
        print(f"  {name:26s} {len(arrivals) / elapsed:9.0f} samples/s "
              f"({len(arrivals) / elapsed * dt:.1f}x real time)")


if __name__ == "__main__":
    main()
