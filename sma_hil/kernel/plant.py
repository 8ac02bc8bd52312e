"""The plant model compiled: :mod:`sma_hil.plant.model` and :mod:`sma_hil.plant.hysteresis`
over the flat arrays of :mod:`sma_hil.kernel.layout`, function for function.

Each function here is the reference's of the same name, the same operations in the same order
(so the floats agree to rounding), with two differences of form: a state is an array changed
in place instead of a new immutable object, and the estimator's ``xi_offset`` (None for the
plant) is a flag ``est`` with the offset ``off``. The parameters ``P`` and a state ``S`` are
arrays; temperatures in degC, stresses in Pa, SI otherwise.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import drop_stale_cache
from .layout import (
    A_A,
    A_C,
    A_F,
    A_M,
    A_S,
    BR_DIR,
    BR_END,
    BR_OFFSET,
    BR_SCALE,
    C_A,
    C_DAMP,
    C_M,
    DROPPED,
    EPS0,
    EPS_L,
    H0,
    H2,
    I_E,
    INV_C_A,
    INV_C_M,
    K_S,
    L0,
    M_CP,
    M_F,
    MAX_SUBSTEP,
    MAX_TURNS,
    MEM_DIR,
    MGL,
    N_TURNS,
    OMEGA,
    R_L0_SQ,
    R_OVER_L0,
    R_P,
    SIGMA,
    STIFF,
    T_INF,
    TEMP,
    TEMP0,
    THETA,
    THETA0,
    THETA_S,
    THETA_T,
    TORQUE_PER_PA,
    TURNS,
    XI,
    D,
)

drop_stale_cache()   # before numba loads any of this package's cached functions

_STRESS_TOL_PA = 1e-6
_MAX_ITER = 100

jit = njit(cache=True, nogil=True, error_model="numpy")


# -- the hysteresis memory (sma_hil.plant.hysteresis) ------------------------------------------

@jit
def half_cosine(a_per_C: float, start_C: float, tau_C: float) -> tuple[float, float]:
    arg = a_per_C * (tau_C - start_C)
    if arg <= 0.0:
        return 1.0, 0.0
    if arg >= math.pi:
        return 0.0, 0.0
    return 0.5 * (math.cos(arg) + 1.0), -0.5 * a_per_C * math.sin(arg)


@jit
def tau(P: np.ndarray, direction: float, temp_C: float, sigma_Pa: float) -> float:
    return temp_C - sigma_Pa / (P[C_M] if direction < 0 else P[C_A])


@jit
def branch_value(P: np.ndarray, S: np.ndarray, tau_C: float) -> tuple[float, float]:
    """xi on the active branch of ``S`` at ``tau_C`` and dxi/dtau (1/degC), unclamped."""
    d = S[BR_DIR]
    end = S[BR_END]
    if d > 0:
        c, dc = half_cosine(P[A_A], P[A_S], tau_C if tau_C < end else end)
    elif d < 0:
        c, dc = half_cosine(P[A_M], P[M_F], tau_C if tau_C > end else end)
    else:
        return S[BR_OFFSET], 0.0
    return S[BR_OFFSET] + S[BR_SCALE] * c, S[BR_SCALE] * dc


@jit
def set_branch(P: np.ndarray, S: np.ndarray, direction: float) -> None:
    """The branch from the top turning point to its target (``branch_for``)."""
    n = int(S[N_TURNS])
    if n == 0:
        S[BR_DIR], S[BR_OFFSET], S[BR_SCALE] = direction, 0.0, 1.0
        S[BR_END] = math.inf if direction > 0 else -math.inf
        return
    r = TURNS + 3 * (n - 1)
    if direction > 0:
        if n > 1:
            t_tau, t_xi = S[r - 3], S[r - 1]
        else:
            t_tau, t_xi = P[A_F], 0.0
        c_r = half_cosine(P[A_A], P[A_S], S[r])[0]
        c_t = half_cosine(P[A_A], P[A_S], t_tau)[0]
    else:
        if n > 1:
            t_tau, t_xi = S[r - 2], S[r - 1]
        else:
            t_tau, t_xi = P[M_F], 1.0
        c_r = half_cosine(P[A_M], P[M_F], S[r + 1])[0]
        c_t = half_cosine(P[A_M], P[M_F], t_tau)[0]
    S[BR_DIR], S[BR_END] = direction, t_tau
    if c_r == c_t:
        S[BR_OFFSET], S[BR_SCALE] = S[r + 2], 0.0
        return
    scale = (S[r + 2] - t_xi) / (c_r - c_t)
    S[BR_OFFSET], S[BR_SCALE] = t_xi - scale * c_t, scale


@jit
def reverse(P: np.ndarray, S: np.ndarray, tau_A_C: float, tau_M_C: float, xi: float) -> None:
    direction = -S[MEM_DIR]
    n = int(S[N_TURNS])
    on_both = (half_cosine(P[A_A], P[A_S], tau_A_C)[0] == xi
               and xi == half_cosine(P[A_M], P[M_F], tau_M_C)[0])
    if n > 0 or not on_both:
        if n >= MAX_TURNS:
            n -= 2
            S[DROPPED] += 1.0
        r = TURNS + 3 * n
        S[r], S[r + 1], S[r + 2] = tau_A_C, tau_M_C, xi
        S[N_TURNS] = n + 1
    S[MEM_DIR] = direction
    set_branch(P, S, direction)


@jit
def advance(P: np.ndarray, S: np.ndarray, xi: float, tau_A0_C: float, tau_M0_C: float,
            tau_A1_C: float, tau_M1_C: float) -> None:
    d = S[MEM_DIR]
    if d > 0:
        if tau_A1_C < tau_A0_C:
            reverse(P, S, tau_A0_C, tau_M0_C, xi)
    elif d < 0:
        if tau_M1_C > tau_M0_C:
            reverse(P, S, tau_A0_C, tau_M0_C, xi)
    elif tau_A1_C > tau_A0_C:
        S[MEM_DIR] = 1.0
        set_branch(P, S, 1.0)
    elif tau_M1_C < tau_M0_C:
        S[MEM_DIR] = -1.0
        set_branch(P, S, -1.0)


@jit
def passed_end(S: np.ndarray, tau_C: float) -> bool:
    d = S[BR_DIR]
    if d > 0:
        return tau_C >= S[BR_END]
    if d < 0:
        return tau_C <= S[BR_END]
    return False


@jit
def wipe_out(P: np.ndarray, S: np.ndarray) -> None:
    n = int(S[N_TURNS])
    S[N_TURNS] = n - 2 if n > 1 else 0
    set_branch(P, S, S[MEM_DIR])


@jit
def slide(P: np.ndarray, S: np.ndarray, tau_A_C: float, tau_M_C: float) -> bool:
    """The memory slid to a corrected (tau_A, tau_M); True if it changed."""
    changed = False
    while True:
        d = S[MEM_DIR]
        n = int(S[N_TURNS])
        t = tau_A_C if d > 0 else tau_M_C
        if d == 0:
            return changed
        r = TURNS + 3 * (n - 1)
        if n > 0 and (t < S[r] if d > 0 else t > S[r + 1]):
            S[N_TURNS] = n - 1
            S[MEM_DIR] = -d
            set_branch(P, S, -d)
            changed = True
        elif passed_end(S, t) and n > 0:
            wipe_out(P, S)
            changed = True
        else:
            return changed


# -- the model (sma_hil.plant.model) -------------------------------------------------------------

@jit
def strain(P: np.ndarray, theta_rad: float) -> float:
    return P[EPS0] - P[R_OVER_L0] * (theta_rad - P[THETA0])


@jit
def temp_rate(P: np.ndarray, temp_C: float, power_W_per_m: float) -> float:
    conv = (P[H0] + P[H2] * temp_C * temp_C) * P[A_C]
    return (power_W_per_m - conv * (temp_C - P[T_INF])) / P[M_CP]


@jit
def temp_rate_dT(P: np.ndarray, temp_C: float) -> float:
    h0, h2 = P[H0], P[H2]
    return -P[A_C] * (h0 + 3 * h2 * temp_C * temp_C - 2 * h2 * temp_C * P[T_INF]) / P[M_CP]


@jit
def arm_accel(P: np.ndarray, theta_rad: float, omega_rad_s: float, sigma_Pa: float) -> float:
    torque = (P[TORQUE_PER_PA] * sigma_Pa - P[MGL] * math.cos(theta_rad)
              - P[K_S] * (theta_rad - P[THETA_S]) - P[C_DAMP] * omega_rad_s)
    return torque / P[I_E]


@jit
def xi_on_branch(P: np.ndarray, S: np.ndarray, temp_C: float, sigma_Pa: float, xi_prev: float,
                 est: bool, off: float) -> tuple[float, float]:
    d = S[BR_DIR]
    if d == 0 and not est:
        return xi_prev, 0.0
    xi, slope = branch_value(P, S, tau(P, d, temp_C, sigma_Pa))
    if not est:
        if (xi > xi_prev) if d > 0 else (xi < xi_prev):
            return xi_prev, 0.0
    else:
        xi += off
    if xi < 0.0:
        return 0.0, 0.0
    if xi > 1.0:
        return 1.0, 0.0
    return xi, slope


@jit
def solve_stress(P: np.ndarray, S: np.ndarray, theta_rad: float, temp_C: float, xi_prev: float,
                 est: bool, off: float) -> tuple[float, float]:
    """(sigma in Pa, xi) at (theta, T) on the memory's branch of ``S``, its memory wiped out
    in place where the root lies past the branch's end."""
    base = P[D] * strain(P, theta_rad) + P[THETA_T] * (temp_C - P[TEMP0])
    stiff = P[STIFF]
    while True:
        d = S[BR_DIR]
        if d == 0:
            xi = xi_prev if not est else min(max(S[BR_OFFSET] + off, 0.0), 1.0)
            return base - stiff * xi, xi
        inv_c = P[INV_C_A] if d > 0 else P[INV_C_M]
        s = base - stiff * xi_prev
        xi, slope = xi_on_branch(P, S, temp_C, s, xi_prev, est, off)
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
                xi, slope = xi_on_branch(P, S, temp_C, s, xi_prev, est, off)
        sigma = base - stiff * xi
        if not passed_end(S, temp_C - sigma * inv_c):
            return sigma, xi
        wipe_out(P, S)


