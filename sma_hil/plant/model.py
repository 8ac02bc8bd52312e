"""The SMA-actuated arm: the plant model (docs/MODEL.md), written once.

Pure functions over a :class:`Params` object (SI units, temperatures in degC) and a small
immutable :class:`PlantState`. The emulator integrates it as truth; the coupled EKF uses the same
functions for its prediction and :func:`step_with_jacobian` for its linearisation.

Integration of one substep of length h (semi-implicit Euler for the arm, explicit Euler for the
heat equation, both first order and stable far beyond the default substep):

1. T' from the heat balance, T1 = T + h T';
2. omega1 = omega + h * accel(theta, omega, sigma), theta1 = theta + h omega1;
3. the direction of the transformation from a trial state with xi frozen (a reversal pushes a
   turning point onto the hysteresis memory, :mod:`sma_hil.plant.hysteresis`), then (sigma1, xi1)
   solve the algebraic constitutive law at (theta1, T1) on the memory's branch.

Stress is algebraic: sigma = D (eps - eps_L xi) + Theta_T (T - T0), so it never drifts.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from ..config import AUTO, Config
from . import hysteresis

_STRESS_TOL_PA = 1e-6
_MAX_ITER = 100


@dataclass(frozen=True, slots=True)
class Params:
    """Model parameters with the derived constants the step needs; build with from_config."""

    A_w_m2: float
    l0_m: float
    r_p_m: float
    I_e_kg_m2: float
    c_N_m_s_per_rad: float
    mgl_N_m: float
    k_s_N_m_per_rad: float
    theta_s_rad: float
    D_Pa: float
    Theta_T_Pa_per_C: float
    eps_L: float
    eps0: float
    A_s_C: float
    A_f_C: float
    M_s_C: float
    M_f_C: float
    a_A_per_C: float
    a_M_per_C: float
    C_A_Pa_per_C: float
    C_M_Pa_per_C: float
    R_ohm_per_m: float
    m_cp_J_per_m_C: float
    A_c_m2_per_m: float
    T_inf_C: float
    h0_W_per_m2_C: float
    h2_W_per_m2_C3: float
    V_supply_V: float
    theta0_rad: float
    omega0_rad_s: float
    sigma0_Pa: float
    temp0_C: float
    xi0: float
    max_substep_s: float
    #: Derived (set from the fields above): r_p / l0 (1/m), r_p A_w (m^3: torque per Pa),
    #: R l0^2 (ohm m), D eps_L (Pa), 1 / C_A and 1 / C_M (degC/Pa).
    r_over_l0_per_m: float = field(init=False, repr=False, compare=False)
    torque_per_Pa_m3: float = field(init=False, repr=False, compare=False)
    R_l0_sq_ohm_m: float = field(init=False, repr=False, compare=False)
    stiff_Pa: float = field(init=False, repr=False, compare=False)
    inv_C_A_C_per_Pa: float = field(init=False, repr=False, compare=False)
    inv_C_M_C_per_Pa: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        derived = {"r_over_l0_per_m": self.r_p_m / self.l0_m,
                   "torque_per_Pa_m3": self.r_p_m * self.A_w_m2,
                   "R_l0_sq_ohm_m": self.R_ohm_per_m * self.l0_m * self.l0_m,
                   "stiff_Pa": self.D_Pa * self.eps_L,
                   "inv_C_A_C_per_Pa": 1.0 / self.C_A_Pa_per_C,
                   "inv_C_M_C_per_Pa": 1.0 / self.C_M_Pa_per_C}
        for name, value in derived.items():
            object.__setattr__(self, name, value)

    @classmethod
    def from_config(cls, cfg: Config) -> Params:
        """Derive the model constants from a validated configuration."""
        w, h, a, pl = cfg.wire, cfg.heat, cfg.arm, cfg.plant
        A_w = math.pi * w.d_m**2 / 4
        D = (w.D_A_Pa + w.D_M_Pa) / 2
        a_A = math.pi / (w.A_f_C - w.A_s_C)
        a_M = math.pi / (w.M_s_C - w.M_f_C)
        if a.theta_s_rad == AUTO:
            theta_s = pl.theta0_rad - (
                a.r_p_m * A_w * pl.sigma0_Pa - a.mgl_N_m * math.cos(pl.theta0_rad)
            ) / a.k_s_N_m_per_rad if a.k_s_N_m_per_rad > 0 else pl.theta0_rad
        else:
            theta_s = float(a.theta_s_rad)
        return cls(
            A_w_m2=A_w, l0_m=w.l0_m, r_p_m=a.r_p_m, I_e_kg_m2=a.I_e_kg_m2,
            c_N_m_s_per_rad=a.c_N_m_s_per_rad, mgl_N_m=a.mgl_N_m,
            k_s_N_m_per_rad=a.k_s_N_m_per_rad, theta_s_rad=theta_s,
            D_Pa=D, Theta_T_Pa_per_C=w.Theta_T_Pa_per_C, eps_L=w.eps_L,
            eps0=pl.sigma0_Pa / D + w.eps_L * pl.xi0,
            A_s_C=w.A_s_C, A_f_C=w.A_f_C, M_s_C=w.M_s_C, M_f_C=w.M_f_C,
            a_A_per_C=a_A, a_M_per_C=a_M,
            C_A_Pa_per_C=w.C_A_Pa_per_C, C_M_Pa_per_C=w.C_M_Pa_per_C,
            R_ohm_per_m=w.R_ohm_per_m, m_cp_J_per_m_C=h.m_kg_per_m * h.c_p_J_per_kg_C,
            A_c_m2_per_m=h.A_c_m2_per_m, T_inf_C=h.T_inf_C,
            h0_W_per_m2_C=h.h0_W_per_m2_C, h2_W_per_m2_C3=h.h2_W_per_m2_C3,
            V_supply_V=cfg.pwm.V_supply_V,
            theta0_rad=pl.theta0_rad, omega0_rad_s=pl.omega0_rad_s, sigma0_Pa=pl.sigma0_Pa,
            temp0_C=pl.temp0_C, xi0=pl.xi0, max_substep_s=pl.max_substep_s,
        )


class PlantState(NamedTuple):
    """The plant's state (SI, temperatures in degC) with its hysteresis memory."""

    theta_rad: float
    omega_rad_s: float
    sigma_Pa: float
    temp_C: float
    xi: float
    memory: hysteresis.Memory


