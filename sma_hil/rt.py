"""Real-time helpers: tight timer slack, absolute-deadline waits, CPU pinning, a synthetic clock.

Linux lets a thread's sleeps overshoot by its timer slack (50 us by default); a periodic sender
at 1 kHz wants it near zero. :func:`tighten_timer_slack` sets it for the calling thread (no
privileges needed). :func:`wait_until` sleeps to just before an absolute deadline and spins the
rest, so a schedule of absolute deadlines does not drift and each wake is within microseconds.

:func:`cycle_cpu`, :func:`pinned` and :func:`keep_off` give the control cycle a CPU of its own
(no privileges needed): the cycle's thread runs on one CPU and the log writer's process on the
others. Left to the scheduler, the writer, woken by the cycle's pipe writes, tends to be placed
on the cycle's CPU and delays the cycle's next wake by milliseconds; on this 2-CPU machine the
separation cut deadline misses from 1.6-2.3 % to 0.3-0.95 % (20 s runs). :func:`fifo` runs the
cycle's thread under SCHED_FIFO where the process may (root, CAP_SYS_NICE or RLIMIT_RTPRIO):
pinned and FIFO, misses fell to 0.28-0.34 % and the p99 latency to 83-107 us, the level of
cyclictest's own floor here.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Any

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


def cycle_cpu(requested: int = -1) -> int | None:
    """The CPU for the control cycle: ``requested``, or with -1 the last CPU this process may
    run on. None where there is nothing to separate (one CPU, or no CPU affinity on this
    platform). Raises ValueError for a CPU this process may not run on."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    allowed = os.sched_getaffinity(0)
    if requested >= 0 and requested not in allowed:
        raise ValueError(f"CPU {requested} is not one this process may run on "
                         f"({', '.join(map(str, sorted(allowed)))})")
    if len(allowed) < 2:
        return None
    return requested if requested >= 0 else max(allowed)


@contextmanager
def pinned(cpu: int | None) -> Iterator[None]:
    """Run the block with the calling thread on ``cpu`` alone (None: as it is); the thread's
    CPUs are restored after. Threads started inside inherit the pinning."""
    if cpu is None:
        yield
        return
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {cpu})
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


def keep_off(pid: int | None, cpu: int | None) -> None:
    """Let process ``pid``, every thread of it (the threads it started already, a server's
    say, keep their own CPUs otherwise), run on any of its CPUs but ``cpu`` (nothing when it
    has no other, either is None or the process is gone)."""
    if pid is None or cpu is None:
        return
    try:
        threads = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:                 # gone, or no /proc: the process's main thread alone
        threads = [pid]
    for tid in threads:
        try:
            others = os.sched_getaffinity(tid) - {cpu}
            if others:
                os.sched_setaffinity(tid, others)
        except (ProcessLookupError, PermissionError):
            pass


@contextmanager
def fifo(priority: int) -> Iterator[str]:
    """Run the block with the calling thread under SCHED_FIFO at ``priority`` (1 to 99; 0: as
    it is), its policy restored after; yields what the thread runs under, for the log:
    "SCHED_FIFO 50", or normal scheduling and why."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        yield "normal scheduling"
        return
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        yield (f"normal scheduling: SCHED_FIFO {priority} not permitted ({exc.strerror}; it "
               "needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO of at least the priority)")
        return
    try:
        yield f"SCHED_FIFO {priority}"
    finally:
        os.sched_setscheduler(0, *before)


#: What :func:`signal.signal` takes and returns: a function, SIG_DFL / SIG_IGN, or None.
SignalHandler = Callable[[int, FrameType | None], Any] | int | None


class StopOnSignals:
    """SIGINT / SIGTERM set ``stop`` (the first one received is kept in ``received``); the
    previous handlers come back on exit. Outside the main thread, where Python cannot take
    signals, it does nothing."""

    def __init__(self, stop: threading.Event) -> None:
        self.stop = stop
        self.received: int | None = None
        self._old: dict[int, SignalHandler] = {}

    def _handler(self, signum: int, frame) -> None:
        if self.received is None:
            self.received = signum
        self.stop.set()

    def __enter__(self) -> StopOnSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
