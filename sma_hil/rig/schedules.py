"""When the emulated firmware samples, advances its plant, sends RIG_STATUS and looks at its
watchdog: one schedule per timing mode of PROTOCOL.md, and one between sample streams.

Each is driven by ``pump(now_s)``, ``now_s`` being the caller's clock (s, perf_counter for the
emulator); it takes every step due by then and returns when (s, the same clock) the next one
is due: ``now_s`` itself when the caller should come back at once (the rig stopped dead).
"""

from __future__ import annotations

import math

from .firmware import Firmware


class IdleSchedule:
    """Between sample streams: RIG_STATUS every 1 / ``status_rate_Hz`` s of the caller's clock;
    the first one ends BOOT (initialisation done)."""

    def __init__(self, firmware: Firmware, status_rate_Hz: float) -> None:
        self.firmware = firmware
        self.period_s = 1.0 / status_rate_Hz
        #: When (s) the last RIG_STATUS between streams was sent; None before the first.
        self.last_status_s: float | None = None

    def pump(self, now_s: float) -> float:
        """Send RIG_STATUS if one is due; returns when (s) the next one is."""
        last = self.last_status_s
        if last is None or now_s - last >= self.period_s:
            self.last_status_s = last = now_s
            self.firmware.finish_boot()
            self.firmware.send_status()
        return last + self.period_s


class LockstepSchedule:
    """One lockstep stream: sample k is sent and the plant advances to k+1 when the valid
    PWM_CMD answering k has arrived; at once when k's ENCODER frame never went on the bus
    intact (the emulator's own fault injection: it cannot be answered); or when the liveness
    watchdog (:attr:`Firmware.watchdog_s` of the caller's clock) passes with no answer, after the
    firmware's watchdog check (in RUNNING: its watchdog fault, then at 0 V). RIG_STATUS goes
    with the samples at its rate of model time.

    Without ``wall_clock_watchdog`` (a rig pumped in its host's own thread, which it cannot
    outlive: a gap in the caller's clock is its host busy, never its host gone) no time passes
    for the watchdog: the rig waits for the answer however long it takes, and its watchdog
    fires when it is known that no answer will come, the fault injection having dropped the
    command answering k (in RUNNING: its watchdog fault, then at 0 V, at once)."""

    def __init__(self, firmware: Firmware, wall_clock_watchdog: bool = True) -> None:
        self.firmware = firmware
        self.wall_clock_watchdog = wall_clock_watchdog
        #: The sample whose answer is awaited (None between samples).
        self.awaiting: int | None = None
        #: When (s) that sample was sent.
        self.awaiting_since_s = 0.0

    def pump(self, now_s: float) -> float:
        """Take every lockstep step due at ``now_s`` (s); returns when (s) the next one is:
        when the liveness watchdog would pass (infinity without the wall-clock watchdog: only
        a frame moves the rig on), or ``now_s`` once the rig stopped dead."""
        fw = self.firmware
        wall = self.wall_clock_watchdog
        while not fw.stopped_dead:
            awaiting = self.awaiting
            if awaiting is None:
                self.awaiting_since_s = now_s
                if fw.sample():
                    self.awaiting = fw.k
                    return now_s + fw.watchdog_s if wall else math.inf
                fw.advance()
            elif fw.answered_k == awaiting or (
                    wall and now_s - self.awaiting_since_s >= fw.watchdog_s):
                if wall:
                    fw.check_watchdog(now_s)
                self.awaiting = None
                fw.advance()
            elif not wall and fw.answer_lost(awaiting):
                fw.trip_watchdog(f"the PWM_CMD answering sample {awaiting} was lost")
                self.awaiting = None
                fw.advance()
            else:
                return self.awaiting_since_s + fw.watchdog_s if wall else math.inf
        return now_s


class RealTimeSchedule:
    """One real-time stream: sample k is sent at its absolute deadline t0 + k dt (t0 the first
    pump's time, dt :attr:`Firmware.dt_s`), after the watchdog check, and the plant advances to
    k+1 at the next deadline. A late pump catches up with a burst; the schedule never drifts.
    RIG_STATUS goes with the samples at its rate."""

    def __init__(self, firmware: Firmware) -> None:
        self.firmware = firmware
        #: The stream's time origin (s), set by the first pump.
        self.t0_s: float | None = None
        #: Whether sample k (the firmware's) has been sent.
        self.sent = False

    def pump(self, now_s: float) -> float:
        """Take every step due by ``now_s`` (s); returns the next deadline (s), or ``now_s``
        once the rig stopped dead."""
        fw = self.firmware
        dt = fw.dt_s
        if self.t0_s is None:
            self.t0_s = now_s - fw.k * dt
        t0 = self.t0_s
        while not fw.stopped_dead:
            deadline = t0 + fw.k * dt
            if not self.sent:
                if now_s < deadline:
                    return deadline
                fw.check_watchdog(now_s)
                fw.sample()
                self.sent = True
            following = deadline + dt
            if now_s < following:
                return following
            fw.advance()
            self.sent = False
        return now_s
