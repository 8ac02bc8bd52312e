"""The safety supervisor: independent of the controller, it has the last word on the voltage.

Every command passes :meth:`Supervisor.clamp`: a hard clamp to [0, V_max] (a non-finite value
is 0 V), and 0 V once tripped. A trip latches, has one cause, and ends the run at 0 V:

- ``over_temperature``: the estimated wire temperature passed T_max, or (with
  ``safety.heat_balance_check``) the temperature of the heat balance driven by the commanded
  voltage alone, :class:`HeatBound`, did;
- ``encoder_timeout``: no valid ENCODER frame for the encoder timeout;
- ``estimator_divergence``: the innovation test failed on that many consecutive samples;
- ``rig_fault``: the rig reported a fault (its watchdog, over-current, supply low);
- ``bus_error``: sending on the bus failed.
"""

from __future__ import annotations

import math

from ..config import Safety
from ..plant import model
from ..plant.model import Params

TRIP_CAUSES = ("over_temperature", "encoder_timeout", "estimator_divergence", "rig_fault",
               "bus_error")


class HeatBound:
    """The wire temperature from the heat balance alone (spec eqs. 6-7), driven by the voltage
    commanded over each sample and by no measurement, from the configured initial temperature.

    The estimator's temperature is corrected through the measured angle, so a wrong angle can
    drag it down: a stuck encoder on a moving arm pulls the coupled EKF's estimate several
    degrees below the truth in half a second. This bound cannot be fooled that way. It
    integrates like the plant model (its substeps, :func:`sma_hil.plant.model.heat_substep`),
    so on the emulated rig it is the true temperature to within the PWM duty's resolution; on
    a real rig a supply below nominal makes it read high (a safe error), a wire cooled worse
    than the model (still air where the model assumed a draught) makes it read low (no worse
    than without it: the estimate's own check still trips).
    """

    def __init__(self, p: Params, dt_s: float) -> None:
        self.p = p
        self.substeps = model.substeps_for(p, dt_s)
        self.h_s = dt_s / self.substeps
        self.temp_C = p.temp0_C

    def advance(self, volts: float) -> None:
        """One sample at the effective voltage ``volts``."""
        p, h, temp = self.p, self.h_s, self.temp_C
        power = model.joule_power(p, volts)
        for _ in range(self.substeps):
            temp = model.heat_substep(p, temp, power, h)
        self.temp_C = temp


class Supervisor:
    """Clamps every command and decides trips; ``tripped`` holds the cause once tripped.

    ``heat`` (optional) is the :class:`HeatBound` checked against T_max beside the estimate;
    its owner advances it each sample.
    """

    def __init__(self, cfg: Safety, heat: HeatBound | None = None) -> None:
        self.heat = heat
        self.V_max_V = cfg.V_max_V
        self.T_max_C = cfg.T_max_C
        self.encoder_timeout_s = cfg.encoder_timeout_s
        self.fail_limit = cfg.innovation_fail_count
        self.tripped: str | None = None
        self.detail = ""
        self.consecutive_failures = 0
        self.clamped = 0

    def clamp(self, volts: float) -> float:
        """The voltage that may be sent: in [0, V_max], 0 when tripped or not finite; a
        request above V_max counts in ``clamped``."""
        if self.tripped is not None or not volts > 0.0:
            return 0.0
        if volts < self.V_max_V:
            return volts
        if volts > self.V_max_V:
            self.clamped += 1
        return self.V_max_V

    def trip(self, cause: str, detail: str) -> bool:
        """Latch a trip (``cause`` one of TRIP_CAUSES); True if this call tripped (the first cause
        wins)."""
        if cause not in TRIP_CAUSES:
            raise ValueError(f"unknown trip cause {cause!r}")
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
        heat = self.heat
        if heat is not None and not heat.temp_C <= self.T_max_C:
            return self.trip("over_temperature",
                             f"wire temperature from the heat balance {heat.temp_C:.1f} C above "
                             f"{self.T_max_C:g} C (estimated {temp_C:.1f} C)")
        return False

    def check_silence(self, silent_s: float, limit_s: float | None = None) -> bool:
        """Trip when no valid ENCODER frame came for ``limit_s`` (default: the encoder
        timeout); a NaN silence never trips."""
        limit = self.encoder_timeout_s if limit_s is None else limit_s
        if silent_s > limit and not math.isnan(silent_s):
            return self.trip("encoder_timeout",
                             f"no valid ENCODER frame for {silent_s * 1e3:.0f} ms")
        return False
