"""The emulated rig on real buses: frames both ways, the model's response, lockstep
reproducibility, the firmware watchdog, rejection of invalid frames.

The same checks run over python-can's virtual bus in-process, over the SLCAN pseudo-terminal
of an `sma-hil emulate --slcan-pty` process, and over SocketCAN vcan0 where the kernel has it.
"""

from __future__ import annotations

import math
import os
import threading
import time
from contextlib import contextmanager

import can
import pytest
from support.harness import HANG_S, emulate_process, wait_until
from support.rig_client import RigClient, accepted, lockstep_exchange

from sma_hil import config
from sma_hil.plant import model
from sma_hil.rig import protocol
from sma_hil.rig.buses import open_bus, pair, virtual_channel
from sma_hil.rig.emulator import Emulator
from sma_hil.rig.faults import FrameFaults, parse
from sma_hil.rig.firmware import Firmware, ObservedFirmware
from sma_hil.rig.schedules import LockstepSchedule, RealTimeSchedule

CFG = config.Config()
P = model.Params.from_config(CFG)
DT = 1.0 / CFG.loop.rate_Hz
PERIOD_US = DT * 1e6
CODEC = protocol.load()


@contextmanager
def in_process_rig(cfg=CFG, kind="virtual", **kwargs):
    """An Emulator thread on a fresh bus, and the host's bus on the same channel."""
    if kind == "virtual":
        channel = virtual_channel()
        rig = can.Bus(interface="virtual", channel=channel)
        host = can.Bus(interface="virtual", channel=channel)
    else:
        rig = can.Bus(interface="socketcan", channel="vcan0")
        host = can.Bus(interface="socketcan", channel="vcan0")
    emulator = Emulator(cfg, rig, codec=CODEC, **kwargs)
    stop = threading.Event()
    thread = threading.Thread(target=emulator.serve, args=(stop,), daemon=True)
    thread.start()
    try:
        yield emulator, RigClient(host, CODEC)
    finally:
        stop.set()
        thread.join(5)
        rig.shutdown()
        host.shutdown()


@contextmanager
def slcan_process_rig(*args: str):
    """`sma-hil emulate --slcan-pty` as its own process; yields (process, host client)."""
    with emulate_process(*args) as (proc, device):
        host = open_bus("slcan", device, 1_000_000)
        try:
            yield proc, RigClient(host, CODEC)
        finally:
            host.shutdown()


@contextmanager
def rig(kind: str, cfg: config.Config = CFG):
    if kind == "slcan-pty":
        with slcan_process_rig() as (_, client):
            yield client
    else:
        bus = "virtual" if kind == "virtual" else "socketcan"
        with in_process_rig(cfg, kind=bus) as (_, client):
            yield client


VCAN = pytest.param("vcan", marks=pytest.mark.vcan)
BUSES = ["virtual", "slcan-pty", VCAN]
DUTIES = [0.0] * 5 + [model.volts_to_duty(P, 9.0)] * 600 + [0.0] * 200


def _decoded(duty: float) -> float:
    """The duty the firmware decodes from a PWM_CMD carrying ``duty``."""
    return accepted(CODEC["PWM_CMD"].decode(CODEC["PWM_CMD"].encode(
        {"duty": duty, "enable": 1, "answers_seq": 0}))).values["duty"]


def _expected_counts(duties: list[float]) -> list[int]:
    """An independent run of the model with the duties the firmware decodes."""
    s = model.initial_state(P)
    counts = []
    for duty in duties:
        counts.append(round(s.theta_rad / (2 * math.pi / CFG.encoder.counts_per_rev)))
        s = model.step(P, s, model.duty_to_volts(P, _decoded(duty)), DT)
    counts.append(round(s.theta_rad / (2 * math.pi / CFG.encoder.counts_per_rev)))
    return counts


@pytest.mark.parametrize("kind", BUSES)
def test_lockstep_follows_the_model_and_reproduces(kind):
    with rig(kind) as client:
        first = lockstep_exchange(client, DUTIES, PERIOD_US)
        second = lockstep_exchange(client, DUTIES, PERIOD_US)
    counts = [f["counts"] for f in first]
    assert counts == [f["counts"] for f in second], "lockstep runs differ"
    assert counts == _expected_counts(DUTIES)
    assert [f["pwm_active"] for f in first[6:600]] == [1] * 594
    assert all(f["lockstep"] == 1 for f in first)


