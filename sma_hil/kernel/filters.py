"""Both filters compiled: :class:`sma_hil.estimation.coupled.CoupledEKF` and
:class:`sma_hil.estimation.paper.PaperEKF`, step for step, over one workspace array each
(:mod:`sma_hil.kernel.layout`: ``C*`` and ``K_*`` the coupled filter's, ``Q*`` the paper's).

The algebra is the reference's as docs/MODEL.md writes it: the transition F (the plant's
Jacobian, the heat correction's shear, the offset's contraction, the quantisation error's
decay), P = F P F^T + Q, the innovation variance S = H P H^T + R, the gain K = P H^T / S,
and the corrected covariance as the reference has it (the coupled filter P - (P H^T) K^T, the
paper's the Joseph form (I - K H) P (I - K H)^T + K R K^T), each covariance computed on its
upper triangle and mirrored (it stays exactly symmetric). ``Pm`` is the model's parameter
array, ``W`` a workspace.
"""

from __future__ import annotations

import math

import numpy as np

from .layout import (
    A_C,
    C_A,
    C_DAMP,
    C_M,
    CCOV,
    CF,
    CJK,
    CK6,
    CPHI,
    CPM,
    CS,
    CS1,
    CSNAP,
    CTMP4,
    CTMP6,
    CVEC,
    CY,
    H0,
    I_E,
    K_BIAS_PER_RAD,
    K_BIAS_VAR,
    K_CATCH_UP_AFTER,
    K_CATCH_UPS,
    K_DT,
    K_DT_DH,
    K_GATE,
    K_INNOVATION,
    K_NIS,
    K_OFF_FLOOR,
    K_Q_H0,
    K_Q_OMEGA,
    K_Q_TEMP,
    K_Q_THETA,
    K_Q_XI,
    K_R,
    K_REJECTED,
    K_RUN,
    K_RUN_FIRST,
    K_RUN_SIDE,
    K_S,
    K_SPREAD,
    K_TAN_OFF,
    K_TAN_TEMP,
    K_TAN_THETA,
    K_TANGENT_OK,
    MAX_TURNS,
    MGL,
    N_TURNS,
    OMEGA,
    Q_DT,
    Q_GATE,
    Q_HAS_OLDER,
    Q_INNOVATION,
    Q_NIS,
    Q_OLDER_OMEGA,
    Q_OLDER_THETA,
    Q_Q,
    Q_R,
    Q_REJECTED,
    QA,
    QCOV,
    QOUT,
    QPM,
    QSNAP,
    QTMP,
    QVEC,
    QX,
    R_L0_SQ,
    SIGMA,
    STATE_SIZE,
    T_INF,
    TEMP,
    THETA,
    TORQUE_PER_PA,
    TURNS,
    XI,
)
from .plant import (
    arm_accel,
    jit,
    offset_contraction,
    slide,
    solve_stress,
    step_with_jacobian,
    stress_tangent,
    temp_rate,
    temp_rate_dT,
)

#: The paper filter's measurement row: z = theta + v.
_H_PAPER = np.array([1.0, 0.0, 0.0, 0.0])
#: Pa per MPa (the snapshot's stress unit).
PA_PER_MPA = 1e6
#: The catch-up rule's constants (:data:`sma_hil.estimation.coupled.CATCH_UP_FIRST` and
#: ``CATCH_UP_MAX_SCALE``; a test holds them equal).
CATCH_UP_FIRST = 4.0
CATCH_UP_MAX_SCALE = 100.0


@jit
def congruence(A: np.ndarray, B: np.ndarray, T: np.ndarray, out: np.ndarray) -> None:
    """out = A B A^T for a symmetric B (n x n), on the upper triangle, mirrored; T is work."""
    n = B.shape[0]
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += A[i, k] * B[k, j]
            T[i, j] = acc
    for i in range(n):
        for j in range(i, n):
            acc = 0.0
            for k in range(n):
                acc += T[i, k] * A[j, k]
            out[i, j] = acc
            out[j, i] = acc


