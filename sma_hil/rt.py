"""Real-time helpers: tight timer slack, absolute-deadline waits, a synthetic clock.

Linux lets a thread's sleeps overshoot by its timer slack (50 us by default); a periodic sender
at 1 kHz wants it near zero. :func:`tighten_timer_slack` sets it for the calling thread (no
privileges needed). :func:`wait_until` sleeps to just before an absolute deadline and spins the
rest, so a schedule of absolute deadlines does not drift and each wake is within microseconds.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager

_PR_SET_TIMERSLACK = 29
#: Sleep to this far before a deadline, then spin (seconds).
SPIN_S = 150e-6


def tighten_timer_slack(slack_ns: int = 1000) -> bool:
    """Set the calling thread's timer slack; False where the platform does not allow it."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.prctl(_PR_SET_TIMERSLACK, slack_ns, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


#: The interpreter switch interval in real time: a thread waiting for the GIL (the cycle woken
#: by a frame) gets it within this time instead of the default 5 ms.
SWITCH_INTERVAL_S = 2e-4


@contextmanager
def switch_interval(seconds: float = SWITCH_INTERVAL_S) -> Iterator[None]:
    """Run the block with the interpreter's thread switch interval set to ``seconds``."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(seconds)
    try:
        yield
    finally:
        sys.setswitchinterval(old)


def wait_until(deadline: float, clock=time.perf_counter) -> float:
    """Wait until ``clock()`` reaches ``deadline`` (seconds); returns the time of the wake."""
    remaining = deadline - clock()
    if remaining > SPIN_S:
        time.sleep(remaining - SPIN_S)
    now = clock()
    while now < deadline:
        now = clock()
    return now


class SyntheticClock:
    """A clock for lockstep runs: sample k is at ``k * dt_s`` after the run's start."""

    def __init__(self, start_ns: int, dt_s: float) -> None:
        self.start_ns = start_ns
        self.dt_ns = dt_s * 1e9

    def at(self, k: int) -> int:
        """log_time in ns of sample k."""
        return self.start_ns + int(round(k * self.dt_ns))