def test_lockstep_arm_moves_as_the_model_says():
    hot = CFG.replace(plant={"temp0_C": 76.0})
    p = model.Params.from_config(hot)
    duties = [model.volts_to_duty(p, 9.0)] * 1500
    with in_process_rig(hot) as (emulator, client):
        frames = lockstep_exchange(client, duties, PERIOD_US)
    theta = [f["counts"] * 2 * math.pi / CFG.encoder.counts_per_rev for f in frames]
    assert theta[-1] - theta[0] > 0.3, "the arm did not rise"
    states = [model.initial_state(p)]
    for duty in duties:
        states.append(model.step(p, states[-1], model.duty_to_volts(p, _decoded(duty)), DT))
    assert theta[-1] == pytest.approx(states[-1].theta_rad,
                                      abs=2 * math.pi / CFG.encoder.counts_per_rev)
    truth_a = [t for t in client.truth if t["message"] == "EMU_TRUTH_A"]
    truth_b = [t for t in client.truth if t["message"] == "EMU_TRUTH_B"]
    assert len(truth_a) >= len(duties) and len(truth_b) >= len(duties)
    for k in range(len(duties)):
        assert truth_a[k]["seq8"] == k % (1 << CODEC["EMU_TRUTH_A"].bit_length("seq8"))
        assert abs(truth_a[k]["theta_rad"] - states[k].theta_rad) <= 5.1e-7
        assert abs(truth_b[k]["temp_C"] - states[k].temp_C) <= 0.0051
        assert abs(truth_b[k]["xi"] - states[k].xi) <= 0.000051


class RigClock:
    """What the rig did, stamped with the rig's own clock (``time.perf_counter``, the clock
    its watchdog counts in), in its own thread: each sample taken, each command applied, each
    event; the Emulator's observer and event sink."""

    def __init__(self) -> None:
        self.log: list[tuple[str, int, float]] = []   # (what, sample or -1, perf_counter s)

    def sampled(self, k, counts, rig_time_us, truth) -> None:
        self.log.append(("sampled", k, time.perf_counter()))

    def applied(self, k, duty, enable, volts_V) -> None:
        self.log.append(("applied", k, time.perf_counter()))

    def frame(self, sent, frame_id, data) -> None:
        pass

    def event(self, level, kind, message) -> None:
        self.log.append((kind, -1, time.perf_counter()))


@pytest.mark.parametrize("kind", ["virtual", VCAN])
def test_watchdog_drives_zero_volts_and_recovers(kind):
    """Real time: at the shipped 1 kHz in-process, at 100 Hz on kernel SocketCAN (which may be
    a VM's emulated CPU, 20 times slower: 200 Hz failed there under load, the client's answer
    reaching the rig 3 samples after the frame it answered). The watchdog's facts are the
    rig's, asserted in the rig's clock (on a loaded machine the client's view of the samples
    lags the rig's by any amount): it fires more than the watchdog time after the last
    command arrived, the very next sample says so (0 V, fault), and a valid command clears it."""
    cfg = CFG if kind == "virtual" else CFG.replace(loop={"rate_Hz": 100.0})
    period_us = 1e6 / cfg.loop.rate_Hz
    watchdog = cfg.emulator.watchdog_s
    clock = RigClock()
    with in_process_rig(cfg, kind="virtual" if kind == "virtual" else "socketcan",
                        observer=clock, on_event=clock.event) as (emulator, client):
        client.control("start", lockstep=False)
        duty = model.volts_to_duty(P, 6.0)

        def driving() -> bool:
            """Answer the newest sample; whether the rig drives the wire (no fault)."""
            values = client.freshest_encoder()
            client.command(round(values["rig_time_us"] / period_us), duty)
            return values["pwm_active"] == 1 and values["fault"] == 0

        wait_until(driving, "the rig driving the wire under the client's commands")
        while True:                                # commands stop here
            values = client.next_encoder(timeout=HANG_S)
            if values["pwm_active"] == 0:
                break
        first_fault = round(values["rig_time_us"] / period_us)
        assert values["fault"] == 1
        status = wait_until(lambda: client.wait_status(HANG_S)["fault_watchdog"] and
                            client.status[-1], "a RIG_STATUS with the watchdog fault")
        assert status["state"] == 3
        # a valid command clears the fault and is applied: the rig drives the wire again
        wait_until(driving, "the rig driving the wire again after a valid command")
        client.control("stop", lockstep=False)
        log = list(clock.log)
    fires = [n for n, (what, _, _) in enumerate(log) if what == "rig_watchdog"]
    assert fires and emulator.stats.watchdog_trips == len(fires)
    for n in fires:            # every trip, the one the test made and any load made
        arrived = max([t for what, _, t in log[:n] if what in ("applied", "rig_start")])
        assert log[n][2] - arrived > watchdog, "watchdog early (in the rig's clock)"
        assert log[n][2] - arrived < 10 * watchdog, "watchdog late (in the rig's clock)"
    # the trip this test made is in the ENCODER frame of the very next sample
    assert [n for n in fires if next(k for what, k, _ in log[n:] if what == "sampled") ==
            first_fault]
    cleared = [n for n, (what, _, _) in enumerate(log) if what == "rig_watchdog_clear"]
    assert len(cleared) == len(fires) and all(c > f for c, f in zip(cleared, fires, strict=True))


