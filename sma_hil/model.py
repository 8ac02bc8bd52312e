"""The SMA-actuated arm: the plant model of spec/model.md section 2, written once.

Pure functions over a :class:`Params` object (SI units, temperatures in degC) and a small
immutable :class:`PlantState`. The emulator integrates it as truth; the coupled EKF uses the same
functions for its prediction and :func:`step_with_jacobian` for its linearisation.

Integration of one substep of length h (semi-implicit Euler for the arm, explicit Euler for the
heat equation, both first order and stable far beyond the default substep):

1. T' from the heat balance, T1 = T + h T';
2. omega1 = omega + h * accel(theta, omega, sigma), theta1 = theta + h * omega1;
3. (sigma1, xi1) solve the algebraic constitutive law at (theta1, T1) with the Liang-Rogers
   branch chosen by the sign of T' and the hysteresis memory (xi_M, xi_A), rescaled at reversals.

Stress is algebraic: sigma = D (eps - eps_L xi) + Theta_T (T - T0), so it never drifts.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .config import AUTO, Config

#: A reversal of the transformation direction is taken only once the temperature has moved
#: this far (degC) back from its extreme on the current branch. Without it, a temperature that
#: dithers (a controller holding a position) would rescale the memory at every wiggle and
#: ratchet xi along; the spec's sign-of-dT/dt rule is the limit of a zero hysteresis.
REVERSAL_HYSTERESIS_C = 0.05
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
    b_A_per_Pa: float
    a_M_per_C: float
    b_M_per_Pa: float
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
            a_A_per_C=a_A, b_A_per_Pa=-a_A / w.C_A_Pa_per_C,
            a_M_per_C=a_M, b_M_per_Pa=-a_M / w.C_M_Pa_per_C,
            C_A_Pa_per_C=w.C_A_Pa_per_C, C_M_Pa_per_C=w.C_M_Pa_per_C,
            R_ohm_per_m=w.R_ohm_per_m, m_cp_J_per_m_C=h.m_kg_per_m * h.c_p_J_per_kg_C,
            A_c_m2_per_m=h.A_c_m2_per_m, T_inf_C=h.T_inf_C,
            h0_W_per_m2_C=h.h0_W_per_m2_C, h2_W_per_m2_C3=h.h2_W_per_m2_C3,
            V_supply_V=cfg.pwm.V_supply_V,
            theta0_rad=pl.theta0_rad, omega0_rad_s=pl.omega0_rad_s, sigma0_Pa=pl.sigma0_Pa,
            temp0_C=pl.temp0_C, xi0=pl.xi0, max_substep_s=pl.max_substep_s,
        )


class PlantState(NamedTuple):
    """The plant's state. ``direction`` is the current transformation branch: +1 heating
    (reverse), -1 cooling (forward), 0 before the temperature first moved;
    ``temp_turn_C`` is the temperature's extreme on that branch (degC)."""

    theta_rad: float
    omega_rad_s: float
    sigma_Pa: float
    temp_C: float
    xi: float
    xi_M: float
    xi_A: float
    direction: int
    temp_turn_C: float


def initial_state(p: Params) -> PlantState:
    """The rig at rest in its initial state (spec section 3)."""
    return PlantState(p.theta0_rad, p.omega0_rad_s, p.sigma0_Pa, p.temp0_C, p.xi0, p.xi0,
                      p.xi0, 0, p.temp0_C)


def strain(p: Params, theta_rad: float) -> float:
    """Wire strain from the arm angle (kinematics, eq. 2)."""
    return p.eps0 - (p.r_p_m / p.l0_m) * (theta_rad - p.theta0_rad)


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
    return volts * volts / (p.R_ohm_per_m * p.l0_m * p.l0_m)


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
    torque = (p.r_p_m * p.A_w_m2 * sigma_Pa - p.mgl_N_m * math.cos(theta_rad)
              - p.k_s_N_m_per_rad * (theta_rad - p.theta_s_rad) - p.c_N_m_s_per_rad * omega_rad_s)
    return torque / p.I_e_kg_m2


