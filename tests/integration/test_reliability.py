"""The fault matrix in-process: every injected fault on a real run of the loop against the
embedded emulated rig over python-can's virtual bus (lockstep, and real time where the fault is
about time), asserted on the run's exit code, its log (an event per detection, the counts in
``review.summary``) and the commands it put on the wire. docs/RELIABILITY.md is the table.

Frame faults are checked against :mod:`reception`, which works out from PROTOCOL.md alone which
frames the host must take and reject. Cases tests/test_loop.py already makes (each trip cause
once, signals on the embedded rig, the controller's output clamp) are not repeated here.
"""

from __future__ import annotations

import io
import math
import re
import time

import can
import numpy as np
import pytest
from can.interfaces.virtual import VirtualBus
from support.harness import (
    CFG,
    assert_safe,
    check_reception,
    event_seq,
    events_of,
    injected,
    rig_thread,
    run,
    then,
    wait_until,
)
from support.logs import read_topics

from sma_hil.log import review
from sma_hil.rig import protocol
from sma_hil.rig.buses import virtual_channel
from sma_hil.runtime import session

#: A rig that starts hot, so under 9 V the arm rises through 0.9 rad in 3 s: the estimator has
#: motion to track and a lost or wrong sample matters.
CODEC = protocol.load()
HOT = CFG.replace(plant={"temp0_C": 70.0})
MOVING = {"profile": "constant:volts=9", "duration_s": 3.0}
END_SEQ = 3000
#: Real-time cases widen the watchdog and the encoder timeout so that a scheduling stall on a
#: shared 2-core CI machine does not end a run whose subject is something else; the timeouts
#: have their own cases.
HOT_RT = HOT.replace(emulator={"watchdog_s": 0.5}, safety={"encoder_timeout_s": 0.5})


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """The same run without faults: the reference for the estimator's figures and the truth."""
    outcome, topics = run(tmp_path_factory.mktemp("clean"), HOT, lockstep=True, **MOVING)
    assert outcome.exit_code == 0 and outcome.stats.cycles == END_SEQ + 1
    summary = review.summary(outcome.log_path)
    summary["truth_temp_C"] = {m["seq"]: m["temp_C"] for m in topics["/plant/truth"]}
    return summary


FRAME_FAULTS = {
    "drop 1%": "drop=0.01,seed=1",
    "drop 10%": "drop=0.1,seed=2",
    "delay 10% by 2 periods": "delay=0.1,delay_periods=2,seed=3",
    "duplicate 5%": "duplicate=0.05,seed=4",
    "reorder 5%": "reorder=0.05,seed=5",
    "corrupt 5%": "corrupt=0.05,seed=6",
    "replay 2% age 5 (counter stale)": "replay=0.02,replay_age=5,seed=7",
    "replay 2% age 10 (counter skipped, seq stale)": "replay=0.02,replay_age=10,seed=8",
    "replay 2% age 15 (counter in order, seq stale)": "replay=0.02,replay_age=15,seed=9",
    "replay 2% age 16 (counter repeated)": "replay=0.02,replay_age=16,seed=10",
    "everything at once": "drop=0.03,delay=0.03,duplicate=0.03,reorder=0.03,corrupt=0.03,"
                          "replay=0.03,seed=11",
}


def check_frame_fault_run(outcome, topics, spec: str, clean: dict | None) -> None:
    """The run took exactly the frames PROTOCOL.md says, logged every rejection and gap, and
    carried on (exit 0, no trip) with an estimator as good as without the faults."""
    assert outcome.exit_code == 0 and outcome.trip is None, (outcome.trip, outcome.trip_detail)
    want = check_reception(outcome.log_path, topics, spec, END_SEQ, injected(topics))
    assert outcome.stats.cycles == len(want.taken)
    assert outcome.stats.rejected == dict(want.rejected)
    assert outcome.stats.missing_samples == want.missing
    if clean is not None:
        summary = review.summary(outcome.log_path)
        for state in ("theta_rad", "temp_C"):
            assert summary["rms_error"][state] < 1.5 * clean["rms_error"][state], state
        assert summary["nis"]["within_95"] > 0.9 * clean["nis"]["within_95"]


@pytest.mark.parametrize("spec", FRAME_FAULTS.values(), ids=FRAME_FAULTS.keys())
def test_frame_faults_lockstep(tmp_path, clean, spec):
    outcome, topics = run(tmp_path, HOT, lockstep=True, faults=spec, **MOVING)
    check_frame_fault_run(outcome, topics, spec, clean)


