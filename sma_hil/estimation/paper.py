"""The 2004 paper's EKF, exactly as the paper has it: the baseline.

State x = (theta_rad, omega_rad_s, sigma_MPa, temp_C), z = theta + v with R = sigma_v^2 (by
default the quantisation's variance, taken as white noise as the paper does). Its velocity and
stress come from differences of its last two estimates; its temperature runs the heat equation
open loop (the gain on temperature is exactly zero). docs/MODEL.md, "The paper's filter".
"""

from __future__ import annotations

import math

import numpy as np

from ..plant import model
from ..plant.model import Params, PlantState
from .base import PA_PER_MPA, Estimator, Matrix4, State, Triangle


def paper_transition(p: Params, dt_s: float, x: State, theta_older_rad: float,
                     accel_rad_s2: float, volts: float) -> tuple[State, Matrix4]:
    """The paper's discretised model f and its Jacobian A (docs/MODEL.md), filter units.

    ``x`` is the estimate x(k-1); ``theta_older_rad`` is x1(k-2) and ``accel_rad_s2`` the
    acceleration (x2(k-1) - x2(k-2)) / dt. The paper takes both as known inputs of the step, so
    A is the Jacobian of f over x(k-1) with them held: A32 = c / (r_p A_w), as the paper has
    it. The torques come from :func:`~sma_hil.plant.model.arm_accel` (stress is the one that gives
    the estimated acceleration) and the heat equation from :func:`~sma_hil.plant.model.temp_rate`.
    """
    theta, omega, _, temp = x
    d_theta, d_omega, d_sigma = model.arm_accel_partials(p, theta)
    sigma_MPa = (accel_rad_s2 - model.arm_accel(p, theta, omega, 0.0)) / d_sigma / PA_PER_MPA
    temp1 = temp + dt_s * model.temp_rate(p, temp, model.joule_power(p, volts))
    x1 = (theta + dt_s * omega, (theta - theta_older_rad) / dt_s, sigma_MPa, temp1)
    scale = -1.0 / (d_sigma * PA_PER_MPA)
    A = ((1.0, dt_s, 0.0, 0.0), (1.0 / dt_s, 0.0, 0.0, 0.0),
         (d_theta * scale, d_omega * scale, 0.0, 0.0),
         (0.0, 0.0, 0.0, 1.0 + dt_s * model.temp_rate_dT(p, temp)))
    return x1, A


class PaperEKF(Estimator):
    """The paper's EKF: P0 = p0 I, Q = q I per sample, R = sigma_v^2, H = [1, 0, 0, 0].

    It remembers the estimate before the last (angle and velocity) for its velocity and
    acceleration differences. The paper leaves that estimate undefined at the first step; there
    it is the current estimate moved back one sample at its own velocity (x1 - dt x2, x2), so
    the first step predicts the estimate's own velocity and zero acceleration.
    """

    name = "paper"

    def __init__(self, p: Params, dt_s: float, x0: State, p0: float, q: float,
                 sigma_v_rad: float, gate_chi2: float) -> None:
        super().__init__(dt_s, gate_chi2)
        self._p = p
        self._x: State = tuple(float(v) for v in x0)  # type: ignore[assignment]
        self._P: Triangle = (p0, 0.0, 0.0, 0.0, p0, 0.0, 0.0, p0, 0.0, p0)
        self._R = float(sigma_v_rad) ** 2
        self._q = float(q)
        self._older: tuple[float, float] | None = None

    @property
    def x(self) -> np.ndarray:
        return np.array(self._x)

    @property
    def P(self) -> np.ndarray:
        a, b, c, d, e, f, g, h, i, j = self._P
        return np.array([[a, b, c, d], [b, e, f, g], [c, f, h, i], [d, g, i, j]])

    def coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        return self.x, self.P

    def truth_coordinates(self, truth: PlantState) -> np.ndarray:
        return np.array([truth.theta_rad, truth.omega_rad_s, truth.sigma_Pa / PA_PER_MPA,
                         truth.temp_C])

    def snapshot(self) -> tuple[float, ...]:
        P = self._P
        return (*self._x, P[0], P[4], P[7], P[9], self.innovation_rad, self.nis)

    def update(self, theta_rad: float | None) -> bool:
        if theta_rad is None:
            self.innovation_rad = math.nan
            self.nis = math.nan
            return False
        x0, x1, x2, x3 = self._x
        p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = self._P
        y = theta_rad - x0
        s = p00 + self._R
        nis = y * y / s
        self.innovation_rad = y
        self.nis = nis
        if not nis <= self._gate:
            self.rejected += 1
            return False
        k1, k2, k3 = p01 / s, p02 / s, p03 / s
        self._x = (x0 + p00 / s * y, x1 + k1 * y, x2 + k2 * y, x3 + k3 * y)
        r = self._R / s
        self._P = (p00 * r, p01 * r, p02 * r, p03 * r, p11 - k1 * p01, p12 - k1 * p02,
                   p13 - k1 * p03, p22 - k2 * p02, p23 - k2 * p03, p33 - k3 * p03)
        return True

    def predict(self, volts: float) -> None:
        dt = self.dt_s
        x = self._x
        if self._older is None:
            self._older = (x[0] - dt * x[1], x[1])
        theta_older, omega_older = self._older
        self._older = (x[0], x[1])
        self._x, A = paper_transition(self._p, dt, x, theta_older, (x[1] - omega_older) / dt,
                                      volts)
        a, b = A[2][0], A[2][1]
        c = A[3][3]
        g = A[1][0]
        q = self._q
        p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = self._P
        # A P A^T for A = [[1, dt, 0, 0], [g, 0, 0, 0], [a, b, 0, 0], [0, 0, 0, c]]
        u0, u1 = p00 + dt * p01, p01 + dt * p11
        w0, w1 = a * p00 + b * p01, a * p01 + b * p11
        self._P = (u0 + dt * u1 + q, g * u0, a * u0 + b * u1, c * (p03 + dt * p13),
                   g * g * p00 + q, g * w0, g * c * p03,
                   a * w0 + b * w1 + q, c * (a * p03 + b * p13),
                   c * c * p33 + q)

