"""State estimators for the SMA arm: one small interface, two interchangeable filters.

Both filters estimate x = (theta_rad, omega_rad_s, sigma_MPa, temp_C) from the effective wire
voltage and the measured arm angle z = theta + v (H = [1, 0, 0, 0], R = sigma_v^2):

- :class:`PaperEKF` (``paper``): the 2004 paper's filter exactly as spec/model.md section 4, the
  baseline. Its velocity and stress come from differences of its last two estimates; its
  temperature runs the heat equation open loop (the gain on temperature is exactly zero).
- :class:`CoupledEKF` (``coupled``): the filter on the full plant model of section 5. It predicts
  with :func:`sma_hil.model.step_with_jacobian` (the emulator's own model and its exact
  Jacobian) and carries the hysteresis memory in a :class:`~sma_hil.model.PlantState`.

Per sample the caller runs ``predict(volts)`` with the voltage applied over the last sample,
then ``update(theta_rad)`` with the new angle, or ``update(None)`` when there is none (a
predict-only step). A sample whose normalised innovation squared exceeds the gate (or that is
not finite) leaves x and P unchanged and counts in ``rejected``. The covariance update is the
cancellation-free form for H = e0 (the measured row scaled by R/S, the rest the Schur
complement), computed on one triangle, so P stays exactly symmetric and positive definite.
Where a correction would take the coupled filter's xi beyond 0 or 1, its x and P are projected
onto the bound.

The hot path is plain float arithmetic on tuples, several times faster than numpy for a 4x4
filter; :attr:`Estimator.x` and :attr:`Estimator.P` build numpy arrays only when read.
:func:`simulate_truth` and :func:`run_estimator` serve offline studies, tests and tools.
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

#: Pa per MPa: the filter carries stress in MPa so its four states have comparable figures.
PA_PER_MPA = 1e6
#: Variance left in xi when the coupled filter projects its estimate onto xi = 0 or 1.
XI_BOUND_VAR = 1e-12

State = tuple[float, float, float, float]
Matrix4 = tuple[State, State, State, State]
#: The upper triangle of a symmetric 4x4 matrix, row by row: (00 01 02 03 11 12 13 22 23 33).
Triangle = tuple[float, float, float, float, float, float, float, float, float, float]

SNAPSHOT_FIELDS = ("theta_rad", "omega_rad_s", "sigma_MPa", "temp_C", "var_theta_rad2",
                   "var_omega_rad2_s2", "var_sigma_MPa2", "var_temp_C2", "innovation_rad",
                   "nis")


def _diagonal(d: State) -> Triangle:
    return (d[0], 0.0, 0.0, 0.0, d[1], 0.0, 0.0, d[2], 0.0, d[3])


class Estimator(ABC):
    """A discrete-time state estimator of the arm, sampled every ``dt_s`` seconds.

    Attributes: ``name`` (``paper`` or ``coupled``), ``dt_s``, ``innovation_rad`` and ``nis``
    of the last update (nan before any, after a predict-only step and for a missing angle),
    ``rejected`` (samples gated out so far).
    """

    name: str

    def __init__(self, dt_s: float, x0: State, p0_diag: State, sigma_v_rad: float,
                 gate_chi2: float) -> None:
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0 (got {dt_s})")
        self.dt_s = float(dt_s)
        self._x: State = tuple(float(v) for v in x0)  # type: ignore[assignment]
        self._P: Triangle = _diagonal(p0_diag)
        self._R = float(sigma_v_rad) ** 2
        self._gate = float(gate_chi2)
        self.innovation_rad = math.nan
        self.nis = math.nan
        self.rejected = 0

    @property
    def x(self) -> np.ndarray:
        """The state estimate (theta_rad, omega_rad_s, sigma_MPa, temp_C), a new array."""
        return np.array(self._x)

    @property
    def P(self) -> np.ndarray:
        """The 4x4 error covariance in the units of :attr:`x`, a new array."""
        a, b, c, d, e, f, g, h, i, j = self._P
        return np.array([[a, b, c, d], [b, e, f, g], [c, f, h, i], [d, g, i, j]])

    @abstractmethod
    def predict(self, volts: float) -> None:
        """Advance one sample of ``dt_s`` with the effective voltage ``volts`` applied over it."""

    def update(self, theta_rad: float | None) -> bool:
        """Correct with a measured angle (rad); None is a predict-only step.

        Returns True if the sample was used, False if it was missing, not finite or gated out
        (its NIS above the gate); a gated sample leaves x and P unchanged.
        """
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

    def snapshot(self) -> tuple[float, ...]:
        """Plain floats for the log, in the order of :data:`SNAPSHOT_FIELDS`."""
        P = self._P
        return (*self._x, P[0], P[4], P[7], P[9], self.innovation_rad, self.nis)


def paper_transition(p: Params, dt_s: float, x: State, theta_older_rad: float,
                     accel_rad_s2: float, volts: float) -> tuple[State, Matrix4]:
    """The paper's discretised model f and its Jacobian A (spec section 4), filter units.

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
    """The paper's EKF (spec section 4): P0 = p0 I, Q = q I per sample, R = sigma_v^2.

    It remembers the estimate before the last (angle and velocity) for its velocity and
    acceleration differences. The paper leaves that estimate undefined at the first step; there
    it is the current estimate moved back one sample at its own velocity (x1 - dt x2, x2), so
    the first step predicts the estimate's own velocity and zero acceleration.
    """

    name = "paper"

    def __init__(self, p: Params, dt_s: float, x0: State, p0: float, q: float,
                 sigma_v_rad: float, gate_chi2: float) -> None:
        super().__init__(dt_s, x0, (p0, p0, p0, p0), sigma_v_rad, gate_chi2)
        self._p = p
        self._q = float(q)
        self._older: tuple[float, float] | None = None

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