def test_invalid_frames_are_rejected_counted_and_never_applied():
    with in_process_rig() as (emulator, client):
        client.control("start", lockstep=False)
        client.next_encoder()
        good = bytearray(client.command(0, 0.0, enable=False))
        client.next_encoder()
        hot = bytearray(CODEC["PWM_CMD"].encode(
            {"duty": 1.0, "enable": 1, "answers_seq": 1},
            counter=(client.cmd_counter + 1) % CODEC["PWM_CMD"].counter_range()))
        hot[3] ^= 0x40  # corrupt a duty bit: the checksum no longer matches
        client.send_raw(CODEC["PWM_CMD"].frame_id, bytes(hot))
        client.send_raw(CODEC["PWM_CMD"].frame_id, bytes(good))  # a repeated counter
        client.send_raw(0x123, b"\x00" * 8)  # an unknown id
        client.send_raw(CODEC["PWM_CMD"].frame_id, bytes(good[:5]))  # a short frame
        wait_until(lambda: sum(emulator.stats.rejected.values()) >= 4,
                   "the rig handling the four frames")
        assert emulator.duty == 0.0 and not emulator.enable
        assert emulator.stats.rejected == {"bad_crc": 1, "command_repeated": 1, "unknown_id": 1,
                                           "bad_length": 1}
        # the first RIG_STATUS sent after them counts them (earlier ones may still be queued)
        status = wait_until(lambda: client.wait_status(HANG_S)["rejected_frames"] >= 4 and
                            client.status[-1], "a RIG_STATUS counting the rejected frames")
        assert status["rejected_frames"] == 4


def test_rejected_frames_over_slcan_process():
    with slcan_process_rig() as (proc, client):
        client.control("start", lockstep=False)
        client.next_encoder()
        data = bytearray(client.command(0, 0.0, enable=False))
        data[4] ^= 1
        client.send_raw(CODEC["PWM_CMD"].frame_id, bytes(data))
        client.send_raw(CODEC["PWM_CMD"].frame_id, bytes(data[:3]))
        status = wait_until(lambda: (s := client.wait_status(HANG_S))["rejected_frames"] >= 2
                            and s, "a RIG_STATUS counting the two rejected frames")
        assert status["rejected_frames"] == 2
    assert proc.returncode == 130           # ended by the harness's SIGINT
    assert "bad_crc 1" in proc.err_text and "bad_length 1" in proc.err_text


def test_stop_after_goes_silent_and_spike_is_a_valid_frame():
    spec = parse("stop_after=50,spike=1,spike_counts=50")
    with in_process_rig(faults=spec) as (emulator, client):
        frames = lockstep_exchange_until_silent(client)
    assert len(frames) == 50
    base = [round(model.initial_state(P).theta_rad / (2 * math.pi / CFG.encoder.counts_per_rev))]
    assert all(f["counts"] == base[0] + 50 for f in frames)


def lockstep_exchange_until_silent(client: RigClient) -> list[dict]:
    client.control("start", lockstep=True)
    frames: list[dict] = []
    while True:
        try:
            values = client.next_encoder(timeout=0.5)
        except TimeoutError:
            return frames
        frames.append(values)
        client.command(round(values["rig_time_us"] / PERIOD_US), 0.0)