@jit
def substep(P: np.ndarray, S: np.ndarray, power_W_per_m: float, h_s: float, est: bool,
            off: float) -> None:
    temp = S[TEMP]
    temp1 = temp + h_s * temp_rate(P, temp, power_W_per_m)
    omega1 = S[OMEGA] + h_s * arm_accel(P, S[THETA], S[OMEGA], S[SIGMA])
    theta1 = S[THETA] + h_s * omega1
    xi = S[XI]
    sigma_trial = P[D] * (strain(P, theta1) - P[EPS_L] * xi) + P[THETA_T] * (temp1 - P[TEMP0])
    inv_ca, inv_cm = P[INV_C_A], P[INV_C_M]
    sigma = S[SIGMA]
    on_branch = xi - off if est else xi
    advance(P, S, on_branch, temp - sigma * inv_ca, temp - sigma * inv_cm,
            temp1 - sigma_trial * inv_ca, temp1 - sigma_trial * inv_cm)
    sigma1, xi1 = solve_stress(P, S, theta1, temp1, xi, est, off)
    S[THETA], S[OMEGA], S[SIGMA], S[TEMP], S[XI] = theta1, omega1, sigma1, temp1, xi1


@jit
def substeps_for(P: np.ndarray, dt_s: float) -> int:
    return max(1, math.ceil(dt_s / P[MAX_SUBSTEP] - 1e-9))


