"""State estimators for the SMA arm: one small interface, two interchangeable filters.

Both filters estimate the arm's angle, its rate, the wire's stress and temperature from the
effective wire voltage and the measured arm angle (docs/MODEL.md, "The filters"):

- :class:`PaperEKF` (``paper``): the 2004 paper's filter exactly as the paper has it, the
  baseline: state x = (theta_rad, omega_rad_s, sigma_MPa, temp_C), z = theta + v with
  R = sigma_v^2 (by default the quantisation's variance, taken as white noise as the paper
  does).
  Its velocity and stress come from differences of its last two estimates; its temperature
  runs the heat equation open loop (the gain on temperature is exactly zero).
- :class:`CoupledEKF` (``coupled``): the filter on the full plant model, with the hysteresis
  memory carried, in its own coordinates (see the class).

Per sample the caller runs ``predict(volts)`` with the voltage applied over the last sample,
then ``update(theta_rad)`` with the new angle, or ``update(None)`` when there is none (a
predict-only step). A sample whose normalised innovation squared exceeds the gate (or that is
not finite) leaves the estimate unchanged and counts in ``rejected``. :class:`Driver` makes
those calls in the one order the loop, replay, :func:`run_estimator` and the scenario share,
missing samples and the first sample included. Covariance updates are
the cancellation-free form for a measurement that is a sum of states, computed on one
triangle, so P stays exactly symmetric.

The hot path is plain float arithmetic on tuples, several times faster than numpy at this size;
:attr:`Estimator.x` and :attr:`Estimator.P` build numpy arrays only when read (in the logged
coordinates, theta_rad, omega_rad_s, sigma_MPa, temp_C). :func:`simulate_truth` and
:func:`run_estimator` serve offline studies, tests and tools.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from . import hysteresis, model
from .config import Config
from .model import Params, PlantState

#: Pa per MPa: the filters carry stress in MPa so the states have comparable figures.
PA_PER_MPA = 1e6
#: A run of gated samples is a filter behind (not a glitch) only if its first NIS was within
#: this many times the gate.
CATCH_UP_FIRST = 4.0
#: A filter behind widens its covariance by at most this factor a sample.
CATCH_UP_MAX_SCALE = 100.0
#: The coupled filter linearises the transformation over tau +- this many standard deviations
#: of its temperature (the divided-difference filter's sqrt(3)).
_SPREAD = math.sqrt(3.0)
#: ``_new(PlantState, (...))``: a state built without the named tuple's Python ``__new__``
#: (after every update).
_new = tuple.__new__

State = tuple[float, float, float, float]
Matrix4 = tuple[State, State, State, State]
#: The upper triangle of a symmetric 4x4 matrix, row by row: (00 01 02 03 11 12 13 22 23 33).
Triangle = tuple[float, float, float, float, float, float, float, float, float, float]
State6 = tuple[float, float, float, float, float, float]
#: The upper triangle of a symmetric 6x6 matrix, row by row (00 01 02 03 04 05 11 ... 45 55).
Triangle6 = tuple[float, ...]

SNAPSHOT_FIELDS = ("theta_rad", "omega_rad_s", "sigma_MPa", "temp_C", "var_theta_rad2",
                   "var_omega_rad2_s2", "var_sigma_MPa2", "var_temp_C2", "innovation_rad",
                   "nis")
#: Where the estimate's angle, rate and temperature are in a snapshot.
SNAP_THETA, SNAP_OMEGA, SNAP_TEMP = (SNAPSHOT_FIELDS.index(f) for f in
                                     ("theta_rad", "omega_rad_s", "temp_C"))


class Estimator(ABC):
    """A discrete-time state estimator of the arm, sampled every ``dt_s`` seconds.

    Attributes: ``name`` (``paper`` or ``coupled``), ``dt_s``, ``innovation_rad`` and ``nis``
    of the last update (nan before any, after a predict-only step and for a missing angle),
    ``rejected`` (samples gated out so far), ``catch_ups`` (times a filter found behind
    widened its covariance and took the sample instead of gating it).
    """

    name: str

    def __init__(self, dt_s: float, gate_chi2: float) -> None:
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0 (got {dt_s})")
        self.dt_s = float(dt_s)
        self._gate = float(gate_chi2)
        self.innovation_rad = math.nan
        self.nis = math.nan
        self.rejected = 0
        self.catch_ups = 0

    @property
    @abstractmethod
    def x(self) -> np.ndarray:
        """The state estimate (theta_rad, omega_rad_s, sigma_MPa, temp_C), a new array."""

    @property
    @abstractmethod
    def P(self) -> np.ndarray:
        """The 4x4 error covariance in the units of :attr:`x`, a new array."""

    @abstractmethod
    def predict(self, volts: float) -> None:
        """Advance one sample of ``dt_s`` with the effective voltage ``volts`` applied over it."""

    @abstractmethod
    def update(self, theta_rad: float | None) -> bool:
        """Correct with a measured angle (rad); None is a predict-only step.

        Returns True if the sample was used, False if it was missing, not finite or gated out
        (its NIS above the gate); a gated sample leaves the estimate unchanged.
        """

    @abstractmethod
    def snapshot(self) -> tuple[float, ...]:
        """Plain floats for the log, in the order of :data:`SNAPSHOT_FIELDS`."""

    @abstractmethod
    def coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        """The estimate in the filter's own four coordinates and their covariance (what its
        NEES is computed over)."""

    @abstractmethod
    def truth_coordinates(self, truth: PlantState) -> np.ndarray:
        """A true plant state in the coordinates of :meth:`coordinates`."""


def paper_transition(p: Params, dt_s: float, x: State, theta_older_rad: float,
                     accel_rad_s2: float, volts: float) -> tuple[State, Matrix4]:
    """The paper's discretised model f and its Jacobian A (docs/MODEL.md), filter units.

    ``x`` is the estimate x(k-1); ``theta_older_rad`` is x1(k-2) and ``accel_rad_s2`` the
    acceleration (x2(k-1) - x2(k-2)) / dt. The paper takes both as known inputs of the step, so
    A is the Jacobian of f over x(k-1) with them held: A32 = c / (r_p A_w), as the paper has
    it. The torques come from :func:`~sma_hil.model.arm_accel` (stress is the one that gives
    the estimated acceleration) and the heat equation from :func:`~sma_hil.model.temp_rate`.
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
    (:func:`sma_hil.model.offset_contraction`): every branch meets it there, so an error of xi
    does not outlive the transformation it belongs to. The transformation's slope is
    linearised over the temperature's spread (:func:`sma_hil.model.stress_tangent`).

    A correction that would give h0 a negative value stops at zero, and one that is not finite
    is rejected. After each accepted update the carried plant state is rebuilt from y: the
    stress and xi solved on the memory's branch, the memory slid to the corrected effective
    temperature (:func:`sma_hil.hysteresis.slide`; a correction is not a reversal).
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
        self._s = self._rebuild(state, state.theta_rad, state.omega_rad_s, state.temp_C, 0.0)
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

    def _rebuild(self, s: PlantState, theta_rad: float, omega_rad_s: float, temp_C: float,
                 off: float) -> PlantState:
        """The plant state at (theta, omega, T) with xi on the memory's branch of ``s``
        shifted by ``off``, the memory slid to it."""
        p = self._p
        mem = s.memory
        for _ in range(hysteresis.MAX_TURNS + 2):
            sigma, xi, mem = model.solve_stress(p, theta_rad, temp_C, s.xi, mem, off)
            slid = hysteresis.slide(p, mem, temp_C - sigma / p.C_A_Pa_per_C,
                                    temp_C - sigma / p.C_M_Pa_per_C)
            if slid is mem:
                break
            mem = slid
        return _new(PlantState, (theta_rad, omega_rad_s, sigma, temp_C, xi, mem))

    def _stress_tangent(self) -> tuple[float, float, float]:
        """d(sigma)/d(theta, T, xi_offset) in Pa at the estimate (computed once per state)."""
        tangent = self._tangent
        if tangent is None:
            tangent = self._tangent = model.stress_tangent(
                self._p, self._s, self._y[3], _SPREAD * math.sqrt(self._P[11]))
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
        self._s = self._rebuild(self._s, theta, omega, temp, off)
        self._tangent = None
        return True