class ScheduledRig:
    """The firmware under one schedule on a synthetic clock, and a host that answers each new
    sample it receives intact with a PWM_CMD (duty by sample, arriving DT / 4 after it).

    Nothing here reads a clock: the real-time schedule is pumped at its own deadlines, the
    lockstep one at a standing time (so its liveness watchdog never passes)."""

    def __init__(self, lockstep: bool, faults: str = "", observer=None) -> None:
        self.sent: list[protocol.Decoded | protocol.Rejected] = []
        self.truth: list[tuple] = []

        def send(frame_id: int, data: bytes) -> None:
            self.sent.append(CODEC.decode(frame_id, data))

        self.fw = fw = (Firmware(CFG, CODEC, FrameFaults(parse(faults)), send)
                        if observer is None else
                        ObservedFirmware(CFG, CODEC, FrameFaults(parse(faults)), send, observer))
        fw.truth_sink = lambda k, s: self.truth.append((k, *s[:5]))
        ctl = CODEC["RIG_CONTROL"]
        fw.receive(ctl.frame_id, ctl.encode({
            "command": ctl.choice("command", "start"),
            "mode": ctl.choice("mode", "lockstep" if lockstep else "real_time")}, counter=1), 0.0)
        self.lockstep = lockstep
        self.schedule = LockstepSchedule(fw) if lockstep else RealTimeSchedule(fw)
        self.newest = -1
        self.counter = 0
        self.read = 0

    def answer(self, now_s: float, duty_of) -> None:
        cmd = CODEC["PWM_CMD"]
        for d in self.sent[self.read:]:
            if d.message != "ENCODER" or isinstance(d, protocol.Rejected):
                continue
            seq = protocol.sample_index(int(d.values["rig_time_us"]), PERIOD_US)
            if seq > self.newest:                  # a late, repeated or replayed frame: not
                self.newest = seq
                self.counter = (self.counter + 1) % cmd.counter_range()
                self.fw.receive(cmd.frame_id, cmd.encode({
                    "duty": duty_of(seq), "enable": 1,
                    "answers_seq": seq % (1 << cmd.bit_length("answers_seq"))},
                    counter=self.counter), now_s + DT / 4)
        self.read = len(self.sent)

    def run(self, samples: int, duty_of) -> None:
        now = 0.0
        for _ in range(10 * samples):          # a schedule that stalls fails, never hangs
            if self.fw.k >= samples:
                return
            due = self.schedule.pump(now)
            self.answer(now, duty_of)
            if not self.lockstep:
                now = due
        raise AssertionError(f"stalled at sample {self.fw.k}")

    def frames(self, message: str) -> list[tuple]:
        """(check, values but crc and the lockstep bit) of every ``message`` frame sent."""
        return [(d.check, isinstance(d, protocol.Decoded) and
                 {k: v for k, v in d.values.items() if k not in ("crc", "lockstep")})
                for d in self.sent if d.message == message]


SCHEDULE_FAULTS = ("drop=0.03,delay=0.03,duplicate=0.03,reorder=0.03,corrupt=0.03,replay=0.03,"
                   "spike=0.01,stuck_at_s=0.2,stuck_for_s=0.1,sag_at_s=0.5,sag_for_s=0.1,sag_V=8,"
                   "slip_at_s=0.7,seed=11")


def test_lockstep_and_real_time_give_one_sample_sequence():
    """At one seed, with a host answering every sample it receives, the firmware under the
    lockstep schedule and under the real-time one sends the same frames, sample for sample:
    the same encoder counts, faults and RIG_STATUS, the same truth; only the mode bit differs.
    (Lockstep advances at once past a sample its fault injection kept off the bus; in real
    time nobody answers that sample either, and the duty in force holds to the next.)"""
    def duty_of(seq: int) -> float:
        return model.volts_to_duty(P, 9.0 if seq < 600 else 4.0)

    rigs = {mode: ScheduledRig(mode, SCHEDULE_FAULTS) for mode in (True, False)}
    for rig in rigs.values():
        rig.run(1000, duty_of)
    lockstep, real_time = rigs[True], rigs[False]
    assert lockstep.frames("ENCODER") == real_time.frames("ENCODER")
    assert lockstep.frames("RIG_STATUS") == real_time.frames("RIG_STATUS")
    assert lockstep.truth == real_time.truth
    assert [t[0] for t in lockstep.truth] == list(range(len(lockstep.truth)))
    assert len(lockstep.truth) > 1000
    assert lockstep.fw.faults.counts == real_time.fw.faults.counts
    assert lockstep.fw.stats == real_time.fw.stats
    for rig, bit in ((lockstep, 1), (real_time, 0)):
        valid = [d.values for d in rig.sent
                 if d.message == "ENCODER" and isinstance(d, protocol.Decoded)]
        assert {v["lockstep"] for v in valid} == {bit}
    assert min(v for kind, v in lockstep.fw.faults.counts.items() if kind != "cmd_drop") > 0
    encoder = [v for _, v in lockstep.frames("ENCODER") if v]
    assert any(v["fault"] for v in encoder) and any(v["pwm_active"] for v in encoder)


