"""The control cycle's side of the recorder: hand-offs held in a list, drops beyond the queue.

Each call of :class:`HandOff` (:meth:`~HandOff.encoder`, :meth:`~HandOff.command`, ...) appends
one tuple ``(topic code, log time ns, *fields)`` (:mod:`sma_hil.log.schema`) to
:attr:`HandOff.held`: no JSON, no disk, no lock, no other allocation; safe from several
threads. Once a batch is held, the next data hand-off (encoder, command, ekf, truth, timing,
cycle: on the loop's cycle they all come after the command is sent) calls the ``send``
function it was built with, which passes on what it can; :meth:`~HandOff.frame` and
:meth:`~HandOff.event` only append (a received frame and a rejection come before the command;
the emulator thread logs events) unless ``queue_size`` messages are held. What the sender
cannot pass on it keeps (:meth:`HandOff.hold`): beyond ``queue_size`` the newest are dropped
and counted per topic (:attr:`HandOff.dropped`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from .schema import COMMAND, EKF, ENCODER, EVENT, FRAME, TIMING, TOPIC_NAMES, TRUTH


class HandOff:
    """The hand-off queue of one recorder: ``send`` is called (by the hand-off that finds a
    batch of ``batch`` messages due) to pass on what is held."""

    def __init__(self, queue_size: int, batch: int, can_frames: bool,
                 send: Callable[[], None]) -> None:
        self.held: list[tuple] = []
        """The hand-offs not yet passed on, oldest first (the sender takes them from here)."""
        self.dropped = [0] * len(TOPIC_NAMES)
        """Messages dropped beyond the queue's size, per topic (in TOPIC_NAMES' order)."""
        self.drop_time_ns = 0
        """The latest log time of a dropped message (ns; 0 before any)."""
        self.send_by = math.inf
        """The monotonic time (s) by which what is held is to be passed on (the flusher's)."""
        self._cap = queue_size
        self._batch = min(batch, queue_size)
        self._send_at = self._batch        # a hand-off sends when the list is this long
        self._can_frames = can_frames
        self._send = send

    def encoder(self, log_time_ns: int, seq: int, counts: int, theta_rad: float,
                rig_time_us: int) -> None:
        """An encoder sample as decoded (theta in rad, the rig's timestamp in us)."""
        held = self.held
        held.append((ENCODER, log_time_ns, seq, counts, theta_rad, rig_time_us))
        if len(held) >= self._send_at:
            self._send()

    def command(self, log_time_ns: int, seq: int, duty: float, voltage_V: float,
                reference_rad: float = math.nan) -> None:
        """The command sent for sample ``seq``: PWM duty in [0, 1], its voltage in V and the
        controller's angle reference in rad (nan, logged as null: open loop)."""
        held = self.held
        held.append((COMMAND, log_time_ns, seq, duty, voltage_V, reference_rad))
        if len(held) >= self._send_at:
            self._send()

    def ekf(self, log_time_ns: int, seq: int, snapshot: tuple[float, ...]) -> None:
        """The estimate after sample ``seq``: (theta_rad, omega_rad_s, sigma_MPa, temp_C,
        var0..var3, innovation_rad, nis); NaN is recorded as null."""
        held = self.held
        held.append((EKF, log_time_ns, seq, snapshot))
        if len(held) >= self._send_at:
            self._send()

    def truth(self, log_time_ns: int, seq: int, theta_rad: float, omega_rad_s: float,
              sigma_MPa: float, temp_C: float, xi: float, strain: float) -> None:
        """The emulated plant's true state at sample ``seq``."""
        held = self.held
        held.append((TRUTH, log_time_ns, seq, theta_rad, omega_rad_s, sigma_MPa, temp_C, xi,
                     strain))
        if len(held) >= self._send_at:
            self._send()

    def timing(self, log_time_ns: int, cycle: int, latency_us: float, period_us: float,
               deadline_miss: bool, arrival_us: float = math.nan,
               late_arrival: bool = False) -> None:
        """One control cycle's latency (frame received to command sent) and period, in us; a
        miss, how long past its slot the frame came, and whether the miss was its coming late
        (docs/LOG.md)."""
        held = self.held
        held.append((TIMING, log_time_ns, cycle, latency_us, period_us, deadline_miss,
                     arrival_us, late_arrival))
        if len(held) >= self._send_at:
            self._send()

    def cycle(self, log_time_ns: int, seq: int, counts: int, theta_rad: float,
              rig_time_us: int, duty: float, voltage_V: float, reference_rad: float,
              frame_id: int, data: bytes, snapshot: tuple[float, ...], cycle: int,
              latency_us: float, period_us: float, deadline_miss: bool,
              arrival_us: float = math.nan, late_arrival: bool = False) -> None:
        """A control cycle's signals in one hand-off, all at ``log_time_ns``: as
        :meth:`encoder`, :meth:`command`, :meth:`frame` (the command's, "tx"), :meth:`ekf` and
        :meth:`timing`, in that order."""
        held = self.held
        held.append((ENCODER, log_time_ns, seq, counts, theta_rad, rig_time_us))
        held.append((COMMAND, log_time_ns, seq, duty, voltage_V, reference_rad))
        if self._can_frames:
            held.append((FRAME, log_time_ns, frame_id, data, "tx"))
        held.append((EKF, log_time_ns, seq, snapshot))
        held.append((TIMING, log_time_ns, cycle, latency_us, period_us, deadline_miss,
                     arrival_us, late_arrival))
        if len(held) >= self._send_at:
            self._send()

    def frame(self, log_time_ns: int, frame_id: int, data: bytes, direction: str) -> None:
        """A CAN frame, ``direction`` "rx" or "tx"; ``data`` must not be mutated afterwards.
        Ignored when built with ``can_frames=False``."""
        if not self._can_frames:
            return
        held = self.held
        held.append((FRAME, log_time_ns, frame_id, data, direction))
        if len(held) >= self._cap:
            self._send()

    def event(self, log_time_ns: int, level: str, kind: str, message: str) -> None:
        """An event: ``level`` "info", "warning" or "error"; ``kind`` e.g. "trip", "fault"."""
        held = self.held
        held.append((EVENT, log_time_ns, level, kind, message))
        if len(held) >= self._cap:
            self._send()

    # -- the sender's side --------------------------------------------------------------------

    @property
    def dropped_total(self) -> int:
        """Messages dropped so far, all topics."""
        return sum(self.dropped)

    def hold(self) -> None:
        """Keep what is held, dropping the newest beyond the queue's size (as from a full
        queue); the next batch is due a batch later."""
        held, cap, dropped = self.held, self._cap, self.dropped
        while len(held) > cap:
            item = held.pop()
            dropped[item[0]] += 1
            t = item[1]
            if type(t) is int and t > self.drop_time_ns:
                self.drop_time_ns = t
        self._send_at = min(len(held) + self._batch, self._cap + 1)

    def passed_on(self) -> None:
        """All that was held has been passed on: the next batch is due a batch from now."""
        self._send_at = self._batch

    def discard(self) -> int:
        """Let go of everything held; returns how many messages that was."""
        held = self.held
        n = len(held)
        del held[:n]
        self._send_at = self._batch
        self.send_by = math.inf
        return n
