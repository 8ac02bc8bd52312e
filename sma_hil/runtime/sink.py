"""What the runtime hands its signals to: :class:`SignalSink`."""

from __future__ import annotations

import math
from typing import Protocol


class SignalSink(Protocol):
    """Where a run's signals go (:class:`sma_hil.log.recorder.Recorder`; anything with these
    methods). Log times in ns; each call only queues: it runs on the cycle."""

    def command(self, log_time_ns: int, seq: int, duty: float, voltage_V: float,
                reference_rad: float = math.nan) -> None: ...

    def truth(self, log_time_ns: int, seq: int, theta_rad: float, omega_rad_s: float,
              sigma_MPa: float, temp_C: float, xi: float, strain: float) -> None: ...

    def cycle(self, log_time_ns: int, seq: int, counts: int, theta_rad: float,
              rig_time_us: int, duty: float, voltage_V: float, reference_rad: float,
              frame_id: int, data: bytes, snapshot: tuple[float, ...], cycle: int,
              latency_us: float, period_us: float, deadline_miss: bool,
              arrival_us: float = math.nan, late_arrival: bool = False) -> None:
        """One cycle's encoder sample, command, command frame (tx), estimate and timing, in
        one call (the recorder's topics of those names)."""

    def frame(self, log_time_ns: int, frame_id: int, data: bytes, direction: str) -> None: ...

    def event(self, log_time_ns: int, level: str, kind: str, message: str) -> None: ...