class Heard:
    """A rig observer (:class:`sma_hil.rig.firmware.RigObserver`) keeping what it hears."""

    def __init__(self) -> None:
        self.samples: list[tuple] = []
        self.commands: list[tuple] = []
        self.frames: list[tuple[bool, int, bytes]] = []

    def sampled(self, k, counts, rig_time_us, truth) -> None:
        self.samples.append((k, counts, rig_time_us, truth))

    def applied(self, k, duty, enable, volts_V) -> None:
        self.commands.append((k, duty, enable, volts_V))

    def frame(self, sent, frame_id, data) -> None:
        self.frames.append((sent, frame_id, data))


@pytest.mark.parametrize("lockstep", [True, False])
def test_an_observer_hears_what_the_rig_does_and_changes_nothing(lockstep):
    """The observed firmware sends what the plain one sends, frame for frame, under every frame
    and signal fault; its observer hears each sample (the counts its intact ENCODER frames
    carry, the exact truth), each applied command (the sample it answers, its duty, the
    voltage then delivered) and every frame in and out."""
    def duty_of(seq: int) -> float:
        return model.volts_to_duty(P, 9.0 if seq < 600 else 4.0)

    heard = Heard()
    plain = ScheduledRig(lockstep, SCHEDULE_FAULTS)
    observed = ScheduledRig(lockstep, SCHEDULE_FAULTS, observer=heard)
    for rig in (plain, observed):
        rig.run(1000, duty_of)
    assert observed.sent == plain.sent and observed.truth == plain.truth
    assert observed.fw.stats == plain.fw.stats
    assert [CODEC.decode(i, d) for sent, i, d in heard.frames if sent] == observed.sent
    received = [CODEC.decode(i, d).message for sent, i, d in heard.frames if not sent]
    assert received == ["RIG_CONTROL"] + ["PWM_CMD"] * (len(received) - 1)
    assert [(k, *s[:5]) for k, _c, _t, s in heard.samples] == observed.truth
    by_time = {t: c for _k, c, t, _s in heard.samples}
    intact = [v for _, v in observed.frames("ENCODER") if v]
    assert intact and all(by_time[v["rig_time_us"]] == v["counts"] for v in intact)
    assert len(heard.commands) == observed.fw.stats.commands_applied > 900
    assert [k for k, *_ in heard.commands] == sorted({k for k, *_ in heard.commands})
    for k, duty, enable, _volts in heard.commands:
        assert duty == _decoded(duty_of(k)) and enable
    sag = observed.fw.faults.spec
    steady = [v for k, _d, _e, v in heard.commands
              if not sag.sag_at_s <= k * DT < sag.sag_at_s + sag.sag_for_s + 0.01]
    assert {9.0, 4.0} <= {round(v, 3) for v in steady} <= {0.0, 9.0, 4.0}


def test_the_real_time_schedule_keeps_absolute_deadlines_and_catches_up():
    """Sample k at t0 + k dt whatever the pumps' times; a late pump sends the missed samples in
    one burst, each with its own rig time, and the next deadline is where it always was."""
    rig = ScheduledRig(lockstep=False)
    t0 = 100.0
    assert rig.schedule.pump(t0) == t0 + DT          # sample 0 at once, advanced at t0 + dt
    assert rig.schedule.pump(t0 + 0.5 * DT) == t0 + DT
    assert len(rig.frames("ENCODER")) == 1
    due = rig.schedule.pump(t0 + 10.5 * DT)
    assert due == pytest.approx(t0 + 11 * DT, abs=1e-9)
    times = [v["rig_time_us"] for _, v in rig.frames("ENCODER")]
    assert times == [round(k * PERIOD_US) for k in range(11)]
    assert rig.schedule.pump(due) == pytest.approx(t0 + 12 * DT, abs=1e-9)
    assert rig.fw.k == 11