def arm_accel_partials(p: Params, theta_rad: float) -> tuple[float, float, float]:
    """Partials of :func:`arm_accel` over (theta, omega, sigma): 1/s^2, 1/s, rad/(s^2 Pa)."""
    return ((p.mgl_N_m * math.sin(theta_rad) - p.k_s_N_m_per_rad) / p.I_e_kg_m2,
            -p.c_N_m_s_per_rad / p.I_e_kg_m2, p.r_p_m * p.A_w_m2 / p.I_e_kg_m2)


def xi_of(p: Params, temp_C: float, sigma_Pa: float, direction: int, xi_prev: float,
          xi_M: float, xi_A: float) -> tuple[float, float, float]:
    """Martensite fraction on the current branch and its partials (xi, dxi/dsigma, dxi/dT).

    ``direction`` +1 heats (reverse transformation, never raises xi), -1 cools (forward,
    never lowers xi), 0 keeps ``xi_prev``. The partials are zero where xi_prev is kept.
    """
    if direction > 0:
        arg = p.a_A_per_C * (temp_C - p.A_s_C) + p.b_A_per_Pa * sigma_Pa
        if arg <= 0.0:
            curve, d_arg = xi_M, 0.0
        elif arg >= math.pi:
            curve, d_arg = 0.0, 0.0
        else:
            curve = 0.5 * xi_M * (math.cos(arg) + 1.0)
            d_arg = -0.5 * xi_M * math.sin(arg)
        if curve < xi_prev:
            return curve, d_arg * p.b_A_per_Pa, d_arg * p.a_A_per_C
        return xi_prev, 0.0, 0.0
    if direction < 0:
        arg = p.a_M_per_C * (temp_C - p.M_f_C) + p.b_M_per_Pa * sigma_Pa
        if arg <= 0.0:
            curve, d_arg = 1.0, 0.0
        elif arg >= math.pi:
            curve, d_arg = xi_A, 0.0
        else:
            half = 0.5 * (1.0 - xi_A)
            curve = half * math.cos(arg) + 0.5 * (1.0 + xi_A)
            d_arg = -half * math.sin(arg)
        if curve > xi_prev:
            return curve, d_arg * p.b_M_per_Pa, d_arg * p.a_M_per_C
        return xi_prev, 0.0, 0.0
    return xi_prev, 0.0, 0.0


def rescale_memory(p: Params, temp_C: float, sigma_Pa: float, xi: float, direction: int,
                   xi_M: float, xi_A: float) -> tuple[float, float]:
    """Hysteresis memory after a reversal into ``direction`` at (T, sigma, xi).

    The new branch is rescaled to pass through the current point, so xi does not jump:
    heating xi_M = 2 xi / (cos(arg) + 1) capped at 1, cooling
    xi_A = (2 xi - 1 - cos(arg)) / (1 - cos(arg)) floored at 0.
    """
    if direction > 0:
        arg = min(max(p.a_A_per_C * (temp_C - p.A_s_C) + p.b_A_per_Pa * sigma_Pa, 0.0), math.pi)
        shape = 0.5 * (math.cos(arg) + 1.0)
        return (min(1.0, xi / shape) if shape > 0.0 else xi), xi_A
    arg = min(max(p.a_M_per_C * (temp_C - p.M_f_C) + p.b_M_per_Pa * sigma_Pa, 0.0), math.pi)
    c = math.cos(arg)
    return xi_M, (max(0.0, (2.0 * xi - 1.0 - c) / (1.0 - c)) if c < 1.0 else xi)


