"""The safety supervisor: independent of the controller, it has the last word on the voltage.

Every command passes :meth:`Supervisor.clamp`: a hard clamp to [0, V_max] (a non-finite value
is 0 V), and 0 V once tripped. A trip latches, has one cause, and ends the run at 0 V:

- ``over_temperature``: the estimated wire temperature passed T_max;
- ``encoder_timeout``: no valid ENCODER frame for the encoder timeout;
- ``estimator_divergence``: the innovation test failed on that many consecutive samples;
- ``rig_fault``: the rig reported a fault (its watchdog, over-current, supply low);
- ``bus_error``: sending on the bus failed.
"""

from __future__ import annotations

import math

from .config import Safety

TRIP_CAUSES = ("over_temperature", "encoder_timeout", "estimator_divergence", "rig_fault",
               "bus_error")


class Supervisor:
    """Clamps every command and decides trips; ``tripped`` holds the cause once tripped."""

    def __init__(self, cfg: Safety) -> None:
        self.V_max_V = cfg.V_max_V
        self.T_max_C = cfg.T_max_C
        self.encoder_timeout_s = cfg.encoder_timeout_s
        self.fail_limit = cfg.innovation_fail_count
        self.tripped: str | None = None
        self.detail = ""
        self.consecutive_failures = 0

    def clamp(self, volts: float) -> float:
        """The voltage that may be sent: in [0, V_max], 0 when tripped or not finite."""
        if self.tripped is not None or not volts > 0.0:
            return 0.0
        return volts if volts < self.V_max_V else self.V_max_V

    def trip(self, cause: str, detail: str) -> bool:
        """Latch a trip; True if this call tripped (the first cause wins)."""
        if self.tripped is not None:
            return False
        self.tripped = cause
        self.detail = detail
        return True

    def check_estimate(self, temp_C: float, accepted: bool, measured: bool) -> bool:
        """Trip on over-temperature or persistent innovation failures; True if it tripped now."""
        if measured:
            self.consecutive_failures = 0 if accepted else self.consecutive_failures + 1
            if self.consecutive_failures >= self.fail_limit:
                return self.trip("estimator_divergence",
                                 f"innovation test failed on {self.consecutive_failures} "
                                 "consecutive samples")
        if not temp_C <= self.T_max_C:
            return self.trip("over_temperature",
                             f"estimated wire temperature {temp_C:.1f} C above {self.T_max_C:g} C")
        return False

    def check_silence(self, silent_s: float) -> bool:
        """Trip when no valid ENCODER frame came for the encoder timeout."""
        if silent_s > self.encoder_timeout_s and not math.isnan(silent_s):
            return self.trip("encoder_timeout",
                             f"no valid ENCODER frame for {silent_s * 1e3:.0f} ms")
        return False