@pytest.mark.slow
@pytest.mark.parametrize("spec", [FRAME_FAULTS["delay 10% by 2 periods"],
                                  FRAME_FAULTS["reorder 5%"], FRAME_FAULTS["drop 10%"]],
                         ids=["delay", "reorder", "drop"])
def test_frame_faults_real_time(tmp_path, spec):
    outcome, topics = run(tmp_path, HOT_RT, faults=spec, **MOVING)
    check_frame_fault_run(outcome, topics, spec, None)
    rms = review.summary(outcome.log_path)["rms_error"]["theta_rad"]
    assert rms < 5e-4



@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "real time"])
def test_supply_sag_below_the_threshold_trips_at_its_first_sample(tmp_path, lockstep):
    """The rig drives 0 V and flags FAULT in the ENCODER frame of the first sample whose supply
    is below 9.0 V; the host trips rig_fault on that very frame, in both modes (the grace for
    faults that predate the run is counted in rig time, so lockstep is deterministic)."""
    cfg = HOT if lockstep else HOT_RT
    outcome, topics = run(tmp_path, cfg, lockstep=lockstep, faults="sag_at_s=1,sag_for_s=0.5,"
                          "sag_V=8", **MOVING)
    assert outcome.exit_code == 3 and outcome.trip == "rig_fault", outcome.trip_detail
    seqs = [m["seq"] for m in topics["/rig/encoder"]]
    assert seqs == list(range(1001)), "the run did not end on the sample the sag began"
    if lockstep:
        assert event_seq(outcome.log_path, "trip") == [1000]
    assert len(events_of(topics, "trip")) == 1
    (low,) = events_of(topics, "rig_supply_low")
    assert low["message"] == "supply 8.00 V at sample 1000"
    assert injected(topics) == {"sag": 1}
    assert_safe(topics)


def test_supply_sag_above_the_threshold_is_ridden_through(tmp_path, clean):
    """A sag to 9.3 V (above the firmware's 9.0 V limit) is no fault: the wire gets less power
    for a second, the rig keeps running, and the estimator follows the cooler wire."""
    outcome, topics = run(tmp_path, HOT, lockstep=True, faults="sag_at_s=1,sag_for_s=1,"
                          "sag_V=9.3", **MOVING)
    assert outcome.exit_code == 0 and outcome.trip is None
    assert injected(topics) == {"sag": 1}
    kinds = {e["kind"] for e in topics["/events"]}
    assert not kinds & {"rig_supply_low", "rig_fault", "trip", "sample_gated"}
    clean_temp = clean["truth_temp_C"]
    temp = {m["seq"]: m["temp_C"] for m in topics["/plant/truth"]}
    assert all(temp[k] == clean_temp[k] for k in range(1000)), "the sag came early"
    assert temp[2000] < clean_temp[2000] - 1.0, "the sag did not reach the wire"
    # the filter follows: over the sag and after it, its temperature error is under a third of
    # the sag's own effect on the wire (what an estimate blind to the sag would be off by)
    est = {m["seq"]: m["temp_C"] for m in topics["/ekf/state"]}
    window = range(1000, 3000)
    effect = np.sqrt(np.mean([(temp[k] - clean_temp[k]) ** 2 for k in window]))
    error = np.sqrt(np.mean([(est[k] - temp[k]) ** 2 for k in window]))
    assert error < effect / 3, (error, effect)
    summary = review.summary(outcome.log_path)
    assert summary["rms_error"]["theta_rad"] < 0.5 * 2 * math.pi / HOT.encoder.counts_per_rev
    assert_safe(topics)