def initial_state(p: Params) -> PlantState:
    """The rig at rest in its initial state (spec section 3)."""
    return PlantState(p.theta0_rad, p.omega0_rad_s, p.sigma0_Pa, p.temp0_C, p.xi0,
                      hysteresis.initial_memory(p.xi0))


def strain(p: Params, theta_rad: float) -> float:
    """Wire strain from the arm angle (kinematics, eq. 2)."""
    return p.eps0 - p.r_over_l0_per_m * (theta_rad - p.theta0_rad)


def stress_of(p: Params, theta_rad: float, temp_C: float, xi: float) -> float:
    """Stress in Pa from the algebraic constitutive law at (theta, T, xi)."""
    return (p.D_Pa * (strain(p, theta_rad) - p.eps_L * xi)
            + p.Theta_T_Pa_per_C * (temp_C - p.temp0_C))


def duty_to_volts(p: Params, duty: float) -> float:
    """Effective voltage V_eff = V_supply sqrt(u) of a PWM duty u (clamped to [0, 1])."""
    return p.V_supply_V * math.sqrt(min(max(duty, 0.0), 1.0))


def volts_to_duty(p: Params, volts: float) -> float:
    """PWM duty delivering the mean heating power of ``volts`` (below 0 V means 0)."""
    if volts <= 0.0:
        return 0.0
    return min((volts / p.V_supply_V) ** 2, 1.0)


def joule_power(p: Params, volts: float) -> float:
    """Joule heating per unit length of wire, W/m, at effective voltage ``volts``."""
    return volts * volts / p.R_l0_sq_ohm_m


def temp_rate(p: Params, temp_C: float, power_W_per_m: float) -> float:
    """dT/dt in degC/s from the heat balance (eqs. 6-7)."""
    conv = (p.h0_W_per_m2_C + p.h2_W_per_m2_C3 * temp_C * temp_C) * p.A_c_m2_per_m
    return (power_W_per_m - conv * (temp_C - p.T_inf_C)) / p.m_cp_J_per_m_C


