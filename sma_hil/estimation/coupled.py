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
#: ``_new(PlantState, (...))``: a state built without the named tuple's Python ``__new__``
#: (after every update).
_new = tuple.__new__

State6 = tuple[float, float, float, float, float, float]
#: The upper triangle of a symmetric 6x6 matrix, row by row (00 01 02 03 04 05 11 ... 45 55).
Triangle6 = tuple[float, ...]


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
        self._y: State6 = (self._s.theta_rad, state.omega_rad_s, self._s.temp_C, 0.0, 0.0,
                           0.0)
        a, b, c, d, e, f = (float(v) for v in p0)
        z = 0.0
        self._P: Triangle6 = (a, z, z, z, z, z, b, z, z, z, z, c, z, z, z, d, z, z, e, z, f)
        q_th, q_om, q_T, q_h = (float(q) * self.dt_s for q in q_per_s)
        self._q = (q_th, q_om, q_T, q_h)
        self._q_xi = float(q_xi)
        self._R = float(sigma_v_rad) ** 2
        self._bias_var = f
        #: the offset's variance never contracts below its initial one (xi as well known as
        #: at rest at the start; a variance of zero would make P singular)
        self._off_floor = d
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
        return self._y[3]

    @property
    def h0_error(self) -> float:
        """The estimated error of the configured convection coefficient h0, W/(m^2 degC)."""
        return self._y[4]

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
        self._y = tuple(float(v) for v in y)  # type: ignore[assignment]
        self._s = rebuild(self._p, self._s, *self._y[:4])
        self._tangent = None

    def _stress_tangent(self) -> tuple[float, float, float]:
        """d(sigma)/d(theta, T, xi_offset) in Pa at the estimate (computed once per state)."""
        tangent = self._tangent
        if tangent is None:
            tangent = self._tangent = model.stress_tangent(
                self._p, self._s, self._y[3], SPREAD * math.sqrt(self._P[11]))
        return tangent

    def _stress_row(self) -> tuple[float, float, float]:
        """d(sigma_MPa)/d(theta, T, xi_offset) at the estimate."""
        d_th, d_T, d_off = self._stress_tangent()
        return d_th / PA_PER_MPA, d_T / PA_PER_MPA, d_off / PA_PER_MPA

    def _full(self) -> np.ndarray:
        a = self._P
        index = ((0, 1, 2, 3, 4, 5), (1, 6, 7, 8, 9, 10), (2, 7, 11, 12, 13, 14),
                 (3, 8, 12, 15, 16, 17), (4, 9, 13, 16, 18, 19), (5, 10, 14, 17, 19, 20))
        return np.array([[a[k] for k in row] for row in index])

    @property
    def x(self) -> np.ndarray:
        s = self._s
        return np.array([s.theta_rad, s.omega_rad_s, s.sigma_Pa / PA_PER_MPA, s.temp_C])

    @property
    def P(self) -> np.ndarray:
        c_th, c_T, c_off = self._stress_row()
        J = np.zeros((4, 6))
        J[0, 0] = J[1, 1] = J[3, 2] = 1.0
        J[2, 0], J[2, 2], J[2, 3] = c_th, c_T, c_off
        return J @ self._full() @ J.T

    def coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        """The estimate in the filter's own coordinates (theta, omega, T, xi_offset) and their
        covariance (h0's error and the quantisation error marginalised)."""
        return np.array(self._y[:4]), self._full()[:4, :4]

    def full_state(self) -> tuple[np.ndarray, np.ndarray]:
        """All six coordinates (theta, omega, T, xi_offset, h0_error, bias) and their
        covariance."""
        return np.array(self._y), self._full()

    def truth_coordinates(self, truth: PlantState) -> np.ndarray:
        """A true plant state in :meth:`coordinates`: xi_offset is the true xi's offset from
        this filter's branch at the true effective temperature."""
        b = self._s.memory.branch
        on = hysteresis.branch_value(self._p, b, hysteresis.tau(self._p, b.direction,
                                                                truth.temp_C, truth.sigma_Pa))[0]
        return np.array([truth.theta_rad, truth.omega_rad_s, truth.temp_C, truth.xi - on])

    def snapshot(self) -> tuple[float, ...]:
        s, P = self._s, self._P
        c0, c2, c3 = self._stress_row()
        var_sigma = (c0 * (c0 * P[0] + 2.0 * (c2 * P[2] + c3 * P[3]))
                     + c2 * (c2 * P[11] + 2.0 * c3 * P[12]) + c3 * c3 * P[15])
        return (s.theta_rad, s.omega_rad_s, s.sigma_Pa / PA_PER_MPA, s.temp_C, P[0], P[6],
                var_sigma, P[11], self.innovation_rad, self.nis)

    def predict(self, volts: float) -> None:
        p = self._p
        theta, omega, temp, off, dh, bias = self._y
        xi = self._s.xi
        rise = temp - p.T_inf_C
        s, F = model.step_with_jacobian(p, self._s, volts, self.dt_s, off,
                                        self._stress_tangent(), -dh * p.A_c_m2_per_m * rise)
        # the offset contracts toward the branch's target (scheduled, like phi below)
        c = model.offset_contraction(p, self._s, s) if off else 1.0
        if c != 1.0:
            sigma, xi1, mem = model.solve_stress(p, s.theta_rad, s.temp_C, s.xi, s.memory,
                                                 c * off)
            s = PlantState(s.theta_rad, s.omega_rad_s, sigma, s.temp_C, xi1, mem)
        self._s = s
        self._tangent = None
        phi = math.exp(-abs(omega + s.omega_rad_s) * 0.5 * self.dt_s * self._bias_per_rad)
        self._y = (s.theta_rad, s.omega_rad_s, s.temp_C, c * off, dh, phi * bias)
        (p00, p01, p02, p03, p04, p05, p11, p12, p13, p14, p15, p22, p23, p24, p25, p33, p34,
         p35, p44, p45, p55) = self._P
        # the heat correction first: T += g dh (a shear of the T row and column)
        g = self._dT_dh * rise
        p02, p12, p23, p25 = p02 + g * p04, p12 + g * p14, p23 + g * p34, p25 + g * p45
        p22, p24 = p22 + g * (2.0 * p24 + g * p44), p24 + g * p44
        # F's temperature row is diagonal and its offset row the identity's (the heat balance
        # does not see the mechanics; the offset holds over the sample, then contracts by c):
        # only the terms that are not zero are written out (the same floats as the full sums)
        (f00, f01, f02, f03), (f10, f11, f12, f13), (_, _, f22, _), _ = F
        f22 += self._dT_dh * dh
        # M = F P on the dynamic block (theta, omega, T, xi_offset), then M F^T
        m00 = f00 * p00 + f01 * p01 + f02 * p02 + f03 * p03
        m01 = f00 * p01 + f01 * p11 + f02 * p12 + f03 * p13
        m02 = f00 * p02 + f01 * p12 + f02 * p22 + f03 * p23
        m03 = f00 * p03 + f01 * p13 + f02 * p23 + f03 * p33
        m10 = f10 * p00 + f11 * p01 + f12 * p02 + f13 * p03
        m11 = f10 * p01 + f11 * p11 + f12 * p12 + f13 * p13
        m12 = f10 * p02 + f11 * p12 + f12 * p22 + f13 * p23
        m13 = f10 * p03 + f11 * p13 + f12 * p23 + f13 * p33
        m22, m23, m33 = f22 * p22, f22 * p23, c * p33
        q_th, q_om, q_T, q_h = self._q
        v33 = m33 * c + self._q_xi * abs(s.xi - xi)
        if c != 1.0 and v33 < self._off_floor:
            v33 = self._off_floor
        self._P = (m00 * f00 + m01 * f01 + m02 * f02 + m03 * f03 + q_th,
                   m00 * f10 + m01 * f11 + m02 * f12 + m03 * f13,
                   m02 * f22,
                   m03 * c,
                   f00 * p04 + f01 * p14 + f02 * p24 + f03 * p34,
                   phi * (f00 * p05 + f01 * p15 + f02 * p25 + f03 * p35),
                   m10 * f10 + m11 * f11 + m12 * f12 + m13 * f13 + q_om,
                   m12 * f22,
                   m13 * c,
                   f10 * p04 + f11 * p14 + f12 * p24 + f13 * p34,
                   phi * (f10 * p05 + f11 * p15 + f12 * p25 + f13 * p35),
                   m22 * f22 + q_T,
                   m23 * c,
                   f22 * p24,
                   phi * (f22 * p25),
                   v33,
                   c * p34,
                   phi * (c * p35),
                   p44 + q_h, phi * p45,
                   phi * phi * p55 + (1.0 - phi * phi) * self._bias_var)

    def update(self, theta_rad: float | None) -> bool:
        if theta_rad is None:
            self.innovation_rad = math.nan
            self.nis = math.nan
            return False
        y0, y1, y2, y3, y4, y5 = self._y
        (p00, p01, p02, p03, p04, p05, p11, p12, p13, p14, p15, p22, p23, p24, p25, p33, p34,
         p35, p44, p45, p55) = self._P
        inn = theta_rad - y0 - y5
        v0, v1, v2 = p00 + p05, p01 + p15, p02 + p25
        v3, v4, v5 = p03 + p35, p04 + p45, p05 + p55
        s = v0 + v5 + self._R
        nis = inn * inn / s
        self.innovation_rad = inn
        self.nis = nis
        if not nis <= self._gate:
            if not self._behind(inn, nis):
                self.rejected += 1
                return False
            # behind, not glitched: widen P (at most CATCH_UP_MAX_SCALE) until the innovation
            # is one sigma, then correct with the sample
            k = min((inn * inn - self._R) / (s - self._R), CATCH_UP_MAX_SCALE)
            (p00, p01, p02, p03, p04, p05, p11, p12, p13, p14, p15, p22, p23, p24, p25, p33,
             p34, p35, p44, p45, p55) = [v * k for v in self._P]
            v0, v1, v2, v3, v4, v5 = v0 * k, v1 * k, v2 * k, v3 * k, v4 * k, v5 * k
            s = v0 + v5 + self._R
            self.catch_ups += 1
        g = inn / s
        y = (y0 + v0 * g, y1 + v1 * g, y2 + v2 * g, y3 + v3 * g,
             max(y4 + v4 * g, -self._p.h0_W_per_m2_C), y5 + v5 * g)
        r = 1.0 / s
        w0, w1, w2, w3, w4, w5 = v0 * r, v1 * r, v2 * r, v3 * r, v4 * r, v5 * r
        P = (p00 - v0 * w0, p01 - v0 * w1, p02 - v0 * w2, p03 - v0 * w3, p04 - v0 * w4,
             p05 - v0 * w5, p11 - v1 * w1, p12 - v1 * w2, p13 - v1 * w3, p14 - v1 * w4,
             p15 - v1 * w5, p22 - v2 * w2, p23 - v2 * w3, p24 - v2 * w4, p25 - v2 * w5,
             p33 - v3 * w3, p34 - v3 * w4, p35 - v3 * w5, p44 - v4 * w4, p45 - v4 * w5,
             p55 - v5 * w5)
        if not math.isfinite(sum(y) + sum(P)):
            self.rejected += 1
            return False
        self._run = 0
        self._y, self._P = y, P
        theta, omega, temp, off = y[:4]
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
    return _new(PlantState, (theta_rad, omega_rad_s, sigma, temp_C, xi, mem))