@jit
def joseph(C: np.ndarray, K: np.ndarray, h: np.ndarray, R: float, A: np.ndarray,
           T: np.ndarray, out: np.ndarray) -> None:
    """out = (I - K h) C (I - K h)^T + K R K^T, the covariance after a scalar measurement
    z = h x + v (variance R) taken with the gain K (``sma_hil.estimation.base.joseph``); A
    and T are work arrays."""
    n = C.shape[0]
    for i in range(n):
        for j in range(n):
            A[i, j] = (1.0 if i == j else 0.0) - K[i] * h[j]
    congruence(A, C, T, out)
    for i in range(n):
        for j in range(i, n):
            e = out[i, j] + K[i] * K[j] * R
            out[i, j] = e
            out[j, i] = e


# -- the coupled filter --------------------------------------------------------------------------

@jit
def rebuild(Pm: np.ndarray, S: np.ndarray, theta_rad: float, omega_rad_s: float, temp_C: float,
            off: float) -> None:
    """The plant state at (theta, omega, T) with xi on the memory's branch shifted by ``off``,
    the memory slid to it, in place (``sma_hil.estimation.coupled.rebuild``)."""
    xi_prev = S[XI]
    sigma, xi = 0.0, xi_prev
    for _ in range(MAX_TURNS + 2):
        sigma, xi = solve_stress(Pm, S, theta_rad, temp_C, xi_prev, True, off)
        if not slide(Pm, S, temp_C - sigma / Pm[C_A], temp_C - sigma / Pm[C_M]):
            break
    S[THETA], S[OMEGA], S[SIGMA], S[TEMP], S[XI] = theta_rad, omega_rad_s, sigma, temp_C, xi


@jit
def coupled_tangent(Pm: np.ndarray, W: np.ndarray) -> tuple[float, float, float]:
    """d(sigma)/d(theta, T, xi_offset) in Pa at the estimate, computed once per state."""
    if W[K_TANGENT_OK] == 0.0:
        C = W[CCOV:CCOV + 36].reshape((6, 6))
        t = stress_tangent(Pm, W[CS:CS + STATE_SIZE], W[CY + 3],
                           W[K_SPREAD] * math.sqrt(C[2, 2]))
        W[K_TAN_THETA], W[K_TAN_TEMP], W[K_TAN_OFF] = t
        W[K_TANGENT_OK] = 1.0
    return W[K_TAN_THETA], W[K_TAN_TEMP], W[K_TAN_OFF]


@jit
def coupled_snapshot(Pm: np.ndarray, W: np.ndarray) -> None:
    """The snapshot (the log's /ekf/state fields) into the workspace."""
    C = W[CCOV:CCOV + 36].reshape((6, 6))
    S = W[CS:CS + STATE_SIZE]
    t_th, t_T, t_off = coupled_tangent(Pm, W)
    c0, c2, c3 = t_th / PA_PER_MPA, t_T / PA_PER_MPA, t_off / PA_PER_MPA
    var_sigma = (c0 * (c0 * C[0, 0] + 2.0 * (c2 * C[0, 2] + c3 * C[0, 3]))
                 + c2 * (c2 * C[2, 2] + 2.0 * c3 * C[2, 3]) + c3 * c3 * C[3, 3])
    out = W[CSNAP:CSNAP + 10]
    out[0], out[1], out[2], out[3] = S[THETA], S[OMEGA], S[SIGMA] / PA_PER_MPA, S[TEMP]
    out[4], out[5], out[6], out[7] = C[0, 0], C[1, 1], var_sigma, C[2, 2]
    out[8], out[9] = W[K_INNOVATION], W[K_NIS]


