"""What the fit is worth: per parameter its standard error and 95 % interval from the
Jacobian at the optimum with a covariance that allows for correlated residuals (the encoder's
quantisation error is constant while the arm rests: a Bartlett-weighted sandwich over the
residuals' correlation length), and a check of that interval against the model itself (the
cost at the interval's ends along the profile direction against the linearisation's).
Globally: the residual's RMS in counts against the quantisation's own (one count / sqrt(12)),
the scaled Jacobian's singular values and the parameters' correlations, with a warning and the
input that would separate them for every pair correlated beyond :data:`CORRELATION_WARN`; a
parameter whose interval is wider than its plausible spread
(:attr:`sma_hil.identify.problem.Parameter.spread`) is not identified (:func:`judge`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from .problem import PARAMETERS, Problem

if TYPE_CHECKING:
    from .fit import Fit, Start

#: |correlation| above which a pair is reported as not separately identified.
CORRELATION_WARN = 0.95
#: A start that ended farther than this (scales, in any coordinate) from the best one ended
#: at another point.
SAME_MINIMUM_SCALES = 1.0

def correlation_length(r: np.ndarray) -> int:
    """The residuals' correlation length in samples: the first lag at which their
    autocorrelation falls below 0.05 (at least 1, at most a quarter of them)."""
    x = r - r.mean()
    n = len(x)
    if n < 8 or not np.any(x):
        return 1
    f = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[:n]
    acf /= acf[0]
    below = np.flatnonzero(acf < 0.05)
    return int(min(max(below[0] if below.size else n, 1), n // 4))


def sandwich_covariance(jac: np.ndarray, r: np.ndarray, bandwidth: int) -> np.ndarray:
    """Covariance of least-squares estimates with correlated residuals: (J'J)^-1 Omega
    (J'J)^-1, Omega the Bartlett-weighted sum of the scores' autocovariances up to
    ``bandwidth`` lags (Newey-West), computed by FFT."""
    scores = jac * r[:, None]
    n, k = scores.shape
    size = 1 << int(math.ceil(math.log2(2 * n)))
    f = np.fft.rfft(scores, size, axis=0)
    omega = np.empty((k, k))
    lags = np.arange(bandwidth + 1)
    w = 1.0 - lags / (bandwidth + 1.0)
    for i in range(k):
        cross = np.fft.irfft(f[:, i:i + 1] * np.conj(f), size, axis=0)   # sum_t s_i(t+l) s_j(t)
        pos = cross[:bandwidth + 1]
        neg = cross[::-1][:bandwidth]            # lags -1 .. -bandwidth
        omega[i] = w @ pos + w[1:] @ neg
    omega = 0.5 * (omega + omega.T)
    a_inv = np.linalg.pinv(jac.T @ jac)
    return a_inv @ omega @ a_inv


@dataclass(frozen=True)
class Covariance:
    """The fit's uncertainty at a point (:func:`covariance`)."""

    #: The residuals' correlation length, the sandwich's bandwidth (samples).
    bandwidth: int
    #: Covariance of the internal coordinates (internal units^2).
    cov_u: np.ndarray
    #: d(parameters)/d(internal coordinates) (each parameter's unit per internal unit).
    dq_du: np.ndarray
    #: Covariance of the parameters (products of their units).
    cov: np.ndarray
    #: Standard errors (each parameter's unit; infinite for a parameter the residuals do not
    #: see, :func:`unseen`).
    std: np.ndarray
    #: Correlations (dimensionless; 0 with an unseen parameter).
    corr: np.ndarray
    #: The Jacobian over the parameters, each in its scale (counts per scale).
    jac_scaled: np.ndarray
    #: Its singular values (counts per scale).
    singular_values: np.ndarray


def covariance(problem: Problem, jac: np.ndarray, r: np.ndarray) -> Covariance:
    """The parameters' covariance, standard errors, correlations and scaled Jacobian from the
    Jacobian ``jac`` of the residuals (counts per internal unit of ``problem``) and the
    residuals ``r`` (counts) at a point: the sandwich (:func:`sandwich_covariance`) over the
    residuals' correlation length (:func:`correlation_length`), carried to the parameters'
    units through ``problem``'s parametrisation (a band's width to its end). What
    :func:`fit` reports at its optimum."""
    bandwidth = correlation_length(r)
    cov_u = sandwich_covariance(jac, r, bandwidth)
    tq = problem.T * problem.scale[None, :]
    cov = tq @ cov_u @ tq.T
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    unit = np.array([p.scale for p in problem.params])
    jac_scaled = jac @ np.linalg.inv(tq) * unit[None, :]
    std[unseen(jac_scaled)] = math.inf
    safe = np.where(std > 0, std, 1.0)
    corr = cov / np.outer(safe, safe)
    return Covariance(bandwidth, cov_u, tq, cov, std, corr, jac_scaled,
                      np.linalg.svd(jac_scaled, compute_uv=False))


def unseen(jac_q: np.ndarray) -> np.ndarray:
    """Which parameters the residuals do not see (a bool per column of ``jac_q``, the
    Jacobian over the parameters, each in its scale): those with a component along its null
    space (singular values at most 1e-9 of the largest). Their interval is infinite, where a
    covariance from a pseudo-inverse would put 0."""
    k = jac_q.shape[1]
    _, sv, vt = np.linalg.svd(jac_q, full_matrices=False)
    if vt.shape[0] < k:                  # fewer samples than parameters
        vt = np.linalg.svd(np.vstack((jac_q, np.zeros((k - vt.shape[0], k)))))[2]
        sv = np.concatenate((sv, np.zeros(k - len(sv))))
    full = np.zeros(k)
    full[:len(sv)] = sv
    if not full.max() > 0:
        return np.ones(k, dtype=bool)
    return np.linalg.norm(vt[full <= 1e-9 * full.max()], axis=0) > 1e-3


def profile_check(problem: Problem, u: np.ndarray, r: np.ndarray, jac: np.ndarray,
                   cov_u: np.ndarray, zq: float) -> np.ndarray:
    """For each parameter, the model's own cost increase at the interval's two ends, along
    the direction in which the others follow it (cov[:, i] / cov[i, i]), over the increase the
    linearisation predicts: near 1 where the Jacobian's interval is the model's."""
    lo, hi = problem.bounds
    base = float(r @ r)
    out = np.full((len(u), 2), math.nan)
    where, points, predicted = [], [], []
    for i in range(len(u)):
        if not cov_u[i, i] > 0:
            continue
        d = cov_u[:, i] / math.sqrt(cov_u[i, i]) * zq
        change = float((jac @ d) @ (jac @ d))
        for j, sign in enumerate((-1.0, 1.0)):
            end = u + sign * d
            if change > 0 and np.all(end >= lo) and np.all(end <= hi):
                where.append((i, j))
                points.append(end)
                predicted.append(change)
    try:
        ends = problem.many(points)
    except InputError:                  # an end past a physical limit (a band inverted)
        return out
    for (i, j), rr, change in zip(where, ends, predicted, strict=True):
        out[i, j] = (float(rr @ rr) - base) / change
    return out


def judge(f: Fit, runs: list[Start]) -> None:
    """The verdicts: parameters not identified at all (an interval wider than their plausible
    spread, or unseen), identified too loosely to serve the filter (beyond their tolerance),
    and for those the correlated partners and the input that would separate them; residual
    against quantisation; starts that ended elsewhere; intervals the model's own cost
    disagrees with. Pairs correlated beyond :data:`CORRELATION_WARN` whose intervals are
    within tolerance are noted, not warned about (this input separates them)."""
    names = f.names
    loose = []
    for i, n in enumerate(names):
        p = PARAMETERS[n]
        half = 1.96 * f.std[i]
        if not math.isfinite(half) or half > p.spread_of(f.value[i]):
            f.not_identified.append(n)
        elif half > p.tolerance_of(f.value[i]):
            loose.append(n)
            f.warnings.append(f"{n} is identified only to +-{half:.3g} {p.unit} (95 %): "
                              f"{n} is excited by {p.excited_by}")
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            c = f.corr[i, j]
            if not abs(c) > CORRELATION_WARN:
                continue
            a, b = PARAMETERS[names[i]], PARAMETERS[names[j]]
            if {a.name, b.name} & set(loose + f.not_identified):
                f.warnings.append(
                    f"{a.name} and {b.name} correlate at {c:+.3f}: this input does not tell "
                    f"them apart; an input with more of {a.excited_by} ({a.name}) or of "
                    f"{b.excited_by} ({b.name}) separates them")
            else:
                f.notes.append(f"{a.name} and {b.name} correlate at {c:+.3f}, both within "
                               "tolerance: this input separates them")
    if f.rms_counts > 2.0 * f.quantisation_rms_counts:
        f.warnings.append(
            f"the residual ({f.rms_counts:.3f} counts RMS) is "
            f"{f.rms_counts / f.quantisation_rms_counts:.1f}x the encoder's quantisation: "
            "the model does not explain the angle to its resolution (another parameter is "
            "off, or the rig does something the model does not): the intervals "
            "assume the model is right")
    best = min(runs, key=lambda s: s.cost)
    for k, s in enumerate(runs):
        if s.cost > best.cost * 1.01 + 1.0:
            f.warnings.append(f"start {k + 1} ended at a cost {s.cost / best.cost:.3g}x the "
                              "best's: the fit has other local minima; the best is reported")
        elif np.max(np.abs(s.u - best.u)) > SAME_MINIMUM_SCALES:
            f.warnings.append(f"start {k + 1} ended at another point of about the best's cost: "
                              "the logs do not single out one set of parameters")
    for i, n in enumerate(names):
        ratio = f.profile_ratio[i]
        if np.any(np.isfinite(ratio)) and np.nanmax(np.abs(ratio - 1.0)) > 0.5:
            f.warnings.append(
                f"{n}: the model's cost at the interval's ends is {np.nanmin(ratio):.2f}-"
                f"{np.nanmax(ratio):.2f}x the linearisation's: the interval is approximate")