def test_encoder_spikes_of_50_counts_are_gated_one_by_one(tmp_path, clean):
    """Each 50-count spike is a valid frame with a wrong angle: the innovation test gates that
    sample (an event each), the filter predicts through it and the run carries on."""
    outcome, topics = run(tmp_path, HOT, lockstep=True, faults="spike=0.01,spike_counts=50,"
                          "seed=12", **MOVING)
    assert outcome.exit_code == 0 and outcome.trip is None
    per_count = 2 * math.pi / HOT.encoder.counts_per_rev
    truth = {m["seq"]: round(m["theta_rad"] / per_count) for m in topics["/plant/truth"]}
    offset = {m["seq"]: m["counts"] - truth[m["seq"]] for m in topics["/rig/encoder"]
              if m["seq"] in truth}
    spiked = sorted(k for k, d in offset.items() if abs(d - 50) <= 1)
    assert all(abs(d) <= 1 for k, d in offset.items() if k not in spiked)
    assert len(spiked) > 10
    assert len(spiked) <= injected(topics)["spike"] <= len(spiked) + 3   # + after the last cycle
    gated = [int(re.match(r"sample (\d+):", e["message"]).group(1))
             for e in events_of(topics, "sample_gated")]
    assert gated == spiked
    nis = {m["seq"]: m["nis"] for m in topics["/ekf/state"]}
    gate = HOT.estimator.gate_chi2
    assert all(nis[k] > gate for k in spiked)
    assert all(nis[k] <= gate for k in nis if k not in spiked and nis[k] is not None)
    summary = review.summary(outcome.log_path)
    assert summary["events"]["sample_gated"] == len(spiked) and outcome.stats.gated == len(spiked)
    assert summary["rms_error"]["theta_rad"] < 1.5 * clean["rms_error"]["theta_rad"]
    assert_safe(topics)


def test_a_stuck_encoder_on_a_moving_arm_trips_when_it_resumes(tmp_path):
    """The encoder freezes for 0.5 s while the arm rises at about 0.4 rad/s. Within
    milliseconds the frozen reading falls out of the gate; it drifted out gradually, so the
    filter takes it for being behind, widens its covariance and follows the reading (an arm
    that stopped): both are in the log. When the reading resumes 0.25 rad away, a jump, every
    sample fails the test and the run trips estimator_divergence after
    innovation_fail_count of them, at 0 V.

    Known limitation (docs/RELIABILITY.md): while the encoder is stuck the coupled EKF pulls its
    temperature estimate below the truth; T_max is checked against the heat balance too, see
    test_a_stuck_encoder_cannot_hide_an_over_temperature."""
    outcome, topics = run(tmp_path, HOT, lockstep=True, faults="stuck_at_s=1.5,stuck_for_s=0.5",
                          **MOVING)
    assert outcome.exit_code == 3 and outcome.trip == "estimator_divergence"
    counts = {m["seq"]: m["counts"] for m in topics["/rig/encoder"]}
    assert len({counts[k] for k in range(1500, 2000)}) == 1, "the encoder was not stuck"
    truth = {m["seq"]: m["theta_rad"] for m in topics["/plant/truth"]}
    assert truth[1999] - truth[1500] > 0.2, "the arm did not move while the encoder was stuck"
    fails = HOT.safety.innovation_fail_count
    gated = [int(re.match(r"sample (\d+):", e["message"]).group(1))
             for e in events_of(topics, "sample_gated")]
    caught = [int(re.match(r"sample (\d+):", e["message"]).group(1))
              for e in events_of(topics, "estimator_catch_up")]
    assert gated[-fails:] == list(range(2000, 2000 + fails))
    stuck_gated = gated[:-fails]
    assert stuck_gated and all(1500 < k < 1520 for k in stuck_gated + caught), gated
    assert caught and caught[0] == stuck_gated[-1] + 1, "the stuck reading was not followed"
    assert event_seq(outcome.log_path, "trip") == [2000 + fails - 1]
    assert max(counts) == 2000 + fails - 1
    est = {m["seq"]: m["temp_C"] for m in topics["/ekf/state"]}
    true_temp = {m["seq"]: m["temp_C"] for m in topics["/plant/truth"]}
    assert true_temp[1999] - est[1999] > 3.0, "limitation fixed? update docs/RELIABILITY.md"
    assert_safe(topics)


def test_a_stuck_encoder_cannot_hide_an_over_temperature(tmp_path):
    """The same stuck encoder with T_max where the true temperature crosses it while the
    encoder is stuck and the coupled EKF's estimate lags degrees below. Without the heat
    balance check the run heats on until the reading resumes and the innovation test trips;
    with it (the default) the supervisor's heat balance (commanded voltage, no measurement)
    trips over_temperature on the sample the truth crosses T_max (give or take one)."""
    t_max = 86.5
    runs = {}
    for check in (False, True):
        cfg = HOT.replace(safety={"T_max_C": t_max, "heat_balance_check": check})
        outcome, topics = run(tmp_path, cfg, name=f"check-{check}.mcap", lockstep=True,
                              faults="stuck_at_s=1.5,stuck_for_s=0.5", **MOVING)
        (trip_seq,) = event_seq(outcome.log_path, "trip")
        est = {m["seq"]: m["temp_C"] for m in topics["/ekf/state"]}
        runs[check] = outcome, topics, trip_seq, est
        assert_safe(topics, cfg)
    outcome, topics, trip_seq, est = runs[False]
    truth = {m["seq"]: m["temp_C"] for m in topics["/plant/truth"]}
    crossing = min(k for k, temp in truth.items() if temp > t_max)
    assert 1500 < crossing < 2000, "the truth did not cross T_max while the encoder was stuck"
    assert outcome.trip == "estimator_divergence" and trip_seq >= 2000
    assert max(est.values()) < t_max
    outcome, topics, trip_seq, est = runs[True]
    assert outcome.trip == "over_temperature" and "heat balance" in outcome.trip_detail
    # the bound is the truth to within the PWM duty's resolution (3e-4 C here): a sample off
    # where the truth passes T_max by less than that
    assert abs(trip_seq - crossing) <= 1
    assert est[trip_seq] < t_max - 3.0, "the estimate alone would have tripped"


