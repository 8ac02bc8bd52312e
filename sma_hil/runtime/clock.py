"""The log clock: the time each sample is logged at."""

from __future__ import annotations

import time


class LogClock:
    """The log time of each sample: the wall clock in real time; in lockstep a synthetic
    clock, sample k at k dt after :meth:`start` (the two latest computed are kept: a cycle
    stamps its sample, the one before and the rig's next)."""

    __slots__ = ("lockstep", "dt_s", "t0_ns", "_stamps")

    def __init__(self, lockstep: bool, dt_s: float) -> None:
        self.lockstep, self.dt_s = lockstep, dt_s
        self.start()

    def start(self) -> None:
        """The run starts now."""
        self.t0_ns = time.time_ns()
        #: (seq, ns) of the latest and of the one before (seq -2: none yet)
        self._stamps = ((-2, 0), (-2, 0))

    def ns(self, seq: int) -> int:
        """The log time of sample ``seq``, ns."""
        if not self.lockstep:
            return time.time_ns()
        latest, before = self._stamps
        if seq == latest[0]:
            return latest[1]
        if seq == before[0]:
            return before[1]
        stamp = self.t0_ns + round(seq * self.dt_s * 1e9) if seq > 0 else self.t0_ns
        self._stamps = ((seq, stamp), latest)
        return stamp