def test_the_lockstep_schedule_waits_for_the_answer_or_its_liveness_watchdog():
    """PROTOCOL.md: sample k+1 only once the command answering k is applied; with no answer the
    plant stays frozen until the liveness watchdog passes, then advances at 0 V with the
    watchdog fault (in RUNNING)."""
    rig = ScheduledRig(lockstep=True)
    fw, w = rig.fw, rig.fw.watchdog_s
    assert w == max(CFG.emulator.watchdog_s, protocol.LOCKSTEP_TIMEOUT_S)
    assert rig.schedule.pump(0.0) == w
    assert rig.schedule.pump(0.5 * w) == w and fw.k == 0
    rig.answer(0.6 * w, lambda seq: model.volts_to_duty(P, 9.0))
    assert rig.schedule.pump(0.6 * w) == pytest.approx(1.6 * w) and fw.k == 1
    assert fw.state == fw.STATE["running"] and not fw.fault_watchdog
    rig.schedule.pump(0.6 * w + 0.99 * w)
    assert fw.k == 1                                   # still waiting for the answer to 1
    rig.schedule.pump(0.6 * w + 1.01 * w)
    assert fw.k == 2 and fw.fault_watchdog and fw.volts == 0.0
    assert fw.stats.watchdog_trips == 1
    assert [v["fault"] for _, v in rig.frames("ENCODER")] == [0, 0, 1]


def _host_stalls_between_two_pumps(host_thread: bool) -> tuple[list[dict], list[str], Emulator]:
    """A lockstep rig on the pair bus, pumped by its host's thread as a run's embedded rig is,
    and a host answering each sample at once, as the run's loop does; but after answering
    sample 50 it pumps (the rig takes the command and sends sample 51, a RIG_STATUS queued
    behind it) and then its thread stalls 1.2 s (> LOCKSTEP_TIMEOUT_S), as the loop's does when
    the hand-off of the frame behind an ENCODER waits for a starved log writer. Returns the
    ENCODER values the host took (to sample 100), the rig's event kinds and the rig."""
    host_bus, rig_bus = pair()
    events: list[str] = []
    rig = Emulator(CFG, rig_bus, codec=CODEC, lockstep=True, host_thread=host_thread,
                   on_event=lambda level, kind, text: events.append(kind))
    client = RigClient(host_bus, CODEC)

    def read() -> protocol.Decoded | None:
        rig.pump()
        msg = host_bus.recv(timeout=0)
        return None if msg is None else accepted(CODEC.decode(msg.arbitration_id,
                                                              bytes(msg.data)))

    try:
        while client.ctl_counter is None:
            d = read()
            if d is not None and d.message == "RIG_STATUS":
                client.ctl_counter = int(d.values["control_counter"])
        client.control("start", lockstep=True)
        duty = model.volts_to_duty(P, 9.0)
        frames: list[dict] = []
        while len(frames) <= 100:
            d = read()
            if d is None or d.message != "ENCODER":
                continue
            frames.append(d.values)
            k = round(d.values["rig_time_us"] / PERIOD_US)
            client.command(k, duty)
            if k == 50:
                rig.pump()
                # the subject: the host's thread stalls longer than the lockstep timeout
                time.sleep(1.2 * protocol.LOCKSTEP_TIMEOUT_S)
        client.control("stop", lockstep=True)
        rig.pump()
    finally:
        host_bus.shutdown()
        rig_bus.shutdown()
    return frames, events, rig


def test_a_rig_pumped_in_its_hosts_thread_has_no_wall_clock_watchdog_in_lockstep():
    """The embedded rig cannot outlive its host: a stall of the thread both share is its host
    busy, and the rig waits for the answer to its sample however long it takes (no fault, the
    plant running on at 9 V sample after sample). The same rig built to run apart from its host
    (``host_thread`` False, as ``serve`` runs it) takes the stall for a dead host: its watchdog
    fires after LOCKSTEP_TIMEOUT_S and it goes on at 0 V with the fault flag."""
    frames, events, rig = _host_stalls_between_two_pumps(host_thread=True)
    assert [round(f["rig_time_us"] / PERIOD_US) for f in frames] == list(range(101))
    assert not any(f["fault"] for f in frames) and all(f["pwm_active"] for f in frames[1:])
    assert events == ["rig_start", "rig_stop"] and rig.stats.watchdog_trips == 0

    frames, events, rig = _host_stalls_between_two_pumps(host_thread=False)
    assert "rig_watchdog" in events and rig.stats.watchdog_trips == 1
    assert [f["fault"] for f in frames[50:53]] == [0, 0, 1]

    with pytest.raises(RuntimeError, match="pumped by its host"):
        Emulator(CFG, pair()[1], codec=CODEC, host_thread=True).serve(threading.Event())


