"""The fit: :func:`scipy.optimize.least_squares` moves the chosen parameters, within bounds
from physics, until the simulated angle matches the encoder's, from several starts (the
configured values, then the best of a seeded Latin hypercube), polished with the logs' own
model; its :class:`Fit` carries the estimates, their intervals and the verdicts
(:mod:`sma_hil.identify.uncertainty`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import optimize, stats  # type: ignore[import-untyped]

from ..errors import InputError
from .problem import DEFAULT_PARAMS, FIT_SUBSTEP_S, MIN_WIDTH_C, PARAMETERS, Problem, parallel
from .records import Record
from .uncertainty import SAME_MINIMUM_SCALES, covariance, judge, profile_check

#: How far from the configured value the extra starts lie, in scales (at most).
_START_SPAN = 4.0
#: Screening: candidate starts evaluated per full start.
_SCREEN_PER_START = 4
#: The starts' tolerance on the step (scaled units): the polish takes it from there.
COARSE_XTOL = 1e-3


#: A start has reached the best one's minimum when its cost is within this fraction of the
#: best's and its every coordinate within :data:`SAME_MINIMUM_SCALES` scales of the best's.
REACHED_COST = 1e-3


class _Reached(Exception):
    """A start got to the best start's minimum (:func:`_until_reached`)."""

    def __init__(self, u: np.ndarray, cost: float) -> None:
        super().__init__("reached")
        self.u, self.cost = u, cost


def _until_reached(problem: Problem, best: Any) -> Callable[[np.ndarray], np.ndarray]:
    """:meth:`Problem.residuals` that ends a further start (raising :class:`_Reached`) once it
    evaluates a point of the best start's minimum: it would only refine what the best holds."""
    target = best.cost * (1.0 + REACHED_COST)

    def fun(u: np.ndarray) -> np.ndarray:
        r = problem.residuals(u)
        cost = 0.5 * float(r @ r)
        if cost <= target and np.max(np.abs(u - best.x)) <= SAME_MINIMUM_SCALES:
            raise _Reached(np.array(u, dtype=float), cost)
        return r

    return fun


@dataclass
class Start:
    """One least-squares run: where it started (internal coordinates), where it ended, its
    cost (half the sum of squared residuals, counts^2), evaluations and wall time (s)."""

    u0: np.ndarray
    u: np.ndarray
    cost: float
    evaluations: int
    seconds: float
    status: str


@dataclass
class Fit:
    """The identification's result (units: each parameter's, residuals in counts)."""

    names: tuple[str, ...]
    nominal: np.ndarray
    value: np.ndarray
    std: np.ndarray
    low: np.ndarray
    high: np.ndarray
    corr: np.ndarray
    singular_values: np.ndarray
    rms_counts: float
    quantisation_rms_counts: float
    samples: int
    correlation_length_samples: int
    profile_ratio: np.ndarray
    starts: list[Start]
    polish: Start | None
    #: The Jacobian at the optimum (counts per internal unit), the residuals there (counts)
    #: and d(parameters)/d(internal coordinates): what the intervals were computed from.
    jacobian: np.ndarray
    residuals: np.ndarray
    dq_du: np.ndarray
    warnings: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    not_identified: list[str] = field(default_factory=list)

    def figures(self) -> dict[str, Any]:
        """Everything as plain JSON values (``--json``): a non-finite number (an unseen
        parameter's infinite std and interval ends, a profile ratio not computed) is None,
        JSON's null, so that any strict JSON parser reads the output."""
        return finite_or_none({
            "parameters": {n: {"unit": PARAMETERS[n].unit, "table": PARAMETERS[n].table,
                               "key": PARAMETERS[n].key, "nominal": float(self.nominal[i]),
                               "value": float(self.value[i]), "std": float(self.std[i]),
                               "ci95": [float(self.low[i]), float(self.high[i])],
                               "profile_ratio": [float(x) for x in self.profile_ratio[i]]}
                           for i, n in enumerate(self.names)},
            "correlation": [[float(x) for x in row] for row in self.corr],
            "singular_values": [float(x) for x in self.singular_values],
            "residual_rms_counts": self.rms_counts,
            "quantisation_rms_counts": self.quantisation_rms_counts,
            "samples": self.samples,
            "correlation_length_samples": self.correlation_length_samples,
            "starts": [{"u0": [float(x) for x in s.u0], "cost": s.cost,
                        "evaluations": s.evaluations, "seconds": s.seconds,
                        "status": s.status} for s in self.starts],
            "polish": None if self.polish is None else {
                "cost": self.polish.cost, "evaluations": self.polish.evaluations,
                "seconds": self.polish.seconds},
            "warnings": self.warnings, "notes": self.notes,
            "not_identified": self.not_identified,
        })