def heat_substep(p: Params, temp_C: float, power_W_per_m: float, h_s: float) -> float:
    """Wire temperature after one integration substep of ``h_s`` seconds of the heat balance
    (explicit Euler). It does not depend on the mechanics: the plant's :func:`substep` and the
    safety supervisor's heat bound both take it."""
    return temp_C + h_s * temp_rate(p, temp_C, power_W_per_m)


def temp_rate_dT(p: Params, temp_C: float) -> float:
    """d(dT/dt)/dT in 1/s."""
    h0, h2 = p.h0_W_per_m2_C, p.h2_W_per_m2_C3
    return -p.A_c_m2_per_m * (h0 + 3 * h2 * temp_C * temp_C - 2 * h2 * temp_C * p.T_inf_C) / (
        p.m_cp_J_per_m_C)


def arm_accel(p: Params, theta_rad: float, omega_rad_s: float, sigma_Pa: float) -> float:
    """Angular acceleration in rad/s^2 (eq. 1)."""
    torque = (p.torque_per_Pa_m3 * sigma_Pa - p.mgl_N_m * math.cos(theta_rad)
              - p.k_s_N_m_per_rad * (theta_rad - p.theta_s_rad) - p.c_N_m_s_per_rad * omega_rad_s)
    return torque / p.I_e_kg_m2


def arm_accel_partials(p: Params, theta_rad: float) -> tuple[float, float, float]:
    """Partials of :func:`arm_accel` over (theta, omega, sigma): 1/s^2, 1/s, rad/(s^2 Pa)."""
    return ((p.mgl_N_m * math.sin(theta_rad) - p.k_s_N_m_per_rad) / p.I_e_kg_m2,
            -p.c_N_m_s_per_rad / p.I_e_kg_m2, p.torque_per_Pa_m3 / p.I_e_kg_m2)


def xi_on_branch(p: Params, b: hysteresis.Branch, temp_C: float, sigma_Pa: float,
                 xi_prev: float, xi_offset: float | None) -> tuple[float, float]:
    """xi at (T, sigma) on branch ``b`` and dxi/dtau (1/degC), clamped to [0, 1] (slope 0
    there).

    ``xi_offset`` None is the plant: xi on the branch, guarded (heating never raises xi above
    ``xi_prev``, cooling never lowers it; this matters only off the branch, after an overflow
    of the memory). A number is the estimator's form: the branch shifted by it, unguarded.
    """
    d = b.direction
    if d == 0 and xi_offset is None:
        return xi_prev, 0.0
    xi, slope = hysteresis.branch_value(p, b, hysteresis.tau(p, d, temp_C, sigma_Pa))
    if xi_offset is None:
        if (xi > xi_prev) if d > 0 else (xi < xi_prev):
            return xi_prev, 0.0
    else:
        xi += xi_offset
    if xi < 0.0:
        return 0.0, 0.0
    if xi > 1.0:
        return 1.0, 0.0
    return xi, slope


def solve_stress(p: Params, theta_rad: float, temp_C: float, xi_prev: float,
                 mem: hysteresis.Memory, xi_offset: float | None = None
                 ) -> tuple[float, float, hysteresis.Memory]:
    """Solve the implicit constitutive pair at (theta, T) on the memory's branch (shifted by
    ``xi_offset``: :func:`xi_on_branch`).

    Returns (sigma in Pa, xi, memory). g(sigma) = sigma - D (eps - eps_L xi(sigma)) -
    Theta_T (T - T0) is strictly increasing on a branch, with its root in [base - D eps_L,
    base]; a Newton step safeguarded by bisection on that bracket converges in a few
    iterations, also inside a transformation band where plain fixed-point iteration diverges.
    The first guess holds xi (exact wherever the branch is flat). When the root lies past the
    branch's end, the loop has closed: the memory wipes out and the solve continues on the
    enclosing branch.
    """
    base = p.D_Pa * strain(p, theta_rad) + p.Theta_T_Pa_per_C * (temp_C - p.temp0_C)
    stiff = p.stiff_Pa
    while True:
        b = mem.branch
        d = b.direction
        if d == 0:
            xi = xi_prev if xi_offset is None else min(max(b.offset + xi_offset, 0.0), 1.0)
            return base - stiff * xi, xi, mem
        inv_c = p.inv_C_A_C_per_Pa if d > 0 else p.inv_C_M_C_per_Pa
        s = base - stiff * xi_prev
        xi, slope = xi_on_branch(p, b, temp_C, s, xi_prev, xi_offset)
        if xi != xi_prev:
            lo, hi = base - stiff, base
            for _ in range(_MAX_ITER):
                g = s - base + stiff * xi
                if g > 0.0:
                    hi = s
                elif g < 0.0:
                    lo = s
                else:
                    break
                s_new = s - g / (1.0 - stiff * slope * inv_c)
                if abs(s_new - s) < _STRESS_TOL_PA:
                    xi = (base - s_new) / stiff
                    break
                if not lo < s_new < hi:
                    s_new = 0.5 * (lo + hi)
                s = s_new
                xi, slope = xi_on_branch(p, b, temp_C, s, xi_prev, xi_offset)
        sigma = base - stiff * xi
        if not hysteresis.passed_end(b, temp_C - sigma * inv_c):
            return sigma, xi, mem
        mem = hysteresis.wipe_out(p, mem)