class Driver:
    """The one sequence of an estimator's calls over a run's samples: the loop, replay,
    :func:`run_estimator` and :mod:`sma_hil.scenario` all step their estimator through it.

    The estimate starts as the prior of sample 0 (:attr:`seq`). Each sample k is two halves,
    which the loop splits around its command: :meth:`correct` with the angle measured at k,
    then :meth:`predict` to k + 1 with the voltage applied from k on. Samples missing before
    k (a gap in the indices: frames lost or rejected) are predict-only steps, ``update(None)``
    then a prediction at the voltage in force (the rig holds its last command; 0 V before
    any), so a first sample after 0 is reached from the initial estimate at 0 V; an angle of
    None is a predict-only step too. A gated sample is the estimator's own verdict:
    :meth:`correct` returns False and the estimate is unchanged.

    ``also`` (optional) is called with the voltage at every prediction, gaps included, to
    step something with the filter (the loop's heat bound). Nothing here allocates: it runs
    on the loop's hot path.
    """

    __slots__ = ("est", "seq", "volts", "_also")

    def __init__(self, est: Estimator, also: Callable[[float], None] | None = None) -> None:
        self.est = est
        #: The sample the estimate is the prior of.
        self.seq = 0
        #: The effective voltage in force (V): the last one predicted with.
        self.volts = 0.0
        self._also = also

    def correct(self, seq: int, theta_rad: float | None) -> bool:
        """Sample ``seq`` (at least :attr:`seq`: samples come in order): predict-only steps
        through the samples missing before it, then the update with its angle ``theta_rad``
        (rad; None: none). Returns the update's verdict: True if the angle was used."""
        est = self.est
        while self.seq < seq:
            est.update(None)
            self.predict(self.volts)
        return est.update(theta_rad)

    def predict(self, volts: float) -> None:
        """The prediction to the next sample with the effective voltage ``volts`` (V) applied
        over this one; it is the voltage in force from now on."""
        self.est.predict(volts)
        also = self._also
        if also is not None:
            also(volts)
        self.volts = volts
        self.seq += 1