def consistent_state(p: Params, memory: PlantState, theta_rad: float, omega_rad_s: float,
                     sigma_Pa: float, temp_C: float) -> PlantState:
    """A plant state at (theta, omega, sigma, T) with the hysteresis memory of ``memory``.

    xi follows from sigma through the constitutive law (:func:`~sma_hil.model.xi_from_stress`),
    clamped to [0, 1]; where it clamps, sigma is moved onto the law at the clamped xi, so the
    state is always one the plant can be in.
    """
    xi = model.xi_from_stress(p, theta_rad, temp_C, sigma_Pa)[0]
    if not 0.0 <= xi <= 1.0:
        xi = 1.0 if xi > 1.0 else 0.0
        sigma_Pa = model.stress_of(p, theta_rad, temp_C, xi)
    return PlantState(theta_rad, omega_rad_s, sigma_Pa, temp_C, xi, memory.memory)


def coupled_transition(p: Params, dt_s: float, s: PlantState,
                       volts: float) -> tuple[PlantState, Matrix4]:
    """One sample of the plant model and its Jacobian in the filter's units (stress in MPa)."""
    s1, J = model.step_with_jacobian(p, s, volts, dt_s)
    (f00, f01, f02, f03), (f10, f11, f12, f13), (f20, f21, f22, f23), (f30, f31, f32, f33) = J
    m, u = PA_PER_MPA, 1.0 / PA_PER_MPA
    return s1, ((f00, f01, f02 * m, f03), (f10, f11, f12 * m, f13),
                (f20 * u, f21 * u, f22, f23 * u), (f30, f31, f32 * m, f33))


