"""The heat and torque disturbances a disturbed truth is driven with: the process noise the
coupled filter assumes (docs/MODEL.md, "Process noise"), made real.

White noise of spectral density q_T (degC^2/s) on the wire's temperature enters as a random
power over each sample, W/m (so the transformation follows it by the memory rule, as it would
follow a draught); white noise of q_omega (rad^2/s^3) on the arm's rate as a random change of
the rate at the end of each sample, rad/s.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from . import model
from .model import Params, PlantState


class Disturbances(NamedTuple):
    """Per sample k: the heat power over it (W/m) and the kick to the rate after it (rad/s)."""

    heat_W_per_m: list[float]
    kick_rad_s: list[float]

    @classmethod
    def none(cls, n: int) -> Disturbances:
        """No disturbance over ``n`` samples."""
        return cls([0.0] * n, [0.0] * n)

    @classmethod
    def draw(cls, p: Params, q_temp_C2_per_s: float, q_omega_rad2_per_s3: float, dt_s: float,
             n: int, rng: np.random.Generator) -> Disturbances:
        """``n`` samples of both disturbances, the heat drawn first."""
        heat = rng.standard_normal(n) * math.sqrt(q_temp_C2_per_s / dt_s) * p.m_cp_J_per_m_C
        kick = rng.standard_normal(n) * math.sqrt(q_omega_rad2_per_s3 * dt_s)
        return cls(heat.tolist(), kick.tolist())

    def step(self, p: Params, s: PlantState, k: int, volts: float, dt_s: float) -> PlantState:
        """The plant over sample ``k`` at ``volts`` (V) with its disturbances."""
        s = model.step(p, s, volts, dt_s, heat_W_per_m=self.heat_W_per_m[k])
        kick = self.kick_rad_s[k]
        if kick:
            s = s._replace(omega_rad_s=s.omega_rad_s + kick)
        return s
