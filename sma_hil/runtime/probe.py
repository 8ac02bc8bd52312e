"""Stage times of each control cycle, for benchmarks, taken from outside the cycle.

:meth:`StageProbe.attach` wraps the methods the loop calls on its parts (the codec's decode,
the estimator's update, the cycle's control and prediction, the cycle's report), each wrapper
noting when its call returned; the cycle's own code has no timing in it. One row of
:data:`STAGES` a cycle, perf_counter seconds, in a flat ``array("d")`` (no object a cycle
for the garbage collector to count).
"""

from __future__ import annotations

import math
import time
from array import array
from collections.abc import Callable
from typing import Any

import numpy as np

from .loop import Loop

#: A cycle's stage times: the frame received (the loop's receive time), decoded, the estimator
#: corrected, the voltage controlled and clamped, the command sent, the prediction made, the
#: cycle reported (its signals handed to the recorder).
STAGES = ("received", "decoded", "corrected", "controlled", "sent", "predicted", "reported")


class StageProbe:
    """The stage times of every cycle of one loop (:meth:`rows`)."""

    def __init__(self) -> None:
        self.log = array("d")
        self._t = [0.0] * len(STAGES)

    def _stamp(self, fn: Callable[..., Any], slot: int) -> Callable[..., Any]:
        t, clock = self._t, time.perf_counter

        def stamped(*args: Any) -> Any:
            out = fn(*args)
            t[slot] = clock()
            return out
        return stamped

    def attach(self, loop: Loop) -> StageProbe:
        """Time ``loop``'s cycles from now on (before its run); returns self."""
        codec, est, cycle, report = loop.codec, loop.cycle.est, loop.cycle, loop.report
        codec.decode = self._stamp(codec.decode, 1)            # type: ignore[method-assign]
        est.update = self._stamp(est.update, 2)                # type: ignore[method-assign]
        cycle.control = self._stamp(cycle.control, 3)          # type: ignore[method-assign]
        cycle.predict = self._stamp(cycle.predict, 5)          # type: ignore[method-assign]
        done, t, log, clock = report.cycle_done, self._t, self.log, time.perf_counter

        def reported(seq: int, last: int, counts: int, theta_rad: float, rig_us: int,
                     volts: float, data_tx: bytes, t_rx: float, t_tx: float,
                     miss: bool, arrival_us: float = math.nan, late: bool = False) -> None:
            done(seq, last, counts, theta_rad, rig_us, volts, data_tx, t_rx, t_tx, miss,
                 arrival_us, late)
            log.extend((t_rx, t[1], t[2], t[3], t_tx, t[5], clock()))

        report.cycle_done = reported                           # type: ignore[method-assign]
        return self

    def rows(self) -> np.ndarray:
        """The stage times so far, one row of :data:`STAGES` a cycle (s)."""
        return np.frombuffer(self.log, dtype=np.float64).reshape(-1, len(STAGES))