def test_a_stuck_encoder_on_a_resting_arm_is_harmless(tmp_path):
    """Stuck while the cold arm barely moves (the first second of the switching step): the
    frozen reading is within a few counts of the truth, the few samples after it resumes are
    gated, and the run completes."""
    outcome, topics = run(tmp_path, CFG, lockstep=True, faults="stuck_at_s=0.5,stuck_for_s=1",
                          duration_s=2.0)
    assert outcome.exit_code == 0 and outcome.trip is None
    assert injected(topics) == {"stuck": 1}
    gated = [int(re.match(r"sample (\d+):", e["message"]).group(1))
             for e in events_of(topics, "sample_gated")]
    assert gated and gated == list(range(1500, 1500 + len(gated)))
    assert len(gated) < CFG.safety.innovation_fail_count
    assert_safe(topics)


class FlakyBus(VirtualBus):
    """python-can's virtual bus whose send raises on the chosen sends (1-based), as a SocketCAN
    send raises when the kernel's transmit queue is full (ENOBUFS)."""

    def __init__(self, channel: str, fail_sends: set[int]) -> None:
        super().__init__(channel=channel)
        self.fail_sends = fail_sends
        self.sends = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sends += 1
        if self.sends in self.fail_sends:
            raise can.CanOperationError("Failed to transmit: No buffer space available", 105)
        super().send(msg, timeout)


def host_run(tmp_path, cfg, *, lockstep: bool, duration_s: float, **buses) -> session.Run:
    """The run as ``sma-hil run`` assembles it (:class:`session.Run`), on the buses given:
    ``host_bus`` and, for the embedded rig pumped in the loop's thread, ``rig_bus``."""
    opts = session.RunOptions(log=str(tmp_path / "run.mcap"), lockstep=lockstep,
                              duration_s=duration_s, profile="constant:volts=9")
    return session.Run(cfg, opts, out=io.StringIO(), **buses)


def test_a_send_that_raises_trips_bus_error_and_the_stop_still_goes_out(tmp_path):
    """One PWM_CMD send fails (the bus raises can.CanOperationError): the loop trips
    bus_error at once; the safe stop's 0 V command and RIG_CONTROL stop go out on the retry."""
    channel = virtual_channel()
    host = FlakyBus(channel, fail_sends={1001})     # send 1 is RIG_CONTROL start: cycle 999
    rig = can.Bus(interface="virtual", channel=channel)
    with host_run(tmp_path, HOT, lockstep=True, duration_s=3.0, host_bus=host,
                  rig_bus=rig) as assembled:
        outcome = assembled.execute()
    assert outcome.reason == "tripped" and outcome.exit_code == session.EXIT_TRIPPED
    assert outcome.trip == "bus_error"
    assert "No buffer space available" in outcome.trip_detail
    assert outcome.stats.cycles == 999
    emulator = assembled.emulator
    topics = read_topics(tmp_path / "run.mcap")
    assert [m["seq"] for m in topics["/rig/command"]] == [*range(999), 999]
    (trip,) = events_of(topics, "trip")
    assert trip["message"].startswith("bus_error: bus failed:")
    assert not events_of(topics, "safe_stop_failed")
    assert_safe(topics, HOT)
    assert not emulator.streaming and not emulator.enable and emulator.volts == 0.0
    assert emulator.state == emulator.STATE["idle"]


