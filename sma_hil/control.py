"""Controllers: what voltage to command, from the time and the state estimate.

One small surface (:class:`Controller`: ``reset``, ``output``) with interchangeable back ends,
so the loop never knows which one runs: :class:`OpenLoop` plays a voltage profile, :class:`Pid`
tracks an angle reference. Outputs are volts; the safety supervisor clamps them independently.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

from .config import Config
from .errors import InputError
from .profiles import Profile, reference_profile, voltage_profile


class Controller(ABC):
    """Maps (time, estimate) to a wire voltage; called once per control cycle."""

    name: str

    @abstractmethod
    def output(self, t_s: float, theta_rad: float, omega_rad_s: float) -> float:
        """Volts to command at rig time ``t_s`` given the estimated angle and rate."""

    def reset(self) -> None:  # noqa: B027 - optional hook: stateless controllers need nothing
        """Forget internal state (integrators) before a run."""

    def reference(self, t_s: float) -> float:
        """The angle reference at ``t_s`` (nan for open loop)."""
        return math.nan


class OpenLoop(Controller):
    """A voltage profile, independent of the state."""

    name = "open-loop"

    def __init__(self, profile: Profile) -> None:
        self.profile = profile

    def output(self, t_s: float, theta_rad: float, omega_rad_s: float) -> float:
        return self.profile(t_s)


class Pid(Controller):
    """PID on the arm angle with anti-windup; output clamped to [0, V_max] (heating only).

    u = feedforward + kp e + ki integral(e) - kd omega (derivative on the measured rate, so a
    reference step gives no derivative kick). Anti-windup by conditional integration: the
    integrator only moves when the output is not saturated, or when the error drives the output
    back out of saturation.
    """

    name = "pid"

    def __init__(self, reference: Profile, kp: float, ki: float, kd: float, feedforward_V: float,
                 V_max_V: float, dt_s: float) -> None:
        self._reference = reference
        self.kp, self.ki, self.kd = kp, ki, kd
        self.feedforward_V = feedforward_V
        self.V_max_V = V_max_V
        self.dt_s = dt_s
        self.integral = 0.0

    def reset(self) -> None:
        self.integral = 0.0

    def reference(self, t_s: float) -> float:
        return self._reference(t_s)

    def output(self, t_s: float, theta_rad: float, omega_rad_s: float) -> float:
        error = self._reference(t_s) - theta_rad
        base = self.feedforward_V + self.kp * error - self.kd * omega_rad_s
        trial = base + self.ki * (self.integral + error * self.dt_s)
        if (trial < self.V_max_V or error < 0) and (trial > 0.0 or error > 0):
            self.integral += error * self.dt_s
        u = base + self.ki * self.integral
        return min(max(u, 0.0), self.V_max_V)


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
