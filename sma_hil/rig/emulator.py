"""The plant emulator: behaves like the rig's firmware on any python-can bus.

Three pieces, composed here on a bus: :class:`.firmware.Firmware`, the rig's state machine and
plant (frames in, frames out, told the time); the schedules of :mod:`.schedules`, which decide
when it samples, advances, sends RIG_STATUS and looks at its watchdog (lockstep or real time
while a sample stream runs, the status rate between streams); and :class:`Emulator`, which
reads the bus and the clock (``time.perf_counter``) and drives both, from a caller's loop
(:meth:`Emulator.pump`) or a thread of its own (:meth:`Emulator.serve`).

Timing: in real time samples are taken on absolute deadlines ``t0 + k * dt`` (no drift); in
lockstep the emulator sends sample k and advances to k+1 only when the valid PWM_CMD answering
k arrives, or when the liveness watchdog (the longer of the watchdog time and
``protocol.LOCKSTEP_TIMEOUT_S``) passes in wall-clock time (then at 0 V with the fault flag);
a rig pumped in its host's thread (``host_thread``, the embedded rig of a run) has no
wall-clock liveness watchdog in lockstep, since it cannot outlive its host.
A sample whose ENCODER frame the emulator's own fault injection kept off the bus (drop, delay,
reorder, corrupt) cannot be answered, so lockstep advances past it at once, as if its command
had been lost too.

The rig streams ENCODER and truth frames only between a RIG_CONTROL start (which, in this
emulator, also resets the plant to its initial state so runs are reproducible) and a stop;
RIG_STATUS flows always. An emulator in the host's own process (the embedded rig of a run)
hands each sample's truth to :attr:`Emulator.truth_sink` instead of the EMU_TRUTH_A/B
frames: exact, where the frames round it to their resolution, and two frames a sample fewer
to encode, send, receive and decode (a fifth of a lockstep cycle's cost).
"""

from __future__ import annotations

import threading
import time

import can

from .. import rt
from ..config import Config
from . import protocol
from .buses import Frame
from .faults import FaultSpec, frame_faults
from .firmware import EmulatorStats, EventSink, Firmware, ObservedFirmware, RigObserver, TruthSink
from .schedules import IdleSchedule, LockstepSchedule, RealTimeSchedule

#: How long (s) a rig stopped dead (the stop_after fault) lets its caller wait between pumps.
STOPPED_DEAD_POLL_S = 0.01


