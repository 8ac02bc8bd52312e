"""A whole offline run compiled: the plant as truth with its encoder's quantisation and its
disturbances, a filter, the controller (a voltage profile or the PID) and the supervisor (its
clamp, its trips, its heat bound), sample by sample as :func:`sma_hil.runtime.offline.run`
steps them, in one call that does not return to Python per sample.

The order of a sample k is the loop's (:class:`sma_hil.runtime.cycle.ControlCycle`): the
filter's correction with the quantised angle, the supervisor's checks of the estimate, the
controller's voltage from the estimate, the clamp; the figures of the sample; then the truth
over the sample at that voltage (its heat disturbance during it, its rate's kick after), the
filter's prediction and the heat bound's.
"""

from __future__ import annotations

import numpy as np

from .filters import (
    coupled_predict,
    coupled_snapshot,
    coupled_update,
    paper_predict,
    paper_snapshot,
    paper_update,
)
from .layout import (
    C_A,
    C_M,
    CCOV,
    CS,
    CSNAP,
    CY,
    OMEGA,
    QCOV,
    QSNAP,
    QX,
    R_L0_SQ,
    SIGMA,
    STATE_SIZE,
    TEMP,
    TEMP0,
    THETA,
    XI,
)
from .plant import branch_value, jit, step, substeps_for, temp_rate

#: Filters and controllers the kernel runs (the codes of :func:`run`'s ``kind`` arguments).
COUPLED, PAPER = 0, 1
OPEN_LOOP, PID = 0, 1
#: Trip codes (0: none).
TRIPS = ("", "over_temperature", "estimator_divergence")
#: The controller's settings array: kind, kp (V/rad), ki (V/(rad s)), kd (V s/rad),
#: feedforward (V), its V_max (V).
CTL_KIND, CTL_KP, CTL_KI, CTL_KD, CTL_FF, CTL_VMAX = range(6)
#: The supervisor's settings array: V_max (V), T_max (degC), innovation fail count, heat
#: bound on (1) or off (0).
SUP_VMAX, SUP_TMAX, SUP_FAIL, SUP_HEAT = range(4)


@jit
def _solve_quadratic_form(A: np.ndarray, e: np.ndarray, M: np.ndarray, b: np.ndarray) -> float:
    """e^T A^-1 e for a 4x4 ``A`` (Gaussian elimination with partial pivoting on copies in
    the work arrays ``M`` and ``b``)."""
    n = 4
    M[:] = A
    b[:] = e
    for c in range(n):
        best = c
        for r in range(c + 1, n):
            if abs(M[r, c]) > abs(M[best, c]):
                best = r
        if best != c:
            for j in range(n):
                M[c, j], M[best, j] = M[best, j], M[c, j]
            b[c], b[best] = b[best], b[c]
        for r in range(c + 1, n):
            f = M[r, c] / M[c, c]
            for j in range(c, n):
                M[r, j] -= f * M[c, j]
            b[r] -= f * b[c]
    for r in range(n - 1, -1, -1):
        acc = b[r]
        for j in range(r + 1, n):
            acc -= M[r, j] * b[j]
        b[r] = acc / M[r, r]
    total = 0.0
    for i in range(n):
        total += e[i] * b[i]
    return total