def test_the_rig_reports_before_it_is_started():
    """Between streams RIG_STATUS goes out at its rate, the first one ending BOOT."""
    channel = virtual_channel()
    rig, host = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    try:
        emulator = Emulator(CFG, rig, codec=CODEC)
        assert emulator.last_status_wall is None and emulator.state == emulator.STATE["boot"]
        due = emulator.pump()
        assert emulator.last_status_wall is not None
        assert due == pytest.approx(emulator.last_status_wall + 1 / CFG.emulator.status_rate_Hz)
        msg = host.recv(1.0)
        status = CODEC.decode(msg.arbitration_id, bytes(msg.data))
        assert status.message == "RIG_STATUS" and status.values["state"] == emulator.STATE["idle"]
        assert emulator.pump() == due and host.recv(0) is None
    finally:
        rig.shutdown()
        host.shutdown()


def test_emulate_bad_input_exit_2(cli):
    for args in (["--faults", "drop=2"], ["--faults", "bogus=1"], ["-i", "nonsense", "-c", "x"],
                 ["--slcan-pty", "-i", "virtual"], ["--rate", "5"]):
        res = cli("emulate", *args, timeout=30)
        assert res.returncode == 2, (args, res.stderr)
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr


def test_pty_closed_without_host_drops_frames_and_does_not_block():
    from sma_hil.rig.slcan import SlcanPtyBus

    bus = SlcanPtyBus()
    try:
        for _ in range(10000):
            bus.send(can.Message(arbitration_id=0x11, data=bytes(8), is_extended_id=False))
        assert bus.dropped_tx == 10000 and not bus.is_open
        assert os.path.exists(bus.device)
    finally:
        bus.shutdown()


