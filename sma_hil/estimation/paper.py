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
from .base import PA_PER_MPA, Estimator, State, joseph

#: The measurement's row: z = theta + v.
H = np.array([1.0, 0.0, 0.0, 0.0])


def paper_transition(p: Params, dt_s: float, x: State, theta_older_rad: float,
                     accel_rad_s2: float, volts: float) -> tuple[State, np.ndarray]:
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
    A = np.array([[1.0, dt_s, 0.0, 0.0],
                  [1.0 / dt_s, 0.0, 0.0, 0.0],
                  [d_theta * scale, d_omega * scale, 0.0, 0.0],
                  [0.0, 0.0, 0.0, 1.0 + dt_s * model.temp_rate_dT(p, temp)]])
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
        self._x = np.array(x0, dtype=float)
        self._P = float(p0) * np.eye(4)
        self._R = float(sigma_v_rad) ** 2
        self._Q = float(q) * np.eye(4)
        self._older: tuple[float, float] | None = None

    @property
    def x(self) -> np.ndarray:
        return self._x.copy()

    @property
    def P(self) -> np.ndarray:
        return self._P.copy()

    def coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        return self.x, self.P

    def truth_coordinates(self, truth: PlantState) -> np.ndarray:
        return np.array([truth.theta_rad, truth.omega_rad_s, truth.sigma_Pa / PA_PER_MPA,
                         truth.temp_C])

    def snapshot(self) -> tuple[float, ...]:
        return (*self._x.tolist(), *np.diagonal(self._P).tolist(), self.innovation_rad,
                self.nis)

    def update(self, theta_rad: float | None) -> bool:
        """S = H P H^T + R, K = P H^T / S, x += K (z - H x) and P in the Joseph form
        (docs/MODEL.md, "The paper's filter")."""
        if theta_rad is None:
            self.innovation_rad = math.nan
            self.nis = math.nan
            return False
        P = self._P
        inn = theta_rad - float(H @ self._x)
        S = float(H @ P @ H) + self._R
        nis = inn * inn / S
        self.innovation_rad = inn
        self.nis = nis
        if not nis <= self._gate:
            self.rejected += 1
            return False
        K = P @ H / S
        self._x = self._x + K * inn
        self._P = joseph(P, K, H, self._R)
        return True

    def predict(self, volts: float) -> None:
        """x = f(x, V) and P = A P A^T + Q (docs/MODEL.md, "The paper's filter")."""
        dt = self.dt_s
        theta, omega, sigma, temp = self._x.tolist()
        if self._older is None:
            self._older = (theta - dt * omega, omega)
        theta_older, omega_older = self._older
        self._older = (theta, omega)
        x1, A = paper_transition(self._p, dt, (theta, omega, sigma, temp), theta_older,
                                 (omega - omega_older) / dt, volts)
        self._x = np.array(x1)
        P = A @ self._P @ A.T + self._Q
        self._P = 0.5 * (P + P.T)