@jit
def step(P: np.ndarray, S: np.ndarray, volts: float, dt_s: float, est: bool, off: float,
         heat_W_per_m: float) -> None:
    """One sample of ``dt_s`` at ``volts`` (``model.step``), in place."""
    n = substeps_for(P, dt_s)
    h = dt_s / n
    power = volts * volts / P[R_L0_SQ] + heat_W_per_m
    for _ in range(n):
        substep(P, S, power, h, est, off)


@jit
def plant_step(P: np.ndarray, S: np.ndarray, volts: float, dt_s: float) -> None:
    """The plant (truth) over one sample at ``volts``, in place."""
    step(P, S, volts, dt_s, False, 0.0, 0.0)


@jit
def simulate_angles(P: np.ndarray, S: np.ndarray, volts: np.ndarray, dt_s: float,
                    out: np.ndarray) -> None:
    """The plant from ``S`` (changed in place): ``out[k]`` the angle at sample k, ``volts[k]``
    applied over k -> k+1."""
    for k in range(out.shape[0]):
        out[k] = S[THETA]
        step(P, S, volts[k], dt_s, False, 0.0, 0.0)


@jit
def simulate_rows(P: np.ndarray, S: np.ndarray, volts: np.ndarray, dt_s: float,
                  out: np.ndarray) -> None:
    """``model.simulate``'s rows from ``S`` (changed in place), ``volts[k]`` over sample k:
    t, volts, theta, omega, sigma (MPa), T, xi, strain."""
    for k in range(out.shape[0]):
        v = volts[k]
        out[k, 0], out[k, 1], out[k, 2], out[k, 3] = k * dt_s, v, S[THETA], S[OMEGA]
        out[k, 4], out[k, 5], out[k, 6] = S[SIGMA] * 1e-6, S[TEMP], S[XI]
        out[k, 7] = strain(P, S[THETA])
        step(P, S, v, dt_s, False, 0.0, 0.0)