def finite_or_none(value: Any) -> Any:
    """``value`` (nested dicts, lists and numbers) with every non-finite float as None."""
    if isinstance(value, dict):
        return {k: finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list):
        return [finite_or_none(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _start_points(problem: Problem, starts: int, seed: int) -> list[np.ndarray]:
    """The configured values, then the best of a seeded Latin hypercube of candidates within
    :data:`_START_SPAN` scales (inside the bounds), screened by one evaluation each."""
    lo, hi = problem.bounds
    k = len(problem.names)
    points = [np.clip(np.zeros(k), lo, hi)]
    if starts <= 1:
        return points
    rng = np.random.default_rng(seed)
    m = (starts - 1) * _SCREEN_PER_START
    cube = (np.argsort(rng.random((k, m)), axis=1).T + rng.random((m, k))) / m
    span_lo, span_hi = np.maximum(lo, -_START_SPAN), np.minimum(hi, _START_SPAN)
    candidates = span_lo + cube * (span_hi - span_lo)
    try:
        costs = [float(r @ r) for r in problem.many(list(candidates))]
    except InputError:                # an impossible combination (a band inverted): skip it
        costs = []
        for c in candidates:
            try:
                r = problem.residuals(c)
                costs.append(float(r @ r))
            except InputError:
                costs.append(math.inf)
    best = np.argsort(costs)[:starts - 1]
    return points + [candidates[i] for i in best if math.isfinite(costs[i])]


def fit(records: Sequence[Record], names: Sequence[str] = DEFAULT_PARAMS, *, starts: int = 3,
        seed: int = 0, coarse_substep_s: float = FIT_SUBSTEP_S, jobs: int = 1,
        scheduler: str | None = None, report: Callable[[str], None] | None = None) -> Fit:
    """Identify ``names`` from ``records`` (:class:`Fit`); the logs' excitation is the
    caller's to check first (:func:`check_excitation`). ``report`` hears progress lines.

    The starts run the model at ``coarse_substep_s`` (when that is coarser than the logs'
    own); the best is then polished, and its Jacobian and intervals taken, with the logs' own
    model (their configuration's substep, the emulator's). ``jobs`` worker processes, or the
    workers of a dask.distributed ``scheduler``, evaluate the finite differences (the result
    does not depend on where)."""
    exact = Problem(records, names, None)
    own = min(r.cfg.plant.max_substep_s for r in records)
    coarse = Problem(records, names, coarse_substep_s) if coarse_substep_s > own else exact
    say = report or (lambda line: None)
    with parallel({"exact": exact, "coarse": coarse}, jobs, scheduler) as where:
        say(f"evaluating in {where}")
        return _fit(exact, coarse, starts, seed, say)


def _fit(exact: Problem, coarse: Problem, starts: int, seed: int,
         say: Callable[[str], None]) -> Fit:
    names = exact.names
    lo, hi = exact.bounds
    runs: list[Start] = []
    best: Any = None
    for i, u0 in enumerate(_start_points(coarse, starts, seed)):
        before, t0 = coarse.evaluations, time.perf_counter()
        fun = coarse.residuals if best is None else _until_reached(coarse, best)
        try:
            res = optimize.least_squares(fun, u0, jac=coarse.jacobian, bounds=(lo, hi),
                                         method="trf", x_scale=1.0, xtol=COARSE_XTOL,
                                         ftol=1e-6, max_nfev=12 * len(names))
            u_end, cost, status = res.x, float(res.cost), str(res.message)
        except _Reached as stop:
            u_end, cost, status = stop.u, stop.cost, "reached the best start's minimum"
            res = None
        runs.append(Start(u0, u_end, cost, coarse.evaluations - before,
                          time.perf_counter() - t0, status))
        say(f"start {i + 1}: cost {cost:.6g} counts^2 after {runs[-1].evaluations} "
            f"evaluations, {runs[-1].seconds:.1f} s")
        if res is not None and (best is None or res.cost < best.cost):
            best = res
    if coarse is not exact:
        before, t0 = exact.evaluations, time.perf_counter()
        u_coarse = np.clip(best.x, lo, hi)
        best = optimize.least_squares(exact.residuals, u_coarse, jac=exact.jacobian,
                                      bounds=(lo, hi), method="trf", x_scale=1.0, xtol=1e-6,
                                      ftol=1e-8, max_nfev=6 * len(names))
        polish = Start(u_coarse, best.x,
                       float(best.cost), exact.evaluations - before,
                       time.perf_counter() - t0, "polish: " + str(best.message))
        say(f"polished with the logs' own model: cost {best.cost:.6g} counts^2 after "
            f"{polish.evaluations} evaluations, {polish.seconds:.1f} s")
    else:
        polish = None
    u, r, jac = best.x, best.fun, np.asarray(best.jac)
    c = covariance(exact, jac, r)
    value = exact.values(u)
    zq = float(stats.norm.ppf(0.975))
    ratio = profile_check(exact, u, r, jac, c.cov_u, zq)
    out = Fit(tuple(names), exact.nominal, value, c.std, value - zq * c.std,
              value + zq * c.std, c.corr, c.singular_values, float(math.sqrt(np.mean(r * r))),
              1.0 / math.sqrt(12.0), exact.samples, c.bandwidth, ratio, runs, polish, jac, r,
              c.dq_du)
    judge(out, runs)
    for i, (partner, side) in exact.held_by.items():
        if math.isclose(u[i], exact.bounds[side][i], abs_tol=1e-6):
            p = PARAMETERS[names[i]]
            out.warnings.append(
                f"{p.name} ended at its band's limit, {value[i]:.6g} {p.unit} ({MIN_WIDTH_C} "
                f"degC from {partner}, which is not fitted): the logs put it beyond "
                f"{partner}'s configured value; fit {partner} with it")
    return out