@jit
def coupled_predict(Pm: np.ndarray, W: np.ndarray, volts: float) -> None:
    """The prediction over one sample at ``volts`` (V)."""
    y = W[CY:CY + 6]
    C = W[CCOV:CCOV + 36].reshape((6, 6))
    S = W[CS:CS + STATE_SIZE]
    S1 = W[CS1:CS1 + STATE_SIZE]
    F = W[CF:CF + 16].reshape((4, 4))
    Phi = W[CPHI:CPHI + 36].reshape((6, 6))
    dt = W[K_DT]
    omega, temp, off, dh, bias = y[1], y[2], y[3], y[4], y[5]
    xi = S[XI]
    rise = temp - Pm[T_INF]
    t_th, t_T, t_off = coupled_tangent(Pm, W)
    used = TURNS + 3 * int(S[N_TURNS])   # the state and its memory's turning points
    S1[:used] = S[:used]
    step_with_jacobian(Pm, S1, volts, dt, off, t_th, t_T, t_off, -dh * Pm[A_C] * rise, F,
                       W[CJK:CJK + 16].reshape((4, 4)), W[CTMP4:CTMP4 + 16].reshape((4, 4)))
    # the offset contracts toward the branch's target
    c = offset_contraction(Pm, S, S1) if off != 0.0 else 1.0
    if c != 1.0:
        sigma, xi1 = solve_stress(Pm, S1, S1[THETA], S1[TEMP], S1[XI], True, c * off)
        S1[SIGMA], S1[XI] = sigma, xi1
    used = TURNS + 3 * int(S1[N_TURNS])
    S[:used] = S1[:used]
    W[K_TANGENT_OK] = 0.0
    phi = math.exp(-abs(omega + S[OMEGA]) * 0.5 * dt * W[K_BIAS_PER_RAD])
    y[0], y[1], y[2], y[3], y[5] = S[THETA], S[OMEGA], S[TEMP], c * off, phi * bias
    # Phi = A G: G the heat correction's shear (T += g dh), A the plant's Jacobian on
    # (theta, omega, T, xi_offset) with the heat correction's own slope, the offset's
    # contraction c, h0's error held, the quantisation error's decay phi
    g = W[K_DT_DH] * rise
    Phi[:] = 0.0
    Phi[0:2, 0:4] = F[0:2, :]
    Phi[2, 2] = F[2, 2] + W[K_DT_DH] * dh
    Phi[0, 4], Phi[1, 4], Phi[2, 4] = F[0, 2] * g, F[1, 2] * g, Phi[2, 2] * g
    Phi[3, 3], Phi[4, 4], Phi[5, 5] = c, 1.0, phi
    congruence(Phi, C, W[CTMP6:CTMP6 + 36].reshape((6, 6)), C)
    C[0, 0] += W[K_Q_THETA]
    C[1, 1] += W[K_Q_OMEGA]
    C[2, 2] += W[K_Q_TEMP]
    v33 = C[3, 3] + W[K_Q_XI] * abs(S[XI] - xi)
    if c != 1.0 and v33 < W[K_OFF_FLOOR]:
        v33 = W[K_OFF_FLOOR]
    C[3, 3] = v33
    C[4, 4] += W[K_Q_H0]
    C[5, 5] += (1.0 - phi * phi) * W[K_BIAS_VAR]


@jit
def _behind(W: np.ndarray, inn: float, nis: float) -> bool:
    """The catch-up rule's run of gated samples (``CoupledEKF._behind``)."""
    if not math.isfinite(nis):
        W[K_RUN] = 0.0
        return False
    side = 1.0 if inn > 0.0 else 0.0
    if W[K_RUN] == 0.0 or side != W[K_RUN_SIDE]:
        W[K_RUN], W[K_RUN_SIDE], W[K_RUN_FIRST] = 0.0, side, nis
    W[K_RUN] += 1.0
    after = W[K_CATCH_UP_AFTER]
    return 0 < after <= W[K_RUN] and W[K_RUN_FIRST] <= CATCH_UP_FIRST * W[K_GATE]