def test_full_pty_drops_whole_lines_never_pieces():
    """A host that stops reading fills the device: frames are then dropped whole, and every line
    the host reads afterwards is one complete frame (a piece of one line run into the next reads
    as a bad payload in python-can's slcan client)."""
    import re

    from sma_hil.rig.slcan import SlcanPtyBus

    bus = SlcanPtyBus()
    host = os.open(bus.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        os.write(host, b"O\r")
        bus.recv(0.1)
        assert bus.is_open
        for i in range(20000):
            payload = (i * 2654435761 % 2**64).to_bytes(8, "big")
            bus.send(can.Message(arbitration_id=0x11, data=payload, is_extended_id=False))
        assert bus.dropped_tx > 0
        received = bytearray()
        for _ in range(3):
            while True:
                try:
                    chunk = os.read(host, 65536)
                except BlockingIOError:
                    break
                received += chunk
            bus.send(can.Message(arbitration_id=0x11, data=bytes(8), is_extended_id=False))
        lines = bytes(received).split(b"\r")
        assert lines[-1] == b""
        frames = [line for line in lines[:-1] if line]
        assert len(frames) + bus.dropped_tx >= 20000
        bad = [line for line in frames if not re.fullmatch(rb"t0118[0-9A-F]{16}", line)]
        assert not bad, bad[:3]
    finally:
        os.close(host)
        bus.shutdown()


@pytest.mark.slow
def test_the_stock_slcan_client_under_load_reads_only_whole_frames():
    """python-can's own slcan client (one byte per read, not BufferedSlcanBus) on the pty while
    two processes burn both CPUs and the rig sends faster than the client reads: the device
    fills and frames are dropped, but every frame the client reads is one the rig sent, whole
    (a piece of a line once made it raise ValueError from fromhex)."""
    import subprocess
    import sys

    from can.interfaces.slcan import slcanBus

    from sma_hil.rig.slcan import SlcanPtyBus

    def payload(i: int) -> bytes:
        return i.to_bytes(4, "big") + (i * 2654435761 % 2**32).to_bytes(4, "big")

    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    rig = SlcanPtyBus()
    client = slcanBus(channel=rig.device, bitrate=1_000_000, sleep_after_open=0)
    stop = threading.Event()

    def send() -> None:
        i = 0
        while not stop.is_set():
            rig.recv(0)                                  # serve the client's commands
            rig.send(can.Message(arbitration_id=0x11, data=payload(i), is_extended_id=False))
            i += 1
            if i % 64 == 0:
                time.sleep(0.0005)  # the subject: bursts of 64 frames, faster than a read

    sender = threading.Thread(target=send, daemon=True)
    try:
        # rig.recv serves the client's open command
        wait_until(lambda: rig.is_open or (rig.recv(0.05), rig.is_open)[1],
                   "the client opening the channel", poll_s=0)
        sender.start()
        got = []
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            msg = client.recv(0.5)
            if msg is not None:
                got.append(msg)
    finally:
        stop.set()
        sender.join(5)
        client.shutdown()
        rig.shutdown()
        for b in burners:
            b.kill()
            b.wait()
    assert len(got) > 500 and rig.dropped_tx > 0, (len(got), rig.dropped_tx)
    for msg in got:
        i = int.from_bytes(msg.data[:4], "big")
        assert msg.arbitration_id == 0x11 and bytes(msg.data) == payload(i), msg
    indices = [int.from_bytes(m.data[:4], "big") for m in got]
    assert indices == sorted(set(indices)), "frames out of order or repeated"


@pytest.mark.parametrize("rig_Hz,host_Hz", [(2000.0, 1000.0), (1000.0, 500.0), (200.0, 1000.0)])
def test_a_host_at_another_rate_than_the_rig_refuses_to_start(tmp_path, rig_Hz, host_Hz):
    """The rig reports its period in RIG_STATUS; a run at another rate stops before the rig
    starts (InputError: exit 2 at the CLI), with the reason logged and the log closed."""
    from support.harness import rig_thread
    from support.logs import read_topics

    from sma_hil.errors import InputError
    from sma_hil.runtime import session

    with rig_thread(CFG.replace(loop={"rate_Hz": rig_Hz}), codec=CODEC) as (emulator, channel):
        log = tmp_path / "run.mcap"
        with pytest.raises(InputError) as err:
            session.execute(CFG, session.RunOptions(
                interface="virtual", channel=channel, rate_Hz=host_Hz, duration_s=0.5,
                log=str(log)))
        assert emulator.stats.samples == 0 and not emulator.streaming and not emulator.enable
    text = str(err.value)
    assert f"{rig_Hz:g} Hz" in text and f"{host_Hz:g} Hz" in text and "--rate" in text
    assert "\n" not in text
    topics = read_topics(log)
    assert [e["kind"] for e in topics["/events"] if e["level"] == "error"] == ["rate_mismatch"]
    assert not topics.get("/rig/encoder")


def test_rate_mismatch_across_processes_exits_2(cli, tmp_path):
    """`sma-hil emulate --slcan-pty --rate 2000` against a 1000 Hz host: exit 2, one line (it
    once "completed" with every frame misplaced); at the rig's rate the run completes."""
    with emulate_process("--rate", "2000") as (proc, device):
        common = ("run", "-i", "slcan", "-c", device, "--duration", "0.3", "-q")
        res = cli(*common, "--log", str(tmp_path / "refused.mcap"), timeout=60)
        assert res.returncode == 2, res.stderr
        (line,) = res.stderr.strip().splitlines()
        assert "2000 Hz" in line and "1000 Hz" in line and "Traceback" not in line
        ok = cli(*common, "--rate", "2000", "--log", str(tmp_path / "ok.mcap"), timeout=60)
        assert ok.returncode == 0, ok.stderr


def test_an_extended_id_is_never_a_protocol_frame():
    """PROTOCOL.md: every frame of the protocol has a standard (11-bit) id; an extended frame
    with the id of PWM_CMD is unknown_id, not a command."""
    bus = can.Bus(interface="virtual", channel=virtual_channel())
    rig = Emulator(CFG, bus, codec=CODEC)
    try:
        cmd = CODEC["PWM_CMD"]
        data = cmd.encode({"duty": 0.5, "enable": 1, "answers_seq": 0}, counter=1)
        rig.handle(can.Message(arbitration_id=cmd.frame_id, data=data, is_extended_id=True))
        assert rig.stats.rejected == {"unknown_id": 1} and rig.stats.commands_applied == 0
        rig.handle(can.Message(arbitration_id=cmd.frame_id, data=data, is_extended_id=False))
        assert rig.stats.rejected == {"unknown_id": 1} and rig.stats.commands_applied == 1
    finally:
        bus.shutdown()