def test_a_bus_shut_down_under_the_host_leaves_the_rig_to_its_watchdog(tmp_path):
    """The host's bus goes away mid-run (shut down from another thread): the next receive
    raises, the loop trips bus_error, and the safe stop cannot send (safe_stop_failed, and the
    stop event says so). The rig, still running, hears no command and its own watchdog drives
    0 V within the watchdog time. The log is a valid, closed file."""
    cfg = HOT.replace(safety={"encoder_timeout_s": 0.5})     # so the cause is the bus error
    rig_events: list[tuple[float, str, str]] = []
    with rig_thread(cfg, on_event=lambda level, kind, text: rig_events.append(
            (time.monotonic(), kind, text))) as (emulator, channel):
        host = can.Bus(interface="virtual", channel=channel)
        with host_run(tmp_path, cfg, lockstep=False, duration_s=5.0, host_bus=host) as assembled:
            # mid-run: once the loop has run 200 cycles (a time would be before its start on
            # a loaded machine)
            then(lambda: assembled.loop is not None and assembled.loop.stats.cycles >= 200,
                 "200 cycles", host.shutdown)
            outcome = assembled.execute()
            wait_until(lambda: [e for e in rig_events if e[1] == "rig_watchdog"],
                       "the rig's watchdog firing")
        assert outcome.reason == "tripped" and outcome.trip == "bus_error"
        assert "closed bus" in outcome.trip_detail
        assert emulator.fault_watchdog and emulator.state == emulator.STATE["fault"]
        assert emulator.volts == 0.0 and emulator.stats.watchdog_trips == 1
        (t_trip,) = [t for t, kind, _ in rig_events if kind == "rig_watchdog"]
        late_s = t_trip - emulator.last_cmd_wall
        assert cfg.emulator.watchdog_s <= late_s < cfg.emulator.watchdog_s + 0.05
    topics = read_topics(tmp_path / "run.mcap")
    assert len(events_of(topics, "safe_stop_failed")) == 1
    (stop,) = events_of(topics, "stop")
    assert "0 V could not be sent" in stop["message"]
    assert_safe(topics, cfg, final_zero=False)
    assert topics["/rig/command"][-1]["voltage_V"] == 9.0     # the rig's watchdog made it 0 V


def test_lost_commands_in_real_time_are_ridden_through(tmp_path):
    """5 % of the PWM_CMD frames are lost before the firmware sees them: the previous duty holds
    for one more period, the watchdog (50 ms) never fires, and the run completes."""
    outcome, topics = run(tmp_path, HOT_RT.replace(emulator={"watchdog_s": 0.05}),
                          faults="cmd_drop=0.05,seed=13", **MOVING)
    assert outcome.exit_code == 0 and outcome.trip is None, outcome.trip_detail
    lost = injected(topics)["cmd_drop"]
    assert abs(lost - 0.05 * outcome.stats.cycles) < 5 * math.sqrt(0.05 * outcome.stats.cycles)
    assert not events_of(topics, "rig_watchdog") and not events_of(topics, "rig_fault")
    assert_safe(topics)


def test_a_lost_command_in_lockstep_stalls_the_rig_into_its_watchdog(tmp_path):
    """In lockstep the rig waits for the command answering each sample; one that is lost never
    comes, so the embedded rig (pumped in the host's thread, no wall-clock watchdog) knows at
    once that no answer will come: it advances at 0 V with its watchdog fault, and the host
    trips rig_fault on the next frame."""
    outcome, topics = run(tmp_path, HOT, lockstep=True, faults="cmd_drop=0.0005,seed=14",
                          **MOVING)
    assert outcome.exit_code == 3 and outcome.trip == "rig_fault"
    assert injected(topics)["cmd_drop"] == 1
    assert len(events_of(topics, "rig_watchdog")) == 1
    (trip,) = event_seq(outcome.log_path, "trip")
    assert trip == topics["/rig/encoder"][-1]["seq"]
    assert_safe(topics)