class Emulator:
    """The emulated rig on ``bus``: :meth:`serve` runs it in a thread of its own until ``stop``
    is set; :meth:`pump` serves it from a caller's loop. ``lockstep`` forces lockstep whatever
    a start's mode says; ``faults`` (default: none, seeded by ``emulator.seed``) are injected;
    ``on_event(level, kind, message)`` hears the firmware's events; ``observer`` (a
    :class:`~.firmware.RigObserver`, e.g. a live view) hears its samples, applied commands and
    frames, in the rig's thread (without one the firmware has no observer to ask about).

    ``host_thread`` says the rig is pumped in its host's own thread (:meth:`pump` only, never
    :meth:`serve`), as a run's embedded rig is: it cannot outlive its host, so in lockstep it
    runs no wall-clock liveness watchdog (a stall of the host's thread, its recorder waiting
    for a starved writer say, is no fault of the host's); its watchdog still fires on a
    command its fault injection dropped (:class:`~.schedules.LockstepSchedule`). A rig in a
    thread or process of its own keeps the wall-clock watchdog: its host can die."""

    def __init__(self, cfg: Config, bus: can.BusABC, *, codec: protocol.Codec | None = None,
                 lockstep: bool = False, faults: FaultSpec | None = None,
                 on_event: EventSink | None = None, observer: RigObserver | None = None,
                 host_thread: bool = False) -> None:
        self.bus = bus
        self.host_thread = host_thread
        self.codec = codec or protocol.load()
        self.faults = frame_faults(faults or FaultSpec(seed=cfg.emulator.seed))
        if observer is None:
            self.firmware = Firmware(cfg, self.codec, self.faults, self._send,
                                     force_lockstep=lockstep, on_event=on_event,
                                     on_start=self._start_stream)
        else:
            self.firmware = ObservedFirmware(cfg, self.codec, self.faults, self._send, observer,
                                             force_lockstep=lockstep, on_event=on_event,
                                             on_start=self._start_stream)
        self.stats: EmulatorStats = self.firmware.stats
        #: The firmware's state values by name (boot, idle, running, fault).
        self.STATE = self.firmware.STATE
        self._idle = IdleSchedule(self.firmware, cfg.emulator.status_rate_Hz)
        self._stream: LockstepSchedule | RealTimeSchedule | None = None

    def _send(self, frame_id: int, data: bytes) -> None:
        self.bus.send(Frame.standard(frame_id, data))

    def _start_stream(self) -> None:
        """A start was accepted: a fresh schedule for the stream, in its mode."""
        fw = self.firmware
        self._stream = (LockstepSchedule(fw, wall_clock_watchdog=not self.host_thread)
                        if fw.lockstep else RealTimeSchedule(fw))

    # ---- the firmware's state, read through ---------------------------------------------------
    @property
    def k(self) -> int:
        """The sample the rig is at (its next ENCODER frame's, or the one just sent)."""
        return self.firmware.k

    @property
    def duty(self) -> float:
        """The duty of the last applied PWM_CMD (0 after a start or stop)."""
        return self.firmware.duty

    @property
    def enable(self) -> bool:
        """The enable of the last applied PWM_CMD (False after a start or stop)."""
        return self.firmware.enable

    @property
    def state(self) -> int:
        """The firmware state (a value of :attr:`STATE`)."""
        return self.firmware.state

    @property
    def streaming(self) -> bool:
        """True between an accepted RIG_CONTROL start and a stop."""
        return self.firmware.streaming

    @property
    def fault_watchdog(self) -> bool:
        """True while the firmware's watchdog fault holds."""
        return self.firmware.fault_watchdog

    @property
    def last_answered(self) -> int | None:
        """answers_seq of the last applied PWM_CMD (None before any in this stream)."""
        return self.firmware.last_answered

    @property
    def last_cmd_wall(self) -> float:
        """When (perf_counter s) the last valid PWM_CMD, or the stream's start, arrived."""
        return self.firmware.last_command_s

    @property
    def last_status_wall(self) -> float | None:
        """When (perf_counter s) the last RIG_STATUS between streams was sent; None before the
        first (the rig still in BOOT)."""
        return self._idle.last_status_s

    @property
    def volts(self) -> float:
        """Effective voltage (V) the PWM stage delivers now."""
        return self.firmware.volts

    @property
    def truth_sink(self) -> TruthSink | None:
        """Set to a callable (sample k, true state) to take the truth off the bus."""
        return self.firmware.truth_sink

    @truth_sink.setter
    def truth_sink(self, sink: TruthSink | None) -> None:
        self.firmware.truth_sink = sink

    # ---- serving ------------------------------------------------------------------------------
    def handle(self, msg: can.Message) -> None:
        """Validate and apply one received frame (it arrived now)."""
        self.firmware.receive(msg.arbitration_id, bytes(msg.data), time.perf_counter(),
                              msg.is_extended_id)

    def pump(self) -> float:
        """Serve the rig in the caller's thread, never blocking: handle every pending frame,
        then take every step that is due. Returns when the next step is due (perf_counter
        seconds). The embedded rig of a run is driven this way, host and rig sharing one
        thread: in lockstep a run is then deterministic to the bit, in real time no thread
        switch or GIL hand-off sits between the rig's frame and the cycle."""
        while (msg := self.bus.recv(timeout=0)) is not None:
            self.handle(msg)
        now = time.perf_counter()
        fw = self.firmware
        if fw.stopped_dead:
            return now + STOPPED_DEAD_POLL_S
        stream = self._stream
        if not fw.streaming or stream is None:
            return self._idle.pump(now)
        return stream.pump(now)

    def serve(self, stop: threading.Event) -> EmulatorStats:
        """Run the rig in this thread until ``stop`` is set; returns the statistics."""
        if self.host_thread:
            raise RuntimeError("a rig built host_thread=True is pumped by its host's thread, "
                               "never served in one of its own")
        rt.tighten_timer_slack()
        clock = time.perf_counter
        while not stop.is_set():
            due = self.pump()
            wait = due - clock()
            if wait > rt.SPIN_S:
                msg = self.bus.recv(timeout=wait - rt.SPIN_S)
                if msg is not None:
                    self.handle(msg)
            elif wait > 0:
                rt.wait_until(due, clock)
        self.stats.faults = self.faults.injected()
        return self.stats