@jit
def stress_tangent(P: np.ndarray, S: np.ndarray, off: float,
                   spread_C: float) -> tuple[float, float, float]:
    d = S[BR_DIR]
    stiff = P[STIFF]
    dk = P[D] * P[R_P] / P[L0]
    t = tau(P, d, S[TEMP], S[SIGMA])
    raw, slope = branch_value(P, S, t)
    raw += off
    inside = 0.0 <= raw <= 1.0
    if spread_C > 0.0:
        up = min(max(branch_value(P, S, t + spread_C)[0] + off, 0.0), 1.0)
        down = min(max(branch_value(P, S, t - spread_C)[0] + off, 0.0), 1.0)
        slope = (up - down) / (2.0 * spread_C)
    elif not inside:
        slope = 0.0
    d_off = -stiff if inside else 0.0
    den = 1.0 - stiff * slope / (P[C_M] if d < 0 else P[C_A])
    return -dk / den, (P[THETA_T] - stiff * slope) / den, d_off / den


@jit
def same_branch(A: np.ndarray, B: np.ndarray) -> bool:
    return (A[BR_DIR] == B[BR_DIR] and A[BR_OFFSET] == B[BR_OFFSET]
            and A[BR_SCALE] == B[BR_SCALE] and A[BR_END] == B[BR_END])


@jit
def offset_contraction(P: np.ndarray, before: np.ndarray, after: np.ndarray) -> float:
    d = before[BR_DIR]
    if d == 0 or before[N_TURNS] > 1 or not same_branch(before, after):
        return 1.0
    b0, s0 = branch_value(P, before, tau(P, d, before[TEMP], before[SIGMA]))
    b1, s1 = branch_value(P, before, tau(P, d, after[TEMP], after[SIGMA]))
    if b1 == b0:
        return 1.0
    e = 0.0 if d > 0 else 1.0
    return min(max(max((b1 - e) / (b0 - e), s1 / s0 if s0 else 0.0), 0.0), 1.0)


@jit
def substep_jacobian(P: np.ndarray, S: np.ndarray, h_s: float, ds_th: float, ds_T: float,
                     ds_off: float, J: np.ndarray) -> None:
    """d[theta1, omega1, T1, off1] / d[theta, omega, T, off] of one substep from ``S`` into
    the 4x4 ``J`` (``_substep_jacobian``)."""
    a_th = (P[MGL] * math.sin(S[THETA]) - P[K_S]) / P[I_E]
    a_w = -P[C_DAMP] / P[I_E]
    a_s = P[TORQUE_PER_PA] / P[I_E]
    w0, w1, w2, w3 = (h_s * (a_th + a_s * ds_th), 1.0 + h_s * a_w, h_s * a_s * ds_T,
                      h_s * a_s * ds_off)
    J[:] = 0.0
    J[0, 0], J[0, 1], J[0, 2], J[0, 3] = 1.0 + h_s * w0, h_s * w1, h_s * w2, h_s * w3
    J[1, 0], J[1, 1], J[1, 2], J[1, 3] = w0, w1, w2, w3
    J[2, 2] = 1.0 + h_s * temp_rate_dT(P, S[TEMP])
    J[3, 3] = 1.0


@jit
def step_with_jacobian(P: np.ndarray, S: np.ndarray, volts: float, dt_s: float, off: float,
                       ds_th: float, ds_T: float, ds_off: float, heat_W_per_m: float,
                       F: np.ndarray, Jk: np.ndarray, tmp: np.ndarray) -> None:
    """The estimator's step from ``S`` (in place) and its 4x4 Jacobian into ``F``; ``Jk`` and
    ``tmp`` are 4x4 work arrays."""
    n = substeps_for(P, dt_s)
    h = dt_s / n
    power = volts * volts / P[R_L0_SQ] + heat_W_per_m
    substep_jacobian(P, S, h, ds_th, ds_T, ds_off, F)
    substep(P, S, power, h, True, off)
    for _ in range(n - 1):
        substep_jacobian(P, S, h, ds_th, ds_T, ds_off, Jk)
        for i in range(4):
            for j in range(4):
                acc = 0.0
                for k in range(4):
                    acc += Jk[i, k] * F[k, j]
                tmp[i, j] = acc
        F[:] = tmp
        substep(P, S, power, h, True, off)