class LateBus(VirtualBus):
    """python-can's virtual bus, the host's end, where the rig's ENCODER frame of each sample in
    ``late`` comes ``delay_s`` late, with what the rig sent behind it (the bus keeps its order),
    stamped when it comes, as a bus that delivered them late does; and where the host's send of
    the command answering each sample in ``slow`` takes ``delay_s`` (the host answering late)."""

    def __init__(self, channel: str, *, late: set[int], slow: set[int], delay_s: float,
                 period_us: float) -> None:
        super().__init__(channel=channel)
        self.late, self.slow, self.delay_s, self.period_us = late, slow, delay_s, period_us
        self._behind: list[can.Message] = []
        self._encoder = CODEC["ENCODER"].frame_id
        self._command = CODEC["PWM_CMD"].frame_id

    def _sample(self, msg: can.Message) -> int | None:
        """The sample an ENCODER frame carries (None for any other frame)."""
        if msg.arbitration_id != self._encoder:
            return None
        decoded = CODEC.decode(msg.arbitration_id, bytes(msg.data))
        assert isinstance(decoded, protocol.Decoded)
        return round(decoded.values["rig_time_us"] / self.period_us)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self._behind:
            return self._behind.pop(0)
        msg = super().recv(timeout)
        if msg is not None and self._sample(msg) in self.late:
            # the subject: the frame comes delay_s after the rig sent it, those behind with it
            release = msg.timestamp + self.delay_s
            while (left := release - time.time()) > 0:
                behind = super().recv(left)
                if behind is not None:
                    self._behind.append(behind)
            now = time.time()
            for m in (msg, *self._behind):
                m.timestamp = now
        return msg

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == self._command:
            decoded = CODEC.decode(msg.arbitration_id, bytes(msg.data))
            assert isinstance(decoded, protocol.Decoded)
            if decoded.values["answers_seq"] in self.slow:
                time.sleep(self.delay_s)        # the subject: the host's answer comes late
        super().send(msg, timeout)


def test_a_miss_says_whether_the_frame_came_late_or_the_host_answered_late(tmp_path):
    """Real time at 1 kHz against a rig in its own thread: the ENCODER frames of samples 300 and
    700 come 100 ms late (a late arrival each: the loop waited for them past their slots longer
    than it then took), the commands answering 500 and 800 go out 100 ms late (a host miss
    each); the timeouts at 0.5 s so that neither trips.
    The log's /loop/timing says which each miss was, the summary counts both kinds (the run's
    own figures as review's), and review's table prints them."""
    late, slow, delay_s = {300, 700}, {500, 800}, 0.1
    cfg = CFG.replace(safety={"encoder_timeout_s": 0.5}, emulator={"watchdog_s": 0.5})
    with rig_thread(cfg) as (_emulator, channel):
        host = LateBus(channel, late=late, slow=slow, delay_s=delay_s,
                       period_us=1e6 / CFG.loop.rate_Hz)
        with host_run(tmp_path, cfg, lockstep=False, duration_s=1.0, host_bus=host) as assembled:
            outcome = assembled.execute()
    assert outcome.exit_code == 0, outcome.trip_detail
    topics = read_topics(tmp_path / "run.mcap")
    # a cycle's /loop/timing message follows its /rig/encoder message, one each a cycle
    timing = dict(zip((m["seq"] for m in topics["/rig/encoder"]), topics["/loop/timing"],
                      strict=True))
    around = {k: (v["arrival_us"], v["latency_us"], v["late_arrival"]) for k, v in timing.items()
              if any(0 <= k - s <= 3 or 0 <= s - k <= 3 for s in late | slow)}
    for seq in late:
        t = timing[seq]
        assert t["deadline_miss"] and t["late_arrival"], (seq, around)
        # the frame's part counts from when the loop came back to receiving if that was after the
        # slot: a loaded machine's host may come back some ms late
        assert t["arrival_us"] >= 0.5e6 * delay_s > t["latency_us"], (seq, around)
    for seq in slow:
        t = timing[seq]
        assert t["deadline_miss"] and not t["late_arrival"], (seq, around)
        assert t["latency_us"] >= 1e6 * delay_s > t["arrival_us"], (seq, around)
    summary = review.summary(tmp_path / "run.mcap")
    assert summary["deadline_misses"] == sum(t["deadline_miss"] for t in timing.values())
    assert summary["late_arrivals"] == sum(t["late_arrival"] for t in timing.values())
    assert summary["late_arrivals"] >= len(late)
    assert summary["deadline_misses"] - summary["late_arrivals"] >= len(slow)
    assert outcome.figures == summary                  # the writer's figures: the same
    assert outcome.stats.late_arrivals == summary["late_arrivals"]
    host_misses = summary["deadline_misses"] - summary["late_arrivals"]
    assert (f"{summary['deadline_misses']}: {host_misses} host misses (the host answered late), "
            f"{summary['late_arrivals']} late arrivals (the rig's frame came late)") \
        in _table_text(summary)


def _table_text(figures: dict) -> str:
    """review's table of ``figures`` as a wide terminal shows it."""
    from rich.console import Console

    out = io.StringIO()
    Console(file=out, width=400, color_system=None).print(review.table(figures, "run.mcap"))
    return out.getvalue()
