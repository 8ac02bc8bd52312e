"""The controller a run asks for, from the configuration and the command line."""

from __future__ import annotations

from ..config import Config
from ..errors import InputError
from .base import Controller, OpenLoop
from .pid import Pid
from .profiles import reference_profile, voltage_profile


def make_controller(cfg: Config, dt_s: float, profile: str | None = None,
                    controller: str | None = None, reference: str | None = None) -> Controller:
    """The controller a run asks for; command-line values override the configuration."""
    kind = controller or cfg.loop.controller
    if kind == "none":
        return OpenLoop(voltage_profile(profile or cfg.loop.profile))
    if kind == "pid":
        c = cfg.controller
        ref = reference_profile(reference or cfg.loop.reference, cfg.plant.theta0_rad)
        return Pid(ref, c.kp_V_per_rad, c.ki_V_per_rad_s, c.kd_V_s_per_rad, c.feedforward_V,
                   cfg.safety.V_max_V, dt_s)
    raise InputError(f"controller: unknown controller {kind!r} (known: none, pid)")
