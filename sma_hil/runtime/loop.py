"""The host's loop on a bus: receive, deadlines and the log clock.

Each ENCODER frame the protocol session (:class:`~.host_link.HostLink`) takes drives one
:class:`~.cycle.ControlCycle`: correct, check, control, clamp; PWM_CMD goes out; then, with the
command on the bus, the prediction to the next sample (the filter's order is the usual
predict-correct one, but the model step and covariance propagation, most of its cost, are off
the frame-to-command latency) and every signal to the recorder's queue. Nothing slow runs here:
no JSON, no disk, no printing; the recorder's writer process does that.

Timing: in real time the rig is the clock master; the loop tracks the rig's sample schedule
from the frames' arrival (the earliest arrival per sample, allowing the clocks 20 ppm of
drift) and counts a deadline miss when a command is sent after the next frame is due. A miss
is the rig's frame coming late (a late arrival) or the host answering late (a host miss),
whichever was the larger part of it: the frame's part is how long past the sample's slot it
came, by its timestamp (counted only from when the loop came back to receiving, if that was
after the slot and before the timestamp), the host's the rest, to the command's send. In
lockstep there are no deadlines and log times come from a synthetic clock (sample k at
k * dt after the run's start: :class:`LogClock`).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import can

from .. import rt
from ..rig import protocol
from ..rig.buses import Frame
from .clock import LogClock
from .cycle import ControlCycle
from .host_link import HostLink
from .report import CycleReport
from .sink import SignalSink
from .stats import CycleStats
from .truth import TruthTap

#: Time the rig may take to send its first ENCODER frame after RIG_CONTROL start.
START_TIMEOUT_S = 2.0
_DRIFT_PPM = 20e-6
#: With a pumped rig, the longest the loop waits between pumps when nothing is due.
_PUMP_IDLE_S = 0.005


class Loop:
    """The host's control loop on a bus; :meth:`run` blocks until the run ends.

    Its parts come assembled (:func:`sma_hil.runtime.session.assemble`): the cycle, the
    protocol session, the truth tap, the recorder, the log clock and the counts they share.
    ``pump`` serves an embedded rig that shares this thread while the loop waits.
    """

    def __init__(self, bus: can.BusABC, cycle: ControlCycle, link: HostLink, truth: TruthTap,
                 report: CycleReport, recorder: SignalSink, clock: LogClock,
                 stats: CycleStats, *, duration_s: float,
                 pump: Callable[[], float] | None = None) -> None:
        self.bus, self.cycle, self.link, self.truth, self.rec = bus, cycle, link, truth, recorder
        self.report, self.clock, self.stats = report, clock, stats
        self._log_ns = clock.ns
        self.status = report.status
        self.lockstep = clock.lockstep
        self.duration_s = duration_s
        self.dt_s = clock.dt_s
        self.safety = cycle.safety
        self.rad_per_count = 2 * math.pi / link.cfg.encoder.counts_per_rev
        self.codec = link.codec
        self._enc, self._status_msg = link.encoder, link.status
        self._truth_a, self._truth_b = link.codec["EMU_TRUTH_A"], link.codec["EMU_TRUTH_B"]
        self._cmd_id = link.command.frame_id
        self._offset_s = math.inf
        #: when the loop was last back at receiving, its previous frame handled (perf_counter)
        self._waiting_s = -math.inf
        self._pump = pump
        self._connected = False

    @property
    def last_seq(self) -> int:
        """The latest sample taken (-1 before any)."""
        return self.link.last_seq

    def log_time_ns(self, seq: int) -> int:
        """The log time of sample ``seq`` (:class:`~.clock.LogClock`), ns."""
        return self.clock.ns(seq)

    def _on_encoder(self, values: dict, counter: int, data: bytes, t_rx: float) -> None:
        """One control cycle: take the sample, control, send; then, with the command on the
        bus, the prediction to the next sample, the deadline and the report."""
        link = self.link
        taken = link.take(values, counter, data)
        if taken is None:
            return
        seq, rig_us, last = taken
        cycle = self.cycle
        theta = values["counts"] * self.rad_per_count
        volts = cycle.control(seq, theta, link.rig_fault(seq) if values["fault"] else None)
        data_tx = link.command_frame(seq, volts, self.safety.tripped is None)
        self.bus.send(Frame.standard(self._cmd_id, data_tx))
        t_tx = time.perf_counter()
        # The command is on the bus: now the prediction to the next sample, with the voltage
        # just sent (the filter's order is unchanged, only its cost is off the latency path).
        cycle.predict(volts)
        miss, arrival_us, late = False, math.nan, False
        if not self.lockstep:     # a miss: the command sent after the next sample was due
            t_s = seq * self.dt_s
            self._offset_s = min(self._offset_s + _DRIFT_PPM * self.dt_s, t_rx - t_s)
            slot = self._offset_s + t_s
            miss = t_tx > slot + self.dt_s
            # the frame's part: how late it came by its timestamp, but a frame stamped after the
            # loop came back to receiving counts only from then (on SLCAN the stamp is the
            # host's read: a frame that waited for a busy host is stamped when the host came);
            # the host's part: the rest, to the send
            waiting = self._waiting_s
            arrival = max(0.0, t_rx - (slot if t_rx < waiting else max(slot, waiting)))
            arrival_us = arrival * 1e6
            late = miss and arrival > (t_tx - slot) - arrival
        self.report.cycle_done(seq, last, values["counts"], theta, rig_us, volts, data_tx, t_rx,
                               t_tx, miss, arrival_us, late)

    def handle(self, msg: can.Message, t_rx: float) -> None:
        """Validate one received frame and act on it; ``t_rx`` is when recv returned it
        (perf_counter, s).

        In real time the frame's own timestamp (the kernel's receive time on SocketCAN, the
        read time on slcan, the send time on the virtual bus), when it lies within the last
        second, is its log time and moves ``t_rx`` back to it: the latency then counts the
        time the frame waited in the socket."""
        data = bytes(msg.data)
        self.stats.frames_rx += 1
        link = self.link
        stamp = self._log_ns(link.last_seq)
        if not self.lockstep:
            age_ns = stamp - int(msg.timestamp * 1e9)
            if 0 <= age_ns < 1_000_000_000:
                stamp -= age_ns
                t_rx -= age_ns * 1e-9
        self.rec.frame(stamp, msg.arbitration_id, data, "rx")
        decoded = self.codec.decode(msg.arbitration_id, data, msg.is_extended_id)
        if isinstance(decoded, protocol.Rejected):
            link.reject(decoded.check, msg.arbitration_id, data)
            return
        name, counter = decoded.message, decoded.counter
        if name == self._enc.name:
            assert counter is not None      # ENCODER has a counter (the DBC)
            self._on_encoder(decoded.values, counter, data, t_rx)
        elif name == self._truth_a.name or name == self._truth_b.name:
            self.truth.on_frame(name, decoded.values, link.last_seq)
        elif name == self._status_msg.name:
            assert counter is not None      # RIG_STATUS has a counter (the DBC)
            link.on_status(decoded.values, counter, data)

    # ---- receiving --------------------------------------------------------------------------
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
        if self._connected:
            return
        self._connected = True
        deadline = time.perf_counter() + START_TIMEOUT_S
        while time.perf_counter() < deadline:
            msg = self._recv(0.05)
            if msg is not None and self.link.meet(msg):
                return

    # ---- the run ----------------------------------------------------------------------------
    def run(self, stop: threading.Event, why: Callable[[], str] | None = None) -> str:
        """Run until the duration is reached, a trip, or ``stop``; returns why it ended
        ("completed", "tripped" or "stopped"). The rig is left at 0 V in every case. ``why``
        says what set ``stop`` ("SIGINT", ...), for the ``stop`` event."""
        self.clock.start()
        self.cycle.controller.reset()
        rate = self.link.cfg.loop.rate_Hz
        self.link.event("info", "start", f"run started: "
                        f"{'lockstep' if self.lockstep else 'real time'} at {rate:g} Hz for "
                        f"{self.duration_s:g} s", 0)
        end_seq = int(round(self.duration_s / self.dt_s))
        timeout_s = protocol.LOCKSTEP_TIMEOUT_S if self.lockstep else self.safety.encoder_timeout_s
        cause = ""
        try:
            self.connect()
            self.link.send_control("start")
            last_valid = time.perf_counter()
            started = False
            reason = "completed"
            recv, handle, clock, link = self._recv, self.handle, time.perf_counter, self.link
            while True:
                if stop.is_set():
                    reason = "stopped"
                    cause = why() if why is not None else ""
                    break
                if self.safety.tripped is not None:
                    reason = "tripped"
                    break
                if link.last_seq >= end_seq:
                    break
                limit = timeout_s if started else START_TIMEOUT_S
                msg = recv(min(limit, 0.05))
                t_rx = clock()
                if msg is not None:
                    before = link.last_seq
                    handle(msg, t_rx)
                    self._waiting_s = clock()       # back at receiving
                    if link.last_seq != before:
                        last_valid = t_rx
                        started = True
                    continue
                if self.safety.check_silence(t_rx - last_valid, limit):
                    link.event("error", "trip", f"encoder_timeout: {self.safety.detail}")
        except can.CanError as exc:
            self.safety.trip("bus_error", f"bus failed: {exc}")
            self.link.event("error", "trip", f"bus_error: {self.safety.detail}")
            reason = "tripped"
        finally:
            self.safe_stop(cause)
        if reason == "completed" and self.safety.tripped is not None:
            reason = "tripped"
        return reason

    def safe_stop(self, cause: str = "") -> None:
        """Leave the rig at 0 V (:meth:`HostLink.safe_stop`), the truth held passed on, and
        the ``stop`` event, naming ``cause`` when one stopped the run early ("SIGINT")."""
        outcome = self.link.safe_stop(self._pump)
        self.truth.pass_on()
        by = f" by {cause}" if cause else ""
        self.link.event("info", "stop",
                        f"run stopped after {self.stats.cycles} cycles{by}; {outcome}")
