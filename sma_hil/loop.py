"""The real-time control cycle, driven by the arrival of each ENCODER frame.

One cycle: validate and decode the frame (checksum, rolling counter, sample index), the
estimator's correction with the new angle (predict-only steps first for missing samples; a
gated sample counts as a failed innovation test), voltage from the controller, the safety
supervisor's clamp and trips, encode and send PWM_CMD; then, with the command on the bus, the
estimator's prediction to the next sample and the supervisor's heat bound
(:class:`~sma_hil.safety.HeatBound`), both with the voltage just sent (the filter's sequence
of operations is the usual predict-correct one, but the model step and covariance propagation,
most of its cost, are off the frame-to-command latency) and every signal to the recorder's
queue. Nothing slow runs here: no JSON, no disk, no printing; the recorder's writer process
and the status line's thread do that.

Timing: in real time the rig is the clock master; the loop tracks the rig's sample schedule
from the frames' arrival (the earliest arrival per sample, allowing the clocks 20 ppm of
drift) and counts a deadline miss when a command is sent after the next frame is due. In
lockstep there are no deadlines and log times come from a synthetic clock (sample k at
k * dt after the run's start).
"""

from __future__ import annotations

import math
import threading
import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import can

from . import ekf, model, rt
from .config import Config
from .control import Controller
from .ekf import SNAP_OMEGA, SNAP_TEMP, SNAP_THETA, Estimator
from .errors import InputError
from .rig import protocol
from .rig.buses import Frame
from .safety import HeatBound, Supervisor

#: Time the rig may take to send its first ENCODER frame after RIG_CONTROL start.
START_TIMEOUT_S = 2.0
#: After RIG_CONTROL start, the first ENCODER taken must be from the new sequence's first
#: 100 ms (PROTOCOL.md: frames of an earlier stream may still be in flight).
START_WINDOW_S = 0.1
#: Rig faults reported this soon after the first command may predate it (RIG_STATUS is 10 Hz);
#: counted in rig time, so a lockstep run trips on the same sample whatever the machine's speed.
FAULT_GRACE_S = 0.25
_DRIFT_PPM = 20e-6
#: With a pumped rig, the longest the loop waits between pumps when nothing is due.
_PUMP_IDLE_S = 0.005


@dataclass
class CycleStats:
    """Counts the cycle keeps (plain ints: cheap to update on the hot path)."""

    cycles: int = 0
    deadline_misses: int = 0
    frames_rx: int = 0
    frames_tx: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    missing_samples: int = 0
    gated: int = 0
    catch_ups: int = 0
    truth: int = 0


@dataclass
class Status:
    """The latest figures, for the live status line (written by the cycle, read elsewhere)."""

    t_s: float = 0.0
    theta_rad: float = math.nan
    volts: float = 0.0
    temp_C: float = math.nan
    misses: int = 0
    cycles: int = 0


class SignalSink(Protocol):
    """What the loop hands its signals to (:class:`sma_hil.log.recorder.Recorder`; anything
    with these methods). Log times in ns; each call only queues: it runs on the cycle."""

    def command(self, log_time_ns: int, seq: int, duty: float, voltage_V: float,
                reference_rad: float = math.nan) -> None: ...

    def truth(self, log_time_ns: int, seq: int, theta_rad: float, omega_rad_s: float,
              sigma_MPa: float, temp_C: float, xi: float, strain: float) -> None: ...

    def cycle(self, log_time_ns: int, seq: int, counts: int, theta_rad: float,
              rig_time_us: int, duty: float, voltage_V: float, reference_rad: float,
              frame_id: int, data: bytes, snapshot: tuple[float, ...], cycle: int,
              latency_us: float, period_us: float, deadline_miss: bool) -> None:
        """One cycle's encoder sample, command, command frame (tx), estimate and timing, in
        one call (the recorder's topics of those names)."""

    def frame(self, log_time_ns: int, frame_id: int, data: bytes, direction: str) -> None: ...

    def event(self, log_time_ns: int, level: str, kind: str, message: str) -> None: ...