@jit
def coupled_update(Pm: np.ndarray, W: np.ndarray, theta_rad: float, measured: bool) -> bool:
    """The correction with the measured angle (``measured`` False: none); True if used."""
    if not measured:
        W[K_INNOVATION] = math.nan
        W[K_NIS] = math.nan
        return False
    y = W[CY:CY + 6]
    C = W[CCOV:CCOV + 36].reshape((6, 6))
    Cn = W[CPHI:CPHI + 36].reshape((6, 6))
    R = W[K_R]
    inn = theta_rad - y[0] - y[5]
    # H = [1, 0, 0, 0, 0, 1]: v = P H^T, S = H P H^T + R
    v = W[CVEC:CVEC + 6]
    for i in range(6):
        v[i] = C[i, 0] + C[i, 5]
    s = v[0] + v[5] + R
    nis = inn * inn / s
    W[K_INNOVATION], W[K_NIS] = inn, nis
    Cu = C
    if not nis <= W[K_GATE]:
        if not _behind(W, inn, nis):
            W[K_REJECTED] += 1.0
            return False
        # behind, not glitched: widen P (at most CATCH_UP_MAX_SCALE) until the innovation is
        # one sigma, then correct with the sample
        k = min((inn * inn - R) / (s - R), CATCH_UP_MAX_SCALE)
        Cu = W[CK6:CK6 + 36].reshape((6, 6))
        for i in range(6):
            v[i] *= k
            for j in range(6):
                Cu[i, j] = k * C[i, j]
        s = v[0] + v[5] + R
        W[K_CATCH_UPS] += 1.0
    # K = P H^T / S, y += K inn, P = P - K S K^T taken as (P H^T) K^T
    gain = W[CVEC + 6:CVEC + 12]
    y_new = W[CVEC + 12:CVEC + 18]
    for i in range(6):
        gain[i] = v[i] / s
        y_new[i] = y[i] + gain[i] * inn
    y_new[4] = max(y_new[4], -Pm[H0])
    for i in range(6):
        for j in range(i, 6):
            e = Cu[i, j] - v[i] * gain[j]
            Cn[i, j] = e
            Cn[j, i] = e
    total = 0.0
    for i in range(6):
        total += y_new[i]
        for j in range(6):
            total += Cn[i, j]
    if not math.isfinite(total):
        W[K_REJECTED] += 1.0
        return False
    W[K_RUN] = 0.0
    y[:] = y_new
    C[:] = Cn
    rebuild(Pm, W[CS:CS + STATE_SIZE], y[0], y[1], y[2], y[3])
    W[K_TANGENT_OK] = 0.0
    return True


@jit
def coupled_set(Pm: np.ndarray, W: np.ndarray) -> None:
    """The carried plant state rebuilt from the coordinates in the workspace."""
    rebuild(Pm, W[CS:CS + STATE_SIZE], W[CY], W[CY + 1], W[CY + 2], W[CY + 3])
    W[K_TANGENT_OK] = 0.0


# -- the paper's filter --------------------------------------------------------------------------

@jit
def paper_predict(Pm: np.ndarray, W: np.ndarray, volts: float) -> None:
    """The paper's prediction (``PaperEKF.predict`` with ``paper_transition``)."""
    x = W[QX:QX + 4]
    C = W[QCOV:QCOV + 16].reshape((4, 4))
    A = W[QA:QA + 16].reshape((4, 4))
    dt = W[Q_DT]
    theta, omega, temp = x[0], x[1], x[3]
    if W[Q_HAS_OLDER] == 0.0:
        W[Q_OLDER_THETA], W[Q_OLDER_OMEGA], W[Q_HAS_OLDER] = theta - dt * omega, omega, 1.0
    theta_older, omega_older = W[Q_OLDER_THETA], W[Q_OLDER_OMEGA]
    W[Q_OLDER_THETA], W[Q_OLDER_OMEGA] = theta, omega
    accel = (omega - omega_older) / dt
    d_theta = (Pm[MGL] * math.sin(theta) - Pm[K_S]) / Pm[I_E]
    d_omega = -Pm[C_DAMP] / Pm[I_E]
    d_sigma = Pm[TORQUE_PER_PA] / Pm[I_E]
    sigma_MPa = (accel - arm_accel(Pm, theta, omega, 0.0)) / d_sigma / PA_PER_MPA
    temp1 = temp + dt * temp_rate(Pm, temp, volts * volts / Pm[R_L0_SQ])
    x[0], x[1], x[2], x[3] = theta + dt * omega, (theta - theta_older) / dt, sigma_MPa, temp1
    scale = -1.0 / (d_sigma * PA_PER_MPA)
    A[:] = 0.0
    A[0, 0], A[0, 1] = 1.0, dt
    A[1, 0] = 1.0 / dt
    A[2, 0], A[2, 1] = d_theta * scale, d_omega * scale
    A[3, 3] = 1.0 + dt * temp_rate_dT(Pm, temp)
    congruence(A, C, W[QTMP:QTMP + 16].reshape((4, 4)), C)
    for i in range(4):
        C[i, i] += W[Q_Q]