def solve_stress(p: Params, theta_rad: float, temp_C: float, direction: int, xi_prev: float,
                 xi_M: float, xi_A: float, sigma_guess_Pa: float) -> tuple[float, float]:
    """Solve the implicit constitutive pair for (sigma in Pa, xi) at (theta, T).

    g(sigma) = sigma - D (eps - eps_L xi(sigma)) - Theta_T (T - T0) is strictly increasing,
    with its root in [base - D eps_L, base]; a Newton step safeguarded by bisection on that
    bracket converges in a few iterations, also inside a transformation band where plain
    fixed-point iteration diverges. Returns sigma and xi exactly consistent with each other.
    """
    base = p.D_Pa * strain(p, theta_rad) + p.Theta_T_Pa_per_C * (temp_C - p.temp0_C)
    stiff = p.D_Pa * p.eps_L
    if direction == 0:
        return base - stiff * xi_prev, xi_prev
    lo, hi = base - stiff, base
    s = min(max(sigma_guess_Pa, lo), hi)
    xi = xi_prev
    for _ in range(_MAX_ITER):
        xi, dxi_ds, _ = xi_of(p, temp_C, s, direction, xi_prev, xi_M, xi_A)
        g = s - base + stiff * xi
        if g > 0.0:
            hi = s
        elif g < 0.0:
            lo = s
        else:
            break
        s_new = s - g / (1.0 + stiff * dxi_ds)
        if not lo <= s_new <= hi:
            s_new = 0.5 * (lo + hi)
        if abs(s_new - s) < _STRESS_TOL_PA:
            xi = xi_of(p, temp_C, s_new, direction, xi_prev, xi_M, xi_A)[0]
            break
        s = s_new
    return base - stiff * xi, xi


def xi_from_stress(p: Params, theta_rad: float, temp_C: float,
                   sigma_Pa: float) -> tuple[float, float, float, float]:
    """The martensite fraction the constitutive law implies at (theta, T, sigma), unclamped,
    and its partials (dxi/dtheta in 1/rad, dxi/dT in 1/degC, dxi/dsigma in 1/Pa).

    The inverse of sigma = D (eps(theta) - eps_L xi) + Theta_T (T - T0) for xi.
    """
    stiff = p.D_Pa * p.eps_L
    xi = (p.D_Pa * strain(p, theta_rad) + p.Theta_T_Pa_per_C * (temp_C - p.temp0_C)
          - sigma_Pa) / stiff
    return xi, -p.D_Pa * p.r_p_m / (p.l0_m * stiff), p.Theta_T_Pa_per_C / stiff, -1.0 / stiff


def substep(p: Params, s: PlantState, power_W_per_m: float, h_s: float) -> PlantState:
    """Advance the plant by one integration substep of ``h_s`` seconds at constant power."""
    temp = s.temp_C
    temp1 = heat_substep(p, temp, power_W_per_m, h_s)
    omega1 = s.omega_rad_s + h_s * arm_accel(p, s.theta_rad, s.omega_rad_s, s.sigma_Pa)
    theta1 = s.theta_rad + h_s * omega1
    direction, turn = s.direction, s.temp_turn_C
    if direction >= 0 and temp1 < turn - REVERSAL_HYSTERESIS_C:
        branch = -1
    elif direction <= 0 and temp1 > turn + REVERSAL_HYSTERESIS_C:
        branch = 1
    else:
        branch = direction
    xi_M, xi_A = s.xi_M, s.xi_A
    if branch != direction:
        xi_M, xi_A = rescale_memory(p, temp, s.sigma_Pa, s.xi, branch, xi_M, xi_A)
        turn = temp1
    elif branch > 0:
        turn = max(turn, temp1)
    elif branch < 0:
        turn = min(turn, temp1)
    sigma1, xi1 = solve_stress(p, theta1, temp1, branch, s.xi, xi_M, xi_A, s.sigma_Pa)
    return PlantState(theta1, omega1, sigma1, temp1, xi1, xi_M, xi_A, branch, turn)


def substeps_for(p: Params, dt_s: float) -> int:
    """Number of integration substeps in one sample of ``dt_s`` seconds."""
    return max(1, math.ceil(dt_s / p.max_substep_s - 1e-9))


def step(p: Params, s: PlantState, volts: float, dt_s: float) -> PlantState:
    """Advance the plant by one sample of ``dt_s`` seconds at effective voltage ``volts``."""
    n = substeps_for(p, dt_s)
    h = dt_s / n
    power = joule_power(p, volts)
    for _ in range(n):
        s = substep(p, s, power, h)
    return s


Row4 = tuple[float, float, float, float]
Matrix4 = tuple[Row4, Row4, Row4, Row4]