def xi_from_stress(p: Params, theta_rad: float, temp_C: float,
                   sigma_Pa: float) -> tuple[float, float, float, float]:
    """The martensite fraction the constitutive law implies at (theta, T, sigma), unclamped,
    and its partials (dxi/dtheta in 1/rad, dxi/dT in 1/degC, dxi/dsigma in 1/Pa).

    The inverse of sigma = D (eps(theta) - eps_L xi) + Theta_T (T - T0) for xi.
    """
    stiff = p.stiff_Pa
    xi = (p.D_Pa * strain(p, theta_rad) + p.Theta_T_Pa_per_C * (temp_C - p.temp0_C)
          - sigma_Pa) / stiff
    return xi, -p.D_Pa * p.r_p_m / (p.l0_m * stiff), p.Theta_T_Pa_per_C / stiff, -1.0 / stiff


def substep(p: Params, s: PlantState, power_W_per_m: float, h_s: float,
            xi_offset: float | None = None) -> PlantState:
    """Advance the plant by one integration substep of ``h_s`` seconds at constant power.

    The direction of the transformation is that of the effective temperature, decided from a
    trial state with xi frozen (a return-mapping step): moving against the branch's direction
    is a reversal, which pushes the current point onto the memory. ``xi_offset`` (the
    estimator's form) shifts the branch by the estimate's correction of xi.
    """
    temp = s.temp_C
    temp1 = heat_substep(p, temp, power_W_per_m, h_s)
    omega1 = s.omega_rad_s + h_s * arm_accel(p, s.theta_rad, s.omega_rad_s, s.sigma_Pa)
    theta1 = s.theta_rad + h_s * omega1
    sigma_trial = (p.D_Pa * (strain(p, theta1) - p.eps_L * s.xi)
                   + p.Theta_T_Pa_per_C * (temp1 - p.temp0_C))
    inv_ca, inv_cm = p.inv_C_A_C_per_Pa, p.inv_C_M_C_per_Pa
    on_branch = s.xi if xi_offset is None else s.xi - xi_offset
    mem = hysteresis.advance(p, s.memory, on_branch, temp - s.sigma_Pa * inv_ca,
                             temp - s.sigma_Pa * inv_cm, temp1 - sigma_trial * inv_ca,
                             temp1 - sigma_trial * inv_cm)
    sigma1, xi1, mem = solve_stress(p, theta1, temp1, s.xi, mem, xi_offset)
    return PlantState(theta1, omega1, sigma1, temp1, xi1, mem)