def filter_initial_state(cfg: Config) -> PlantState:
    """The filter's initial plant state: the plant's, offset by ``cfg.estimator.x0_error_*``
    (the stress follows from the offset angle and temperature)."""
    p, e = Params.from_config(cfg), cfg.estimator
    s = model.initial_state(p)
    theta = s.theta_rad + e.x0_error_theta_rad
    temp = s.temp_C + e.x0_error_temp_C
    return s._replace(theta_rad=theta, omega_rad_s=s.omega_rad_s + e.x0_error_omega_rad_s,
                      sigma_Pa=model.stress_of(p, theta, temp, s.xi), temp_C=temp)


def count_rad(cfg: Config) -> float:
    """One encoder count in rad."""
    return 2.0 * math.pi / cfg.encoder.counts_per_rev


def make_estimator(cfg: Config, dt_s: float, kind: str | None = None) -> Estimator:
    """The estimator ``kind`` (default ``cfg.estimator.kind``) configured by ``cfg``.

    Its initial state is the plant's initial state plus ``cfg.estimator.x0_error_*``.
    """
    e = cfg.estimator
    kind = e.kind if kind is None else kind
    p = Params.from_config(cfg)
    s = filter_initial_state(cfg)
    quantisation_var = count_rad(cfg) ** 2 / 12.0
    if kind == "paper":
        return PaperEKF(p, dt_s, (s.theta_rad, s.omega_rad_s, s.sigma_Pa / PA_PER_MPA,
                                  s.temp_C), e.paper_p0, e.paper_q, e.sigma_v_rad, e.gate_chi2)
    if kind == "coupled":
        return CoupledEKF(p, dt_s, s, (e.p0_theta_rad2, e.p0_omega_rad2_s2, e.p0_temp_C2,
                                       e.p0_xi, e.p0_h0_W2_per_m4_C2, quantisation_var),
                          (e.q_theta_rad2_per_s, e.q_omega_rad2_per_s3, e.q_temp_C2_per_s,
                           e.q_h0_W2_per_m4_C2_s), e.q_xi, e.sigma_v_rad,
                          e.bias_length_counts * count_rad(cfg), e.gate_chi2,
                          e.catch_up_after)
    raise ValueError(f"unknown estimator kind {kind!r} (known: paper, coupled)")