class TruthTap:
    """The emulated plant's truth on its way to the log, off the cycle's latency path.

    Two sources: an emulator in this process hands each sample's exact state to
    :meth:`hold` (its ``truth_sink``), and the loop passes what it held on with the next
    cycle's signals (:meth:`pass_on`, after the command is sent); an emulator elsewhere sends
    EMU_TRUTH_A/B frames, paired by their 8-bit sample index (:meth:`on_frame`), whose full
    index is the one nearest above the latest seen.
    """

    def __init__(self, codec: protocol.Codec, recorder: SignalSink, p: model.Params,
                 stats: CycleStats, log_time_ns: Callable[[int], int]) -> None:
        self._rec, self._p, self._stats, self._log_time_ns = recorder, p, stats, log_time_ns
        self._a_name = codec["EMU_TRUTH_A"].name
        self._seq8_modulus = 1 << codec["EMU_TRUTH_A"].bit_length("seq8")
        self._a_pending: tuple[int, float, float] | None = None
        self._held: list[tuple[int, int, model.PlantState]] = []
        self._last_seq = -1

    def hold(self, log_time_ns: int, seq: int, state: model.PlantState) -> None:
        """Keep the true ``state`` of sample ``seq`` until :meth:`pass_on`."""
        self._held.append((log_time_ns, seq, state))

    def pass_on(self) -> None:
        """Hand what is held to the recorder."""
        held = self._held
        if not held:
            return
        rec, p = self._rec, self._p
        for stamp, seq, s in held:
            rec.truth(stamp, seq, s.theta_rad, s.omega_rad_s, s.sigma_Pa / 1e6, s.temp_C, s.xi,
                      model.strain(p, s.theta_rad))
        self._stats.truth += len(held)
        held.clear()

    def on_frame(self, name: str, values: dict, host_seq: int) -> None:
        """An EMU_TRUTH_A or _B frame's values; ``host_seq`` is the loop's latest sample."""
        seq8 = int(values["seq8"])
        if name == self._a_name:
            self._a_pending = (seq8, float(values["theta_rad"]), float(values["omega_rad_s"]))
            return
        pending = self._a_pending
        if pending is None or pending[0] != seq8:
            return
        ref = max(host_seq, self._last_seq) + 1
        seq = ref - (ref - seq8) % self._seq8_modulus
        self._last_seq = seq
        theta = pending[1]
        self._stats.truth += 1
        self._rec.truth(self._log_time_ns(seq), seq, theta, pending[2],
                        float(values["sigma_MPa"]), float(values["temp_C"]), float(values["xi"]),
                        model.strain(self._p, theta))
        self._a_pending = None