class CoupledEKF(Estimator):
    """The EKF on the full plant model (spec section 5), with the hysteresis memory carried.

    P0 is diagonal; Q per sample is diag(q) dt from the spectral densities q. After every
    accepted update the carried plant state is rebuilt from the corrected x by
    :func:`consistent_state` (xi from sigma, memory kept); if xi clamps, the stress estimate
    moves onto the constitutive law and P is left as the update made it.
    """

    name = "coupled"

    def __init__(self, p: Params, dt_s: float, state: PlantState, p0_diag: State,
                 q_per_s: State, sigma_v_rad: float, gate_chi2: float) -> None:
        s = consistent_state(p, state, state.theta_rad, state.omega_rad_s, state.sigma_Pa,
                             state.temp_C)
        super().__init__(dt_s, (s.theta_rad, s.omega_rad_s, s.sigma_Pa / PA_PER_MPA,
                                s.temp_C), p0_diag, sigma_v_rad, gate_chi2)
        self._p = p
        self._s = s
        self._q = tuple(float(q) * self.dt_s for q in q_per_s)

    @property
    def plant_state(self) -> PlantState:
        """The carried plant state (SI, with xi and the hysteresis memory)."""
        return self._s

    def predict(self, volts: float) -> None:
        s, F = coupled_transition(self._p, self.dt_s, self._s, volts)
        self._s = s
        self._x = (s.theta_rad, s.omega_rad_s, s.sigma_Pa / PA_PER_MPA, s.temp_C)
        (f00, f01, f02, f03), (f10, f11, f12, f13), (f20, f21, f22, f23), \
            (f30, f31, f32, f33) = F
        p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = self._P
        # M = F P, then the upper triangle of M F^T
        m00 = f00 * p00 + f01 * p01 + f02 * p02 + f03 * p03
        m01 = f00 * p01 + f01 * p11 + f02 * p12 + f03 * p13
        m02 = f00 * p02 + f01 * p12 + f02 * p22 + f03 * p23
        m03 = f00 * p03 + f01 * p13 + f02 * p23 + f03 * p33
        m10 = f10 * p00 + f11 * p01 + f12 * p02 + f13 * p03
        m11 = f10 * p01 + f11 * p11 + f12 * p12 + f13 * p13
        m12 = f10 * p02 + f11 * p12 + f12 * p22 + f13 * p23
        m13 = f10 * p03 + f11 * p13 + f12 * p23 + f13 * p33
        m20 = f20 * p00 + f21 * p01 + f22 * p02 + f23 * p03
        m21 = f20 * p01 + f21 * p11 + f22 * p12 + f23 * p13
        m22 = f20 * p02 + f21 * p12 + f22 * p22 + f23 * p23
        m23 = f20 * p03 + f21 * p13 + f22 * p23 + f23 * p33
        m30 = f30 * p00 + f31 * p01 + f32 * p02 + f33 * p03
        m31 = f30 * p01 + f31 * p11 + f32 * p12 + f33 * p13
        m32 = f30 * p02 + f31 * p12 + f32 * p22 + f33 * p23
        m33 = f30 * p03 + f31 * p13 + f32 * p23 + f33 * p33
        q0, q1, q2, q3 = self._q
        self._P = (m00 * f00 + m01 * f01 + m02 * f02 + m03 * f03 + q0,
                   m00 * f10 + m01 * f11 + m02 * f12 + m03 * f13,
                   m00 * f20 + m01 * f21 + m02 * f22 + m03 * f23,
                   m00 * f30 + m01 * f31 + m02 * f32 + m03 * f33,
                   m10 * f10 + m11 * f11 + m12 * f12 + m13 * f13 + q1,
                   m10 * f20 + m11 * f21 + m12 * f22 + m13 * f23,
                   m10 * f30 + m11 * f31 + m12 * f32 + m13 * f33,
                   m20 * f20 + m21 * f21 + m22 * f22 + m23 * f23 + q2,
                   m20 * f30 + m21 * f31 + m22 * f32 + m23 * f33,
                   m30 * f30 + m31 * f31 + m32 * f32 + m33 * f33 + q3)

    def update(self, theta_rad: float | None) -> bool:
        if not Estimator.update(self, theta_rad):
            return False
        theta, omega, sigma_MPa, temp = self._x
        xi, d_theta, d_temp, d_sigma = model.xi_from_stress(self._p, theta, temp,
                                                            sigma_MPa * PA_PER_MPA)
        if not 0.0 <= xi <= 1.0:
            self._hold_bound(1.0 if xi > 1.0 else 0.0, xi,
                             (d_theta, 0.0, d_sigma * PA_PER_MPA, d_temp))
            theta, omega, sigma_MPa, temp = self._x
        s = consistent_state(self._p, self._s, theta, omega, sigma_MPa * PA_PER_MPA, temp)
        p = self._p
        mem = hysteresis.slide(p, s.memory, temp - s.sigma_Pa / p.C_A_Pa_per_C,
                               temp - s.sigma_Pa / p.C_M_Pa_per_C)
        self._s = s if mem is s.memory else s._replace(memory=mem)
        self._x = (theta, omega, s.sigma_Pa / PA_PER_MPA, temp)
        return True

    def _hold_bound(self, bound: float, xi: float, c: State) -> None:
        """Project x and P onto xi = ``bound`` (the corrected xi lies beyond it).

        A pseudo-measurement of xi (row ``c``: its partials over x) with the tiny variance
        :data:`XI_BOUND_VAR`: the estimate moves along its correlations, not just in stress,
        and P loses the variance the bound rules out while staying positive definite.
        """
        c0, _, c2, c3 = c
        p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = self._P
        v0 = p00 * c0 + p02 * c2 + p03 * c3
        v1 = p01 * c0 + p12 * c2 + p13 * c3
        v2 = p02 * c0 + p22 * c2 + p23 * c3
        v3 = p03 * c0 + p23 * c2 + p33 * c3
        denom = c0 * v0 + c2 * v2 + c3 * v3 + XI_BOUND_VAR
        g = (bound - xi) / denom
        x0, x1, x2, x3 = self._x
        self._x = (x0 + v0 * g, x1 + v1 * g, x2 + v2 * g, x3 + v3 * g)
        self._P = (p00 - v0 * v0 / denom, p01 - v0 * v1 / denom, p02 - v0 * v2 / denom,
                   p03 - v0 * v3 / denom, p11 - v1 * v1 / denom, p12 - v1 * v2 / denom,
                   p13 - v1 * v3 / denom, p22 - v2 * v2 / denom, p23 - v2 * v3 / denom,
                   p33 - v3 * v3 / denom)