@jit
def run(pm_truth: np.ndarray, truth0: np.ndarray, pm_est: np.ndarray, kind: int,
        W: np.ndarray, ctl: np.ndarray, sup: np.ndarray, dt_s: float, count_rad: float,
        zero_rad: float, profile_V: np.ndarray, reference_rad: np.ndarray,
        heat_W_per_m: np.ndarray, kick_rad_s: np.ndarray, truth: np.ndarray,
        estimate: np.ndarray, variance: np.ndarray, nees: np.ndarray, nis: np.ndarray,
        accepted: np.ndarray, volts_out: np.ndarray) -> tuple[int, int]:
    """One scenario of ``len(nees)`` samples; fills the per-sample arrays and returns (trip
    code, longest run of rejected samples). ``W`` is the filter's workspace (``kind``
    :data:`COUPLED` or :data:`PAPER`), ``truth0`` the truth's initial state (not changed)."""
    n = nees.shape[0]
    S = truth0.copy()
    e = np.empty(4)
    M = np.empty((4, 4))
    b = np.empty(4)
    cov = np.empty((4, 4))
    integral = 0.0
    failures = 0
    trip = 0
    longest = 0
    rejected_run = 0
    heat_temp = pm_est[TEMP0]
    heat_n = substeps_for(pm_est, dt_s)
    heat_h = dt_s / heat_n
    for k in range(n):
        z = round((S[THETA] + zero_rad) / count_rad) * count_rad - zero_rad
        if kind == COUPLED:
            ok = coupled_update(pm_est, W, z, True)
            coupled_snapshot(pm_est, W)
            snap = W[CSNAP:CSNAP + 10]
        else:
            ok = paper_update(pm_est, W, z, True)
            paper_snapshot(W)
            snap = W[QSNAP:QSNAP + 10]
        # the supervisor's checks of the estimate (the first cause wins)
        failures = 0 if ok else failures + 1
        if trip == 0:
            if failures >= sup[SUP_FAIL]:
                trip = 2
            elif not snap[3] <= sup[SUP_TMAX]:
                trip = 1
            elif sup[SUP_HEAT] != 0.0 and not heat_temp <= sup[SUP_TMAX]:
                trip = 1
        # the controller on the estimate, then the clamp
        if ctl[CTL_KIND] == PID:
            error = reference_rad[k] - snap[0]
            base = ctl[CTL_FF] + ctl[CTL_KP] * error - ctl[CTL_KD] * snap[1]
            trial = base + ctl[CTL_KI] * (integral + error * dt_s)
            if (trial < ctl[CTL_VMAX] or error < 0) and (trial > 0.0 or error > 0):
                integral += error * dt_s
            u = min(max(base + ctl[CTL_KI] * integral, 0.0), ctl[CTL_VMAX])
        else:
            u = profile_V[k]
        if trip != 0 or not u > 0.0:
            volts = 0.0
        elif u < sup[SUP_VMAX]:
            volts = u
        else:
            volts = sup[SUP_VMAX]
        rejected_run = 0 if ok else rejected_run + 1
        longest = max(longest, rejected_run)
        # the sample's figures
        truth[k, 0], truth[k, 1] = S[THETA], S[OMEGA]
        truth[k, 2], truth[k, 3] = S[SIGMA] / 1e6, S[TEMP]
        for i in range(4):
            estimate[k, i] = snap[i]
            variance[k, i] = snap[4 + i]
        if kind == COUPLED:
            F = W[CS:CS + STATE_SIZE]
            d = F[8]
            tau = S[TEMP] - S[SIGMA] / (pm_est[C_M] if d < 0 else pm_est[C_A])
            on = branch_value(pm_est, F, tau)[0]
            e[0], e[1], e[2] = W[CY] - S[THETA], W[CY + 1] - S[OMEGA], W[CY + 2] - S[TEMP]
            e[3] = W[CY + 3] - (S[XI] - on)
            C = W[CCOV:CCOV + 36].reshape((6, 6))
            for i in range(4):
                for j in range(4):
                    cov[i, j] = C[i, j]
        else:
            e[0], e[1] = W[QX] - S[THETA], W[QX + 1] - S[OMEGA]
            e[2], e[3] = W[QX + 2] - S[SIGMA] / 1e6, W[QX + 3] - S[TEMP]
            C = W[QCOV:QCOV + 16].reshape((4, 4))
            cov[:] = C
        nees[k] = _solve_quadratic_form(cov, e, M, b)
        nis[k] = snap[9]
        accepted[k] = ok
        volts_out[k] = volts
        # the truth over the sample, then the filter's prediction and the heat bound's
        step(pm_truth, S, volts, dt_s, False, 0.0, heat_W_per_m[k])
        kick = kick_rad_s[k]
        if kick != 0.0:
            S[OMEGA] += kick
        if kind == COUPLED:
            coupled_predict(pm_est, W, volts)
        else:
            paper_predict(pm_est, W, volts)
        power = volts * volts / pm_est[R_L0_SQ]
        for _ in range(heat_n):
            heat_temp = heat_temp + heat_h * temp_rate(pm_est, heat_temp, power)
    return trip, longest