def quantise_angle(theta_rad: float, counts_per_rev: int) -> float:
    """The angle an encoder of ``counts_per_rev`` reports: the nearest whole count, in rad."""
    step = 2.0 * math.pi / counts_per_rev
    return round(theta_rad / step) * step


class Truth(NamedTuple):
    """A simulated run: per sample k the time, the voltage applied over [t_k, t_k+1), the true
    state in filter units (theta_rad, omega_rad_s, sigma_MPa, temp_C), xi and the measured
    angle (nan where the sample is missing)."""

    t_s: np.ndarray
    volts: np.ndarray
    x: np.ndarray
    xi: np.ndarray
    z_rad: np.ndarray


def simulate_truth(cfg: Config, voltage: Callable[[float], float], duration_s: float,
                   dt_s: float, *, quantise: bool = True, sigma_v_rad: float = 0.0,
                   disturbance: tuple[float, float] | None = None,
                   rng: np.random.Generator | None = None,
                   start: PlantState | None = None) -> Truth:
    """Truth for studies and tests: :func:`sma_hil.model.step` from ``start`` (default the
    plant's initial state), the angle measured like the encoder (``quantise``) plus Gaussian
    noise of ``sigma_v_rad``. ``disturbance`` (q_T in degC^2/s, q_omega in rad^2/s^3) drives
    the plant with white heat and torque disturbances of those spectral densities: the heat as
    a random power over each sample (so the transformation follows it by the memory rule), the
    torque as a random change of the rate. ``rng`` is needed for either noise.
    """
    p = Params.from_config(cfg)
    n = int(round(duration_s / dt_s)) + 1
    s = model.initial_state(p) if start is None else start
    t = np.arange(n) * dt_s
    volts = [voltage(tk) for tk in t.tolist()]
    heat = omega_kick = [0.0] * n
    if disturbance is not None:
        if rng is None:
            raise ValueError("simulate_truth: disturbances need rng")
        q_T, q_omega = disturbance
        heat = (rng.standard_normal(n) * math.sqrt(q_T / dt_s) * p.m_cp_J_per_m_C).tolist()
        omega_kick = (rng.standard_normal(n) * math.sqrt(q_omega * dt_s)).tolist()
    rows = []
    for k in range(n):
        rows.append((s.theta_rad, s.omega_rad_s, s.sigma_Pa / PA_PER_MPA, s.temp_C, s.xi))
        s = model.step(p, s, volts[k], dt_s, heat_W_per_m=heat[k])
        if omega_kick[k]:
            s = s._replace(omega_rad_s=s.omega_rad_s + omega_kick[k])
    table = np.array(rows)
    x = table[:, :4]
    z = x[:, 0].copy()
    if quantise:
        counts = cfg.encoder.counts_per_rev
        z = np.array([quantise_angle(v, counts) for v in z.tolist()])
    if sigma_v_rad > 0:
        if rng is None:
            raise ValueError("simulate_truth: measurement noise needs rng")
        z = z + rng.normal(0.0, sigma_v_rad, n)
    return Truth(t, np.array(volts), x, table[:, 4].copy(), z)


def run_estimator(est: Estimator, volts: np.ndarray, z_rad: np.ndarray) -> np.ndarray:
    """Replay a run offline through :class:`Driver`: one :meth:`Estimator.snapshot` row per
    sample (n x 10).

    The filter's initial state is the estimate at sample 0, which is corrected with z_0; each
    later sample k predicts with volts[k-1] (V) and corrects with z_k (rad; nan: missing, a
    predict-only step).
    """
    n = len(z_rad)
    out = np.empty((n, len(SNAPSHOT_FIELDS)))
    vs, zs = volts.tolist(), z_rad.tolist()
    drive = Driver(est)
    for k in range(n):
        if k:
            drive.predict(vs[k - 1])
        zk = zs[k]
        drive.correct(k, None if zk != zk else zk)
        out[k] = est.snapshot()
    return out