def wire_step(p: Params, mem: hysteresis.Memory, xi: float, temp_from_C: float,
              sigma_from_Pa: float, temp_to_C: float,
              sigma_to_Pa: float) -> tuple[float, hysteresis.Memory]:
    """The wire alone, driven in temperature and stress (a dead-weight or tensile test, as
    wires are characterised): its martensite fraction and memory after moving from
    (``temp_from_C``, ``sigma_from_Pa``), where the fraction is ``xi``, to (``temp_to_C``,
    ``sigma_to_Pa``), by the same memory rule as :func:`substep`."""
    inv_ca, inv_cm = p.inv_C_A_C_per_Pa, p.inv_C_M_C_per_Pa
    mem = hysteresis.advance(p, mem, xi, temp_from_C - sigma_from_Pa * inv_ca,
                             temp_from_C - sigma_from_Pa * inv_cm, temp_to_C - sigma_to_Pa * inv_ca,
                             temp_to_C - sigma_to_Pa * inv_cm)
    while hysteresis.passed_end(mem.branch, hysteresis.tau(p, mem.branch.direction, temp_to_C,
                                                           sigma_to_Pa)):
        mem = hysteresis.wipe_out(p, mem)
    return xi_on_branch(p, mem.branch, temp_to_C, sigma_to_Pa, xi, 0.0)[0], mem


def substeps_for(p: Params, dt_s: float) -> int:
    """Number of integration substeps in one sample of ``dt_s`` seconds."""
    return _substeps(p.max_substep_s, dt_s)


@functools.lru_cache(maxsize=64)
def _substeps(max_substep_s: float, dt_s: float) -> int:
    """:func:`substeps_for` (a run asks it twice a sample for the same few pairs)."""
    return max(1, math.ceil(dt_s / max_substep_s - 1e-9))


def step(p: Params, s: PlantState, volts: float, dt_s: float,
         xi_offset: float | None = None, heat_W_per_m: float = 0.0) -> PlantState:
    """Advance the plant by one sample of ``dt_s`` seconds at effective voltage ``volts``
    (``xi_offset``: the estimator's form, see :func:`substep`; ``heat_W_per_m``: heat added
    to the Joule power, an estimator's correction of the heat balance)."""
    n = substeps_for(p, dt_s)
    h = dt_s / n
    power = joule_power(p, volts) + heat_W_per_m
    for _ in range(n):
        s = substep(p, s, power, h, xi_offset)
    return s


def stress_tangent(p: Params, s: PlantState, xi_offset: float,
                   spread_C: float = 0.0) -> tuple[float, float, float]:
    """Partials of the stress (Pa) over (theta, T, xi_offset) at ``s`` in the estimator's form,
    its memory held: d(sigma)/d(theta) in Pa/rad, d(sigma)/dT in Pa/degC (through Theta_T and,
    on a transforming branch, the transformation it drives), d(sigma)/d(xi_offset) in Pa (0
    where xi is clamped at 0 or 1).

    With ``spread_C`` > 0 the branch's slope is its central divided difference over
    tau +- ``spread_C`` (the divided-difference filter's linearisation over the estimate's
    spread): an estimate just outside a band, whose temperature may well lie inside it, sees
    the band's slope instead of the flat zero at its point.
    """
    b = s.memory.branch
    d = b.direction
    stiff = p.stiff_Pa
    dk = p.D_Pa * p.r_p_m / p.l0_m
    t = hysteresis.tau(p, d, s.temp_C, s.sigma_Pa)
    raw, slope = hysteresis.branch_value(p, b, t)
    raw += xi_offset
    if spread_C > 0.0:
        up = min(max(hysteresis.branch_value(p, b, t + spread_C)[0] + xi_offset, 0.0), 1.0)
        down = min(max(hysteresis.branch_value(p, b, t - spread_C)[0] + xi_offset, 0.0), 1.0)
        slope = (up - down) / (2.0 * spread_C)
    elif not 0.0 <= raw <= 1.0:
        slope = 0.0
    d_off = -stiff if 0.0 <= raw <= 1.0 else 0.0
    den = 1.0 - stiff * slope / (p.C_M_Pa_per_C if d < 0 else p.C_A_Pa_per_C)
    return -dk / den, (p.Theta_T_Pa_per_C - stiff * slope) / den, d_off / den