def _substep_jacobian(p: Params, s: PlantState, s1: PlantState, h_s: float) -> Matrix4:
    """d[theta1, omega1, sigma1, T1] / d[theta, omega, sigma, T] of the substep s -> s1.

    xi is the function of (theta, sigma, T) that the constitutive law implies, and the
    hysteresis memory is held constant (its rescaling at a reversal is not differentiated).
    Rows are theta1, omega1, sigma1, T1 (omega1 and theta1 do not depend on T, T1 only on T).
    """
    dT1_dT = 1.0 + h_s * temp_rate_dT(p, s.temp_C)
    a_th, a_w, a_s = arm_accel_partials(p, s.theta_rad)
    dw_dth, dw_dw, dw_ds = h_s * a_th, 1.0 + h_s * a_w, h_s * a_s
    th0, th1, th2 = 1.0 + h_s * dw_dth, h_s * dw_dw, h_s * dw_ds
    dk = p.D_Pa * (p.r_p_m / p.l0_m)
    branch = s1.direction
    xi1, dxi_ds, dxi_dT = xi_of(p, s1.temp_C, s1.sigma_Pa, branch, s.xi, s1.xi_M, s1.xi_A)
    if branch != 0 and xi1 != s.xi:
        stiff = p.D_Pa * p.eps_L
        denom = 1.0 + stiff * dxi_ds
        c_th = -dk / denom
        row_s = (c_th * th0, c_th * th1, c_th * th2,
                 (p.Theta_T_Pa_per_C - stiff * dxi_dT) / denom * dT1_dT)
    else:
        row_s = (-dk * (th0 - 1.0), -dk * th1, 1.0 - dk * th2,
                 p.Theta_T_Pa_per_C * (dT1_dT - 1.0))
    return ((th0, th1, th2, 0.0), (dw_dth, dw_dw, dw_ds, 0.0), row_s, (0.0, 0.0, 0.0, dT1_dT))


def _matmul4(a: Matrix4, b: Matrix4) -> Matrix4:
    """a @ b for 4x4 tuples, written out (plain floats beat numpy at this size)."""
    (b00, b01, b02, b03), (b10, b11, b12, b13), (b20, b21, b22, b23), \
        (b30, b31, b32, b33) = b

    def row(r0: float, r1: float, r2: float, r3: float) -> Row4:
        return (r0 * b00 + r1 * b10 + r2 * b20 + r3 * b30,
                r0 * b01 + r1 * b11 + r2 * b21 + r3 * b31,
                r0 * b02 + r1 * b12 + r2 * b22 + r3 * b32,
                r0 * b03 + r1 * b13 + r2 * b23 + r3 * b33)

    return row(*a[0]), row(*a[1]), row(*a[2]), row(*a[3])


def step_with_jacobian(p: Params, s: PlantState, volts: float,
                       dt_s: float) -> tuple[PlantState, Matrix4]:
    """:func:`step` and the Jacobian of [theta, omega, sigma_Pa, temp_C] over the sample."""
    n = substeps_for(p, dt_s)
    h = dt_s / n
    power = joule_power(p, volts)
    s1 = substep(p, s, power, h)
    jac = _substep_jacobian(p, s, s1, h)
    for _ in range(n - 1):
        s, s1 = s1, substep(p, s1, power, h)
        jac = _matmul4(_substep_jacobian(p, s, s1, h), jac)
    return s1, jac


SIM_COLUMNS = ("t_s", "voltage_V", "theta_rad", "omega_rad_s", "sigma_MPa", "temp_C", "xi",
               "strain")


def simulate(p: Params, voltage: Callable[[float], float], duration_s: float,
             dt_s: float) -> np.ndarray:
    """The model alone, open loop: one row per sample (columns :data:`SIM_COLUMNS`).

    Row k holds the state at t = k dt and the voltage applied over [k dt, (k+1) dt).
    """
    n = int(round(duration_s / dt_s)) + 1
    out = np.empty((n, len(SIM_COLUMNS)))
    s = initial_state(p)
    for k in range(n):
        t = k * dt_s
        volts = voltage(t)
        out[k] = (t, volts, s.theta_rad, s.omega_rad_s, s.sigma_Pa * 1e-6, s.temp_C, s.xi,
                  strain(p, s.theta_rad))
        s = step(p, s, volts, dt_s)
    return out