class Loop:
    """The host's control loop on a bus; :meth:`run` blocks until the run ends."""

    def __init__(self, cfg: Config, bus: can.BusABC, *, estimator: Estimator,
                 controller: Controller, recorder: SignalSink,
                 codec: protocol.Codec | None = None, lockstep: bool = False,
                 duration_s: float | None = None, pump: Callable[[], float] | None = None) -> None:
        self.cfg = cfg
        self.bus = bus
        self.codec = codec or protocol.load()
        self.est = estimator
        self.controller = controller
        self.rec = recorder
        self.lockstep = lockstep
        self.duration_s = cfg.loop.duration_s if duration_s is None else duration_s
        self.dt_s = 1.0 / cfg.loop.rate_Hz
        self.p = model.Params.from_config(cfg)
        self.safety = Supervisor(cfg.safety, HeatBound(self.p, self.dt_s)
                                 if cfg.safety.heat_balance_check else None)
        self.stats = CycleStats()
        self.status = Status()
        self.rad_per_count = 2 * math.pi / cfg.encoder.counts_per_rev
        self._period_us = self.dt_s * 1e6
        c = self.codec
        self._enc, self._cmd, self._control, self._status_msg = (
            c["ENCODER"], c["PWM_CMD"], c["RIG_CONTROL"], c["RIG_STATUS"])
        self._truth_a, self._truth_b = c["EMU_TRUTH_A"], c["EMU_TRUTH_B"]
        #: The plant's truth, when the rig is emulated, on its way to the log.
        self.truth = TruthTap(self.codec, recorder, self.p, self.stats, self.log_time_ns)
        self._enc_counter = self._enc.counter_tracker()
        self._status_counter = self._status_msg.counter_tracker()
        self._cmd_range, self._control_range = self._cmd.counter_range(), \
            self._control.counter_range()
        self._rig_clock = protocol.Unwrapper(self._enc.bit_length("rig_time_us"))
        self._tx_counter = 0
        self._control_tx = 0
        self.last_seq = -1
        self.duty = 0.0
        self._offset_s = math.inf
        self._last_rx = 0.0
        self._first_cmd_seq = -1
        self._rig_faults = ""
        self._stopping = False
        self._t0_ns = time.time_ns()
        #: The lockstep log times last computed: (seq, ns) of the latest and of the one before
        #: (a cycle stamps its sample, the one before and the rig's next; seq -2: none yet).
        self._stamps = ((-2, 0), (-2, 0))
        #: The estimator's calls (its prediction runs after each send); the heat bound steps with
        #: its predictions.
        heat = self.safety.heat
        self._drive = ekf.Driver(estimator, None if heat is None else heat.advance)
        #: Set to an ``array("d")`` to collect (rx, decoded, corrected, controlled, sent,
        #: predicted, recorded) perf_counter times per cycle, seven floats after another
        #: (benchmarks): a flat array, so the collection adds no object the garbage collector
        #: counts (a tuple a cycle would set off a collection every 700 cycles).
        self.stage_log: array | None = None
        self._pump = pump
        self._connected = False

    # ---- helpers off the cycle ------------------------------------------------------------
    def log_time_ns(self, seq: int) -> int:
        """The log time of sample ``seq``: wall clock in real time, synthetic in lockstep."""
        if not self.lockstep:
            return time.time_ns()
        latest, before = self._stamps
        if seq == latest[0]:
            return latest[1]
        if seq == before[0]:
            return before[1]
        stamp = self._t0_ns + round(seq * self.dt_s * 1e9) if seq > 0 else self._t0_ns
        self._stamps = ((seq, stamp), latest)
        return stamp

    def _event(self, level: str, kind: str, message: str, seq: int | None = None) -> None:
        stamp = self.log_time_ns(self.last_seq if seq is None else seq)
        self.rec.event(stamp, level, kind, message)

    def _reject(self, why: str, frame_id: int, data: bytes) -> None:
        r = self.stats.rejected
        r[why] = r.get(why, 0) + 1
        self._event("warning", "frame_rejected", f"{why}: id 0x{frame_id:03X} {data.hex()}")

    def _send(self, codec: protocol.MessageCodec, data: bytes, seq: int) -> None:
        self.bus.send(Frame.standard(codec.frame_id, data))
        self.stats.frames_tx += 1
        self.rec.frame(self.log_time_ns(seq), codec.frame_id, data, "tx")

    def send_control(self, command: str) -> None:
        """Send RIG_CONTROL ``command`` (start, stop, clear_faults) in this run's mode."""
        self._control_tx = (self._control_tx + 1) % self._control_range
        ctl = self._control
        mode = ctl.choice("mode", "lockstep" if self.lockstep else "real_time")
        data = ctl.encode({"command": ctl.choice("command", command), "mode": mode},
                          counter=self._control_tx)
        self._send(self._control, data, max(self.last_seq, 0))

    def _command_frame(self, seq: int, volts: float) -> bytes:
        """The PWM_CMD payload answering ``seq`` at ``volts`` (already clamped), disabled once
        tripped or stopping; its duty is kept for the log."""
        duty = model.volts_to_duty(self.p, volts)
        enable = 1 if self.safety.tripped is None and not self._stopping else 0
        self._tx_counter = (self._tx_counter + 1) % self._cmd_range
        self.duty = duty
        return self._cmd.encode({"duty": duty, "enable": enable, "answers_seq": seq},
                                counter=self._tx_counter)

    def send_command(self, seq: int, volts: float) -> None:
        """Send and log PWM_CMD answering ``seq`` at ``volts`` (off the cycle: the final 0 V)."""
        data = self._command_frame(seq, volts)
        self._send(self._cmd, data, seq)
        self.rec.command(self.log_time_ns(seq), seq, self.duty, volts)

    # ---- the cycle --------------------------------------------------------------------------
    def _take(self, values: dict, counter: int, data: bytes) -> tuple[int, int] | None:
        """The sample index and unwrapped rig time (us) of an ENCODER frame the protocol lets
        the host take, or None for one it rejects (counted and logged; PROTOCOL.md's
        reception rules)."""
        if self.last_seq < 0 and values["rig_time_us"] > START_WINDOW_S * 1e6:
            self._reject("before_start", self._enc.frame_id, data)
            return None
        tracker = self._enc_counter
        reference = tracker.last, tracker.lost
        verdict = tracker.classify(counter)
        if verdict not in protocol.COUNTER_ACCEPTED:
            self._reject(f"counter_{verdict}", self._enc.frame_id, data)
            return None
        rig_us = self._rig_clock.unwrap(values["rig_time_us"])
        seq = protocol.sample_index(rig_us, self._period_us)
        if seq <= self.last_seq:
            # a rejected frame leaves the counter reference where it was (PROTOCOL.md)
            tracker.last, tracker.lost = reference
            self._reject("stale_seq", self._enc.frame_id, data)
            return None
        return seq, rig_us

    def _check_rig(self, seq: int, temp_est_C: float, accepted: bool, rig_fault: bool) -> bool:
        """The supervisor's checks of this sample: the estimate, and a fault the rig reports
        (after the grace that lets a fault from before the run's first command clear)."""
        safety = self.safety
        tripped = safety.check_estimate(temp_est_C, accepted, True)
        if rig_fault and self._first_cmd_seq >= 0 and \
                (seq - self._first_cmd_seq) * self.dt_s > FAULT_GRACE_S:
            tripped = safety.trip("rig_fault",
                                  f"the rig reports a fault {self._rig_faults}".strip()) or tripped
        return tripped

    def _on_encoder(self, values: dict, counter: int, data: bytes, t_rx: float,
                    t_decoded: float) -> None:
        """One control cycle: take the sample, correct, control, send; then, with the command
        on the bus, the prediction to the next sample and the bookkeeping."""
        taken = self._take(values, counter, data)
        if taken is None:
            return
        seq, rig_us = taken
        clock = time.perf_counter
        stages = self.stage_log                 # the stage times: taken for benchmarks only
        staged = stages is not None
        theta = values["counts"] * self.rad_per_count
        accepted = self._drive.correct(seq, theta)
        last, self.last_seq = self.last_seq, seq
        snap = self.est.snapshot()
        t_est = clock() if staged else 0.0
        tripped = self._check_rig(seq, snap[SNAP_TEMP], accepted, values["fault"])
        t_s = seq * self.dt_s
        volts = self.safety.clamp(self.controller.output(t_s, snap[SNAP_THETA], snap[SNAP_OMEGA]))
        t_ctl = clock() if staged else 0.0
        data_tx = self._command_frame(seq, volts)
        self.bus.send(Frame.standard(self._cmd.frame_id, data_tx))
        t_tx = clock()
        # The command is on the bus: now the prediction to the next sample, with the voltage
        # just sent (the filter's order is unchanged, only its cost is off the latency path).
        self._drive.predict(volts)
        t_pred = clock() if staged else 0.0
        self._record(seq, values["counts"], theta, rig_us, volts, snap, data_tx, t_rx, t_tx)
        self._account(seq, last, accepted, tripped)
        status = self.status
        status.t_s, status.theta_rad, status.volts = t_s, theta, volts
        status.temp_C, status.misses, status.cycles = snap[SNAP_TEMP], self.stats.deadline_misses, \
            self.stats.cycles
        if stages is not None:
            stages.extend((t_rx, t_decoded, t_est, t_ctl, t_tx, t_pred, clock()))

    def _record(self, seq: int, counts: int, theta_rad: float, rig_us: int, volts: float,
                snap: tuple[float, ...], data_tx: bytes, t_rx: float, t_tx: float) -> None:
        """The cycle's signals to the recorder, its timing (a deadline miss in real time: the
        command sent after the next sample was due) and the truth held for it."""
        st, rec = self.stats, self.rec
        st.frames_tx += 1
        st.cycles += 1
        now_ns = self.log_time_ns(seq)
        if self._first_cmd_seq < 0:
            self._first_cmd_seq = seq
        t_s = seq * self.dt_s
        miss = False
        if not self.lockstep:
            self._offset_s = min(self._offset_s + _DRIFT_PPM * self.dt_s, t_rx - t_s)
            miss = t_tx > self._offset_s + t_s + self.dt_s
            if miss:
                st.deadline_misses += 1
        period_us = (t_rx - self._last_rx) * 1e6 if st.cycles > 1 else math.nan
        rec.cycle(now_ns, seq, counts, theta_rad, rig_us, self.duty, volts,
                  self.controller.reference(t_s), self._cmd.frame_id, data_tx, snap, st.cycles,
                  (t_tx - t_rx) * 1e6, period_us, miss)
        self._last_rx = t_rx
        self.truth.pass_on()

    def _account(self, seq: int, last: int, accepted: bool, tripped: bool) -> None:
        """The cycle's counts and events: missing samples before it, a gated sample, an
        estimator catch-up, a trip."""
        st, est = self.stats, self.est
        if seq - last > 1:
            gap = seq - last - 1
            st.missing_samples += gap
            self._event("warning", "sample_missing",
                        f"{gap} sample(s) missing before {seq}: predict-only", seq)
        if not accepted:
            st.gated += 1
            self._event("warning", "sample_gated",
                        f"sample {seq}: innovation {est.innovation_rad:.3g} rad, NIS "
                        f"{est.nis:.3g} above the gate", seq)
        elif est.catch_ups != st.catch_ups:
            st.catch_ups = est.catch_ups
            self._event("warning", "estimator_catch_up",
                        f"sample {seq}: the estimator was behind (innovation "
                        f"{est.innovation_rad:.3g} rad after a run of gated samples); its "
                        "covariance widened and the sample taken", seq)
        if tripped:
            self._event("error", "trip", f"{self.safety.tripped}: {self.safety.detail}", seq)

    def record_truth(self, seq: int, state: model.PlantState) -> None:
        """The true state at sample ``seq`` from an emulator in this process (its
        ``truth_sink``): held, and handed to the recorder with the next cycle's signals, after
        its command is sent."""
        self.truth.hold(self.log_time_ns(seq), seq, state)

    def _on_status(self, values: dict, counter: int, data: bytes) -> None:
        if self._status_counter.classify(counter) not in protocol.COUNTER_ACCEPTED:
            self._reject("status_counter", self._status_msg.frame_id, data)
            return
        flags = [name for name in ("fault_watchdog", "fault_overcurrent", "fault_supply_low")
                 if values[name]]
        text = ", ".join(flags)
        if text != self._rig_faults:
            self._rig_faults = text
            if text:
                state = self._status_msg.label("state", values["state"])
                self._event("warning", "rig_fault", f"rig reports {text}; state {state}")
            else:
                self._event("info", "rig_fault_clear", "rig reports no fault")

    def _recv(self, timeout: float) -> can.Message | None:
        """The next frame within ``timeout`` seconds; with a pump (the embedded rig sharing
        this thread), the rig is served while waiting, waking when its next step is due."""
        pump = self._pump
        if pump is None:
            return self.bus.recv(timeout=timeout)
        recv, clock = self.bus.recv, time.perf_counter
        deadline = None
        while True:
            due = pump()    # first: the rig answers only once served (no empty poll before)
            msg = recv(timeout=0)
            if msg is not None:
                return msg
            now = clock()
            if deadline is None:    # the timeout runs from the first poll that found nothing
                deadline = now + timeout
            elif now >= deadline:
                return None
            rt.wait_until(min(due, deadline, now + _PUMP_IDLE_S), clock)

    def connect(self) -> None:
        """Meet the rig before the run (done by :meth:`run` when not done before): wait up to
        START_TIMEOUT_S for a RIG_STATUS, to continue its RIG_CONTROL counter and to check its
        sample rate. Raises InputError when the rig samples at another rate."""
        if not self._connected:
            self._connected = True
            self._await_status()

    def _await_status(self) -> None:
        """Wait for a RIG_STATUS to continue the rig's RIG_CONTROL counter sequence."""
        deadline = time.perf_counter() + START_TIMEOUT_S
        while time.perf_counter() < deadline:
            msg = self._recv(0.05)
            if msg is None or msg.arbitration_id != self._status_msg.frame_id:
                continue
            decoded = self._status_msg.decode(bytes(msg.data))
            if isinstance(decoded, protocol.Decoded) and decoded.counter is not None:
                self._control_tx = int(decoded.values["control_counter"])
                self._status_counter.classify(decoded.counter)
                self._agree_rate(int(decoded.values["sample_period_us"]))
                return

    def _agree_rate(self, rig_period_us: int) -> None:
        """Refuse to start (InputError) when the rig samples at another rate than this run: its
        frames would all be misplaced in time. 0 is a rig that does not tell (a warning)."""
        ours = protocol.period_us(self.cfg.loop.rate_Hz)
        if rig_period_us == ours:
            return
        if rig_period_us == 0:
            self._event("warning", "rig_rate_unknown", "the rig does not report its sample "
                        f"period: assuming {ours} us ({self.cfg.loop.rate_Hz:g} Hz)", 0)
            return
        text = (f"rig: it samples every {rig_period_us} us ({1e6 / rig_period_us:g} Hz) "
                f"but this run is at {self.cfg.loop.rate_Hz:g} Hz ({ours} us): give the rig's "
                "rate with --rate (or loop.rate_Hz)")
        self._event("error", "rate_mismatch", text, 0)
        raise InputError(text)

    def handle(self, msg: can.Message, t_rx: float) -> None:
        """Validate one received frame and act on it; ``t_rx`` is when recv returned it
        (perf_counter, s).

        In real time the frame's own timestamp (the kernel's receive time on SocketCAN, the
        read time on slcan, the send time on the virtual bus), when it lies within the last
        second, is its log time and moves ``t_rx`` back to it: the latency then counts the
        time the frame waited in the socket."""
        data = bytes(msg.data)
        self.stats.frames_rx += 1
        stamp = self.log_time_ns(self.last_seq)
        if not self.lockstep:
            age_ns = stamp - int(msg.timestamp * 1e9)
            if 0 <= age_ns < 1_000_000_000:
                stamp -= age_ns
                t_rx -= age_ns * 1e-9
        self.rec.frame(stamp, msg.arbitration_id, data, "rx")
        decoded = self.codec.decode(msg.arbitration_id, data, msg.is_extended_id)
        if isinstance(decoded, protocol.Rejected):
            self._reject(decoded.check, msg.arbitration_id, data)
            return
        name, counter = decoded.message, decoded.counter
        if name == self._enc.name:
            assert counter is not None      # ENCODER has a counter (the DBC)
            self._on_encoder(decoded.values, counter, data, t_rx,
                             0.0 if self.stage_log is None else time.perf_counter())
        elif name == self._truth_a.name or name == self._truth_b.name:
            self.truth.on_frame(name, decoded.values, self.last_seq)
        elif name == self._status_msg.name:
            assert counter is not None      # RIG_STATUS has a counter (the DBC)
            self._on_status(decoded.values, counter, data)

    # ---- the run ----------------------------------------------------------------------------
    def run(self, stop: threading.Event) -> str:
        """Run until the duration is reached, a trip, or ``stop``; returns why it ended
        ("completed", "tripped" or "stopped"). The rig is left at 0 V in every case."""
        self._t0_ns = time.time_ns()
        self._stamps = ((-2, 0), (-2, 0))
        self.controller.reset()
        self._event("info", "start", f"run started: {'lockstep' if self.lockstep else 'real time'}"
                    f" at {self.cfg.loop.rate_Hz:g} Hz for {self.duration_s:g} s", 0)
        end_seq = int(round(self.duration_s / self.dt_s))
        timeout_s = protocol.LOCKSTEP_TIMEOUT_S if self.lockstep else self.safety.encoder_timeout_s
        try:
            self.connect()
            self.send_control("start")
            last_valid = time.perf_counter()
            started = False
            reason = "completed"
            recv, handle, clock = self._recv, self.handle, time.perf_counter
            while True:
                if stop.is_set():
                    reason = "stopped"
                    break
                if self.safety.tripped is not None:
                    reason = "tripped"
                    break
                if self.last_seq >= end_seq:
                    break
                limit = timeout_s if started else START_TIMEOUT_S
                msg = recv(min(limit, 0.05))
                t_rx = clock()
                if msg is not None:
                    before = self.last_seq
                    handle(msg, t_rx)
                    if self.last_seq != before:
                        last_valid = t_rx
                        started = True
                    continue
                if self.safety.check_silence(t_rx - last_valid, limit):
                    self._event("error", "trip", f"encoder_timeout: {self.safety.detail}")
        except can.CanError as exc:
            self.safety.trip("bus_error", f"bus failed: {exc}")
            self._event("error", "trip", f"bus_error: {self.safety.detail}")
            reason = "tripped"
        finally:
            self.safe_stop()
        if reason == "completed" and self.safety.tripped is not None:
            reason = "tripped"
        return reason

    def safe_stop(self) -> None:
        """Leave the rig at 0 V: a disabled 0 V command, then RIG_CONTROL stop."""
        self._stopping = True
        outcome = "0 V could not be sent"
        for attempt in range(3):
            try:
                self.send_command(max(self.last_seq, 0), 0.0)
                self.send_control("stop")
                if self._pump is not None:
                    self._pump()
                outcome = "0 V sent"
                break
            except can.CanError as exc:
                if attempt == 2:
                    self._event("error", "safe_stop_failed", f"could not send 0 V: {exc}")
                time.sleep(0.01)
        self.truth.pass_on()
        self._event("info", "stop", f"run stopped after {self.stats.cycles} cycles; {outcome}")
