"""The EKF on the full plant model, with the hysteresis memory carried (docs/MODEL.md, "The
coupled filter"): the estimator the runtime ships with."""

from __future__ import annotations

import math

import numpy as np

from ..plant import hysteresis, model
from ..plant.model import Params, PlantState
from .base import PA_PER_MPA, Estimator, State

#: A run of gated samples is a filter behind (not a glitch) only if its first NIS was within
#: this many times the gate.
CATCH_UP_FIRST = 4.0
#: A filter behind widens its covariance by at most this factor a sample.
CATCH_UP_MAX_SCALE = 100.0
#: The coupled filter linearises the transformation over tau +- this many standard deviations
#: of its temperature (the divided-difference filter's sqrt(3)).
SPREAD = math.sqrt(3.0)
#: The measurement's row: z = theta + b + v.
H = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 1.0])

State6 = tuple[float, float, float, float, float, float]


class CoupledEKF(Estimator):
    """The EKF on the full plant model (docs/MODEL.md), in its own coordinates.

    Its state is y = (theta_rad, omega_rad_s, temp_C, xi_offset, h0_error, bias_rad): the
    angle, its rate, the wire's temperature, the offset of the martensite fraction from the
    branch of the carried hysteresis memory (the model's error in xi; 0 when the model is
    exact), the error of the convection coefficient h0 (W/(m^2 degC), the least-known figure
    of a real rig, a slow random walk) and the encoder's quantisation error. The stress is not
    a coordinate: it follows from the angle, the temperature and xi through the constitutive
    law, as in the plant, so a disturbance of the temperature moves the transformation along
    its branch instead of off it.

    The measurement is z = theta + bias + v. The quantisation error is correlated: constant
    while the arm rests (so repeated readings of one count do not make the filter sure of the
    angle to better than a count), renewed as the arm travels (a first-order Gauss-Markov
    process over the travel, correlation length ``bias_length_rad``); v is white noise of
    ``sigma_v_rad``, which also covers the steps of the count. Process noise: white spectral
    densities on (theta, omega, T, h0_error); the model's error in xi grows with the
    transformation, by a variance ``q_xi`` per unit of xi the prediction transforms (none while
    the wire rests on a flat branch, where xi is certain). The offset, and its variance,
    contract as the branch approaches a major curve's end
    (:func:`sma_hil.plant.model.offset_contraction`): every branch meets it there, so an error of xi
    does not outlive the transformation it belongs to. The transformation's slope is
    linearised over the temperature's spread (:func:`sma_hil.plant.model.stress_tangent`).

    A correction that would give h0 a negative value stops at zero, and one that is not finite
    is rejected. After each accepted update the carried plant state is rebuilt from y: the
    stress and xi solved on the memory's branch, the memory slid to the corrected effective
    temperature (:func:`sma_hil.plant.hysteresis.slide`; a correction is not a reversal).
    :attr:`x` and :attr:`P` are in the logged coordinates (theta, omega, sigma_MPa, temp_C),
    P through the stress's tangent.
    """

    name = "coupled"

    def __init__(self, p: Params, dt_s: float, state: PlantState, p0: State6,
                 q_per_s: State, q_xi: float, sigma_v_rad: float, bias_length_rad: float,
                 gate_chi2: float, catch_up_after: int) -> None:
        super().__init__(dt_s, gate_chi2)
        self._p = p
        self._catch_up_after = int(catch_up_after)
        self._run, self._run_side, self._run_first = 0, False, 0.0
        self._tangent: tuple[float, float, float] | None = None
        self._s = rebuild(p, state, state.theta_rad, state.omega_rad_s, state.temp_C, 0.0)
        #: y = (theta, omega, T, xi_offset, h0_error, bias) and its covariance P (6x6)
        self._y = np.array([self._s.theta_rad, state.omega_rad_s, self._s.temp_C, 0.0, 0.0,
                            0.0])
        self._P = np.diag([float(v) for v in p0])
        q_th, q_om, q_T, q_h = (float(q) * self.dt_s for q in q_per_s)
        #: Q per sample; its xi_offset and bias terms are set at each prediction
        self._Q = np.diag([q_th, q_om, q_T, 0.0, q_h, 0.0])
        self._q_xi = float(q_xi)
        self._R = float(sigma_v_rad) ** 2
        self._bias_var = float(p0[5])
        #: the offset's variance never contracts below its initial one (xi as well known as
        #: at rest at the start; a variance of zero would make P singular)
        self._off_floor = float(p0[3])
        self._bias_per_rad = 1.0 / float(bias_length_rad)
        #: d(T1)/d(h0_error) per kelvin above ambient over one sample, degC m^2 degC / W
        self._dT_dh = -self.dt_s * p.A_c_m2_per_m / p.m_cp_J_per_m_C

    @property
    def plant_state(self) -> PlantState:
        """The carried plant state (SI, with xi and the hysteresis memory)."""
        return self._s

    @property
    def xi_offset(self) -> float:
        """The estimated offset of xi from the memory's branch."""
        return float(self._y[3])

    @property
    def h0_error(self) -> float:
        """The estimated error of the configured convection coefficient h0, W/(m^2 degC)."""
        return float(self._y[4])

    def _behind(self, inn: float, nis: float) -> bool:
        """Count a gated sample into the current run of rejections; True when the run shows a
        filter that is behind rather than a glitch: ``catch_up_after`` consecutive rejections
        on one side, the first of them within :data:`CATCH_UP_FIRST` times the gate (a filter
        drifts out of its gate; a glitch or a jump of the reading lands far outside it)."""
        if not math.isfinite(nis):
            self._run = 0
            return False
        side = inn > 0.0
        if self._run == 0 or side != self._run_side:
            self._run, self._run_side, self._run_first = 0, side, nis
        self._run += 1
        return (0 < self._catch_up_after <= self._run
                and self._run_first <= CATCH_UP_FIRST * self._gate)

    def set_coordinates(self, y: tuple[float, ...]) -> None:
        """Set the estimate to the coordinates ``y`` (theta, omega, T, xi_offset, h0_error,
        bias), the hysteresis memory kept and slid to it; the covariance is unchanged."""
        self._y = np.array(y, dtype=float)
        self._s = rebuild(self._p, self._s, *self._y[:4].tolist())
        self._tangent = None

    def _stress_tangent(self) -> tuple[float, float, float]:
        """d(sigma)/d(theta, T, xi_offset) in Pa at the estimate (computed once per state)."""
        tangent = self._tangent
        if tangent is None:
            tangent = self._tangent = model.stress_tangent(
                self._p, self._s, float(self._y[3]), SPREAD * math.sqrt(self._P[2, 2]))
        return tangent

    def _stress_row(self) -> tuple[float, float, float]:
        """d(sigma_MPa)/d(theta, T, xi_offset) at the estimate."""
        d_th, d_T, d_off = self._stress_tangent()
        return d_th / PA_PER_MPA, d_T / PA_PER_MPA, d_off / PA_PER_MPA

    def _full(self) -> np.ndarray:
        """P, the 6x6 covariance of y, a new array."""
        return self._P.copy()

    def _logged_jacobian(self) -> np.ndarray:
        """d(theta, omega, sigma_MPa, T)/dy (4x6): the stress through its tangent."""
        c_th, c_T, c_off = self._stress_row()
        return np.array([[1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                         [0.0, 1.0, 0.0, 0.0, 0.0, 0.0],
                         [c_th, 0.0, c_T, c_off, 0.0, 0.0],
                         [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])

    @property
    def x(self) -> np.ndarray:
        s = self._s
        return np.array([s.theta_rad, s.omega_rad_s, s.sigma_Pa / PA_PER_MPA, s.temp_C])

    @property
    def P(self) -> np.ndarray:
        J = self._logged_jacobian()
        return J @ self._P @ J.T

    def coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        """The estimate in the filter's own coordinates (theta, omega, T, xi_offset) and their
        covariance (h0's error and the quantisation error marginalised)."""
        return self._y[:4].copy(), self._P[:4, :4].copy()

    def full_state(self) -> tuple[np.ndarray, np.ndarray]:
        """All six coordinates (theta, omega, T, xi_offset, h0_error, bias) and their
        covariance."""
        return self._y.copy(), self._full()

    def truth_coordinates(self, truth: PlantState) -> np.ndarray:
        """A true plant state in :meth:`coordinates`: xi_offset is the true xi's offset from
        this filter's branch at the true effective temperature."""
        b = self._s.memory.branch
        on = hysteresis.branch_value(self._p, b, hysteresis.tau(self._p, b.direction,
                                                                truth.temp_C, truth.sigma_Pa))[0]
        return np.array([truth.theta_rad, truth.omega_rad_s, truth.temp_C, truth.xi - on])

    def snapshot(self) -> tuple[float, ...]:
        s = self._s
        var_theta, var_omega, var_sigma, var_temp = np.diagonal(self.P).tolist()
        return (s.theta_rad, s.omega_rad_s, s.sigma_Pa / PA_PER_MPA, s.temp_C, var_theta,
                var_omega, var_sigma, var_temp, self.innovation_rad, self.nis)

    def predict(self, volts: float) -> None:
        """y = f(y, V), P = F P F^T + Q (docs/MODEL.md, "The coupled filter": the algebra)."""
        p, dt = self._p, self.dt_s
        theta, omega, temp, off, dh, bias = self._y.tolist()
        before = self._s
        rise = temp - p.T_inf_C
        # the plant's step, xi shifted by the offset and the heat corrected by h0's error
        s, J = model.step_with_jacobian(p, before, volts, dt, off, self._stress_tangent(),
                                        -dh * p.A_c_m2_per_m * rise)
        # the offset contracts toward the branch's target (scheduled, like phi below)
        c = model.offset_contraction(p, before, s) if off else 1.0
        if c != 1.0:
            sigma, xi1, mem = model.solve_stress(p, s.theta_rad, s.temp_C, s.xi, s.memory,
                                                 c * off)
            s = PlantState(s.theta_rad, s.omega_rad_s, sigma, s.temp_C, xi1, mem)
        self._s = s
        self._tangent = None
        # the quantisation error's correlation over the travel, at the sample's mean rate
        phi = math.exp(-abs(omega + s.omega_rad_s) * 0.5 * dt * self._bias_per_rad)
        self._y = np.array([s.theta_rad, s.omega_rad_s, s.temp_C, c * off, dh, phi * bias])
        # F = (the plant's J; 1 for h0's error; phi for the bias) with T's own term of the
        # heat correction, the offset's contraction c, then the correction's shear T += g dh
        F = np.eye(6)
        F[:4, :4] = J
        F[2, 2] += self._dT_dh * dh
        F[3, 3] = c
        F[5, 5] = phi
        shear = np.eye(6)
        shear[2, 4] = self._dT_dh * rise
        F = F @ shear
        Q = self._Q.copy()
        Q[3, 3] = self._q_xi * abs(s.xi - before.xi)
        Q[5, 5] = (1.0 - phi * phi) * self._bias_var
        P = F @ self._P @ F.T + Q
        P = 0.5 * (P + P.T)
        if c != 1.0 and P[3, 3] < self._off_floor:
            P[3, 3] = self._off_floor
        self._P = P

    def update(self, theta_rad: float | None) -> bool:
        """S = H P H^T + R, K = P H^T / S, y += K (z - H y), P -= K S K^T, with the gate, the
        catch-up widening, the h0 clamp and the non-finite rejection (docs/MODEL.md, "The
        coupled filter": the algebra)."""
        if theta_rad is None:
            self.innovation_rad = math.nan
            self.nis = math.nan
            return False
        P = self._P
        inn = theta_rad - float(H @ self._y)
        S = float(H @ P @ H) + self._R
        nis = inn * inn / S
        self.innovation_rad = inn
        self.nis = nis
        if not nis <= self._gate:
            if not self._behind(inn, nis):
                self.rejected += 1
                return False
            # behind, not glitched: widen P (at most CATCH_UP_MAX_SCALE) until the innovation
            # is one sigma, then correct with the sample
            k = min((inn * inn - self._R) / (S - self._R), CATCH_UP_MAX_SCALE)
            P = k * P
            S = float(H @ P @ H) + self._R
            self.catch_ups += 1
        PHt = P @ H
        K = PHt / S
        y = self._y + K * inn
        y[4] = max(y[4], -self._p.h0_W_per_m2_C)
        P = P - np.outer(PHt, K)  # P - K S K^T (K S = P H^T)
        P = 0.5 * (P + P.T)
        if not (np.isfinite(y).all() and np.isfinite(P).all()):
            self.rejected += 1
            return False
        self._run = 0
        self._y, self._P = y, P
        theta, omega, temp, off = y[:4].tolist()
        self._s = rebuild(self._p, self._s, theta, omega, temp, off)
        self._tangent = None
        return True


def rebuild(p: Params, s: PlantState, theta_rad: float, omega_rad_s: float, temp_C: float,
             off: float) -> PlantState:
    """The plant state at (theta, omega, T) with xi on the memory's branch of ``s``
    shifted by ``off`` (the coupled filter's coordinates), the memory slid to it."""
    mem = s.memory
    for _ in range(hysteresis.MAX_TURNS + 2):
        sigma, xi, mem = model.solve_stress(p, theta_rad, temp_C, s.xi, mem, off)
        slid = hysteresis.slide(p, mem, temp_C - sigma / p.C_A_Pa_per_C,
                                temp_C - sigma / p.C_M_Pa_per_C)
        if slid is mem:
            break
        mem = slid
    return PlantState(theta_rad, omega_rad_s, sigma, temp_C, xi, mem)