@jit
def paper_update(Pm: np.ndarray, W: np.ndarray, theta_rad: float, measured: bool) -> bool:
    """The paper's correction with H = [1, 0, 0, 0]; True if the sample was used."""
    if not measured:
        W[Q_INNOVATION] = math.nan
        W[Q_NIS] = math.nan
        return False
    x = W[QX:QX + 4]
    C = W[QCOV:QCOV + 16].reshape((4, 4))
    inn = theta_rad - x[0]
    s = C[0, 0] + W[Q_R]
    nis = inn * inn / s
    W[Q_INNOVATION], W[Q_NIS] = inn, nis
    if not nis <= W[Q_GATE]:
        W[Q_REJECTED] += 1.0
        return False
    gain = W[QVEC:QVEC + 4]
    for i in range(4):
        gain[i] = C[i, 0] / s
        x[i] += gain[i] * inn
    # P in the Joseph form
    out = W[QOUT:QOUT + 16].reshape((4, 4))
    joseph(C, gain, _H_PAPER, W[Q_R], W[QA:QA + 16].reshape((4, 4)),
           W[QTMP:QTMP + 16].reshape((4, 4)), out)
    C[:] = out
    return True


@jit
def paper_snapshot(W: np.ndarray) -> None:
    """The paper filter's snapshot into its workspace."""
    x = W[QX:QX + 4]
    C = W[QCOV:QCOV + 16].reshape((4, 4))
    out = W[QSNAP:QSNAP + 10]
    out[0], out[1], out[2], out[3] = x[0], x[1], x[2], x[3]
    out[4], out[5], out[6], out[7] = C[0, 0], C[1, 1], C[2, 2], C[3, 3]
    out[8], out[9] = W[Q_INNOVATION], W[Q_NIS]


# -- the entry points from Python: one workspace, its parameters inside ------------------------

@jit
def coupled_predict_w(W: np.ndarray, volts: float) -> None:
    coupled_predict(W[CPM:], W, volts)


@jit
def coupled_update_w(W: np.ndarray, theta_rad: float, measured: bool) -> bool:
    return coupled_update(W[CPM:], W, theta_rad, measured)


@jit
def coupled_snapshot_w(W: np.ndarray) -> None:
    coupled_snapshot(W[CPM:], W)


@jit
def coupled_tangent_w(W: np.ndarray) -> tuple[float, float, float]:
    return coupled_tangent(W[CPM:], W)


@jit
def coupled_set_w(W: np.ndarray) -> None:
    coupled_set(W[CPM:], W)


@jit
def paper_predict_w(W: np.ndarray, volts: float) -> None:
    paper_predict(W[QPM:], W, volts)


@jit
def paper_update_w(W: np.ndarray, theta_rad: float, measured: bool) -> bool:
    return paper_update(W[QPM:], W, theta_rad, measured)


@jit
def coupled_replay_w(W: np.ndarray, volts: np.ndarray, z_rad: np.ndarray,
                     out: np.ndarray) -> None:
    """A recorded run through the coupled filter (``sma_hil.estimation.run_estimator``):
    ``out[k]`` the snapshot after sample k's correction; sample k > 0 predicts with
    ``volts[k-1]`` first; a NaN angle is a predict-only step."""
    Pm = W[CPM:]
    for k in range(z_rad.shape[0]):
        if k:
            coupled_predict(Pm, W, volts[k - 1])
        z = z_rad[k]
        coupled_update(Pm, W, z if z == z else 0.0, z == z)
        coupled_snapshot(Pm, W)
        out[k, :] = W[CSNAP:CSNAP + 10]


@jit
def paper_replay_w(W: np.ndarray, volts: np.ndarray, z_rad: np.ndarray,
                   out: np.ndarray) -> None:
    """:func:`coupled_replay_w` for the paper's filter."""
    Pm = W[QPM:]
    for k in range(z_rad.shape[0]):
        if k:
            paper_predict(Pm, W, volts[k - 1])
        z = z_rad[k]
        paper_update(Pm, W, z if z == z else 0.0, z == z)
        paper_snapshot(W)
        out[k, :] = W[QSNAP:QSNAP + 10]