def filter_initial_state(cfg: Config) -> PlantState:
    """The filter's initial plant state: the plant's, offset by ``cfg.estimator.x0_error_*``."""
    p, e = Params.from_config(cfg), cfg.estimator
    s = model.initial_state(p)
    return s._replace(theta_rad=s.theta_rad + e.x0_error_theta_rad,
                      omega_rad_s=s.omega_rad_s + e.x0_error_omega_rad_s,
                      sigma_Pa=s.sigma_Pa + e.x0_error_sigma_MPa * PA_PER_MPA,
                      temp_C=s.temp_C + e.x0_error_temp_C)


def make_estimator(cfg: Config, dt_s: float, kind: str | None = None) -> Estimator:
    """The estimator ``kind`` (default ``cfg.estimator.kind``) configured by ``cfg``.

    Its initial state is the plant's initial state plus ``cfg.estimator.x0_error_*``.
    """
    e = cfg.estimator
    kind = e.kind if kind is None else kind
    p = Params.from_config(cfg)
    s = filter_initial_state(cfg)
    if kind == "paper":
        return PaperEKF(p, dt_s, (s.theta_rad, s.omega_rad_s, s.sigma_Pa / PA_PER_MPA,
                                  s.temp_C), e.paper_p0, e.paper_q, e.sigma_v_rad, e.gate_chi2)
    if kind == "coupled":
        return CoupledEKF(p, dt_s, s, (e.p0_theta_rad2, e.p0_omega_rad2_s2, e.p0_sigma_MPa2,
                                       e.p0_temp_C2),
                          (e.q_theta_rad2_per_s, e.q_omega_rad2_per_s3, e.q_sigma_MPa2_per_s,
                           e.q_temp_C2_per_s), e.sigma_v_rad, e.gate_chi2)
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
                   q_per_s: State | None = None, rng: np.random.Generator | None = None,
                   start: PlantState | None = None) -> Truth:
    """Truth for studies and tests: :func:`sma_hil.model.step` from ``start`` (default the
    plant's initial state), the angle measured like the encoder (``quantise``) plus Gaussian
    noise of ``sigma_v_rad``. With ``q_per_s`` (the coupled filter's spectral densities, filter
    units) white process noise of covariance diag(q) dt is added after every step, and the
    state made consistent again by :func:`consistent_state`: the coupled filter's own noise
    model. ``rng`` is needed for either noise.
    """
    p = Params.from_config(cfg)
    n = int(round(duration_s / dt_s)) + 1
    s = model.initial_state(p) if start is None else start
    t = np.arange(n) * dt_s
    volts = [voltage(tk) for tk in t.tolist()]
    noise = None
    if q_per_s is not None:
        if rng is None:
            raise ValueError("simulate_truth: process noise needs rng")
        scale = np.sqrt(np.asarray(q_per_s) * dt_s) * (1.0, 1.0, PA_PER_MPA, 1.0)
        noise = (rng.standard_normal((n, 4)) * scale).tolist()
    rows = []
    for k in range(n):
        rows.append((s.theta_rad, s.omega_rad_s, s.sigma_Pa / PA_PER_MPA, s.temp_C, s.xi))
        s = model.step(p, s, volts[k], dt_s)
        if noise is not None:
            w = noise[k]
            s = consistent_state(p, s, s.theta_rad + w[0], s.omega_rad_s + w[1],
                                 s.sigma_Pa + w[2], s.temp_C + w[3])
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
    """Replay a run offline: one :meth:`Estimator.snapshot` row per sample (n x 10).

    The filter's initial state is the estimate at sample 0, which is corrected with z_0; each
    later sample k predicts with volts[k-1] and corrects with z_k (nan: predict-only).
    """
    n = len(z_rad)
    out = np.empty((n, len(SNAPSHOT_FIELDS)))
    vs, zs = volts.tolist(), z_rad.tolist()
    for k in range(n):
        if k:
            est.predict(vs[k - 1])
        zk = zs[k]
        est.update(None if zk != zk else zk)
        out[k] = est.snapshot()
    return out