def offset_contraction(p: Params, before: PlantState, after: PlantState) -> float:
    """The factor by which a move from ``before`` to ``after`` contracts an offset of xi from
    a branch that ends on a major curve's end (the major curves themselves, and the branches
    from the outermost turning point): 1 elsewhere, on a flat stretch, before the first move
    and when the move changed the branch.

    Toward a major end two kinds of error of xi shrink, each by its own law: one from a
    turning point whose xi is off scales with the branch's distance to the end, (b1 - e) /
    (b0 - e); one from a temperature that is off scales with the branch's slope, s1 / s0. The
    factor is the larger of the two (the error shrinks no faster than either kind would),
    capped at 1; both, and so the offset, reach 0 at the end, where every branch meets."""
    mem = before.memory
    b = mem.branch
    d = b.direction
    if d == 0 or len(mem.turns) > 1 or after.memory.branch != b:
        return 1.0
    b0, s0 = hysteresis.branch_value(p, b, hysteresis.tau(p, d, before.temp_C, before.sigma_Pa))
    b1, s1 = hysteresis.branch_value(p, b, hysteresis.tau(p, d, after.temp_C, after.sigma_Pa))
    if b1 == b0:
        return 1.0
    e = 0.0 if d > 0 else 1.0
    return min(max((b1 - e) / (b0 - e), s1 / s0 if s0 else 0.0, 0.0), 1.0)


def _substep_jacobian(p: Params, s: PlantState, h_s: float,
                      tangent: tuple[float, float, float]) -> np.ndarray:
    """J_k = d[theta1, omega1, T1, off1] / d[theta, omega, T, off] of one substep from ``s`` in
    the estimator's form (off, the offset of xi from its branch, is constant over it), the
    memory held; the stress enters through its ``tangent`` (:func:`stress_tangent`).

    The substep is :func:`substep`'s: omega1 = omega + h a(theta, omega, sigma(theta, T, off)),
    theta1 = theta + h omega1, T1 = T + h T'(T), off1 = off; the temperature row is diagonal
    (the heat balance does not see the mechanics)."""
    ds_th, ds_T, ds_off = tangent
    a_th, a_w, a_s = arm_accel_partials(p, s.theta_rad)
    d_omega1 = (h_s * (a_th + a_s * ds_th), 1.0 + h_s * a_w, h_s * a_s * ds_T,
                h_s * a_s * ds_off)
    w0, w1, w2, w3 = d_omega1
    return np.array([[1.0 + h_s * w0, h_s * w1, h_s * w2, h_s * w3],
                     d_omega1,
                     [0.0, 0.0, 1.0 + h_s * temp_rate_dT(p, s.temp_C), 0.0],
                     [0.0, 0.0, 0.0, 1.0]])


def step_with_jacobian(p: Params, s: PlantState, volts: float, dt_s: float,
                       xi_offset: float, tangent: tuple[float, float, float],
                       heat_W_per_m: float = 0.0) -> tuple[PlantState, np.ndarray]:
    """The estimator's :func:`step` (xi shifted by ``xi_offset``, ``heat_W_per_m`` added) and
    its Jacobian over the estimator's coordinates (theta, omega, T, xi_offset), a new 4x4
    array: the product J = J_n ... J_2 J_1 of the substeps' (:func:`_substep_jacobian`, each
    at the state it starts from), the stress following through its ``tangent`` at ``s``
    (:func:`stress_tangent`, held over the sample), the added heat held."""
    n = substeps_for(p, dt_s)
    h = dt_s / n
    power = joule_power(p, volts) + heat_W_per_m
    jac = np.eye(4)
    for _ in range(n):
        jac = _substep_jacobian(p, s, h, tangent) @ jac
        s = substep(p, s, power, h, xi_offset)
    return s, jac


SIM_COLUMNS = ("t_s", "voltage_V", "theta_rad", "omega_rad_s", "sigma_MPa", "temp_C", "xi",
               "strain")


def simulate(p: Params, voltage: Callable[[float], float], duration_s: float,
             dt_s: float) -> np.ndarray:
    """The model alone, open loop: one row per sample (columns :data:`SIM_COLUMNS`).

    Row k holds the state at t = k dt and the voltage applied over [k dt, (k+1) dt): the
    profile's, but at most the supply ``V_supply_V`` (a PWM stage at duty 1 delivers no more).
    """
    n = int(round(duration_s / dt_s)) + 1
    out = np.empty((n, len(SIM_COLUMNS)))
    s = initial_state(p)
    for k in range(n):
        t = k * dt_s
        volts = min(voltage(t), p.V_supply_V)
        out[k] = (t, volts, s.theta_rad, s.omega_rad_s, s.sigma_Pa * 1e-6, s.temp_C, s.xi,
                  strain(p, s.theta_rad))
        s = step(p, s, volts, dt_s)
    return out
