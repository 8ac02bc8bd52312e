"""PID on the measured arm angle: the baseline every state controller is measured against."""

from __future__ import annotations

from .base import Controller
from .profiles import Profile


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

