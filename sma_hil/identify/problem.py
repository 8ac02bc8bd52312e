"""The least-squares problem of the identification: the parameters the fit may move, the plant
model run under a log's voltages, residuals in encoder counts, and their evaluation in worker
processes or on the studies' Dask cluster (:func:`parallel`).

The fit runs the model with substeps of :data:`FIT_SUBSTEP_S` (1 ms) rather than the
configuration's 0.5 ms: the arm's stiff mode is still integrated stably (its period is 4 ms)
and the angle differs from the 0.5 ms model's by a fraction of an encoder count
(docs/IDENTIFY.md gives the numbers), at half the cost.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import config, kernel
from ..errors import InputError
from ..plant import model
from .records import Record

#: Integration substep of the fit's model (s); the emulator's is ``plant.max_substep_s``.
FIT_SUBSTEP_S = 0.001
#: The accuracy a temperature must be identified to (degC), and any other parameter (a
#: fraction of its value): wider 95 % intervals are warned about.
TOLERANCE_C = 0.5
TOLERANCE_REL = 0.05


@dataclass(frozen=True)
class Parameter:
    """A parameter the fit may move: its configuration key, unit, bounds from physics, the
    scale the optimiser works in, the spread (its unit, or a fraction of its value where
    ``relative``) beyond which a 95 % half-width means "not identified", and what excites it
    (for the warnings). The accuracy an identification must reach to serve the filter is
    :data:`TOLERANCE_C` for temperatures and :data:`TOLERANCE_REL` of the value otherwise."""

    name: str
    table: str
    key: str
    unit: str
    lower: float
    upper: float
    scale: float
    spread: float
    excited_by: str
    relative: bool = False

    def spread_of(self, value: float) -> float:
        """The plausible spread at ``value`` (relative ones scale with it)."""
        return self.spread * abs(value) if self.relative else self.spread

    def tolerance_of(self, value: float) -> float:
        """The accuracy (its unit) that serves the filter, at ``value``."""
        return TOLERANCE_C if self.unit == "degC" else TOLERANCE_REL * abs(value)


_HEAT = "a heating and a cooling transient"
PARAMETERS: dict[str, Parameter] = {p.name: p for p in (
    Parameter("h0", "heat", "h0_W_per_m2_C", "W/(m^2 degC)", 1.0, 200.0, 1.0, 0.3,
              _HEAT + " (the cooling at 0 V is driven by the convection alone)", True),
    Parameter("h2", "heat", "h2_W_per_m2_C3", "W/(m^2 degC^3)", 0.0, 0.02, 1e-4, 0.5,
              "transients at two temperatures (the convection's T^2 term: ident's two heating "
              "levels)", True),
    Parameter("A_s", "wire", "A_s_C", "degC", -20.0, 150.0, 0.5, 5.0,
              "heating into the transformation (at two powers, to tell it from the heat "
              "balance)"),
    Parameter("A_f", "wire", "A_f_C", "degC", -20.0, 160.0, 0.5, 5.0,
              "heating through the whole transformation (at two powers)"),
    Parameter("M_s", "wire", "M_s_C", "degC", -40.0, 150.0, 0.5, 5.0,
              "cooling from above the transformation into it"),
    Parameter("M_f", "wire", "M_f_C", "degC", -50.0, 140.0, 0.5, 5.0,
              "cooling through the whole transformation"),
    Parameter("k_s", "arm", "k_s_N_m_per_rad", "N m/rad", 1e-3, 1.0, 0.002, 0.3,
              "the full stroke (the spring's torque across it moves the stress, and so the "
              "effective temperatures)", True),
    Parameter("T_inf", "heat", "T_inf_C", "degC", -20.0, 50.0, 0.5, 5.0,
              "long cooling to the room's temperature"),
    Parameter("C_A", "wire", "C_A_Pa_per_C", "Pa/degC", 1e6, 50e6, 0.2e6, 0.3,
              "the transformation at two stresses (another bias load)", True),
    Parameter("C_M", "wire", "C_M_Pa_per_C", "Pa/degC", 1e6, 50e6, 0.2e6, 0.3,
              "the transformation at two stresses (another bias load)", True),
    Parameter("eps_L", "wire", "eps_L", "-", 0.01, 0.1, 5e-4, 0.3,
              "a full stroke", True),
)}
#: The default set (docs/IDENTIFY.md: what the angle alone identifies under ``ident``).
DEFAULT_PARAMS = ("h0", "h2", "A_s", "A_f", "M_s", "M_f", "k_s")
#: Pairs whose difference the fit moves instead of the second one (it must stay > 0).
_WIDTHS = {"A_f": "A_s", "M_s": "M_f"}
#: Each band's ends, (lower, upper): the upper must stay above the lower.
_BANDS = (("A_s", "A_f"), ("M_f", "M_s"))
#: The smallest width of a transformation band the fit allows (degC).
MIN_WIDTH_C = 0.5
#: Finite-difference step of the Jacobian (scaled units).
DIFF_STEP = 1e-3


def parse_params(text: str | None) -> tuple[str, ...]:
    """The parameter names of ``--params NAME,...`` (None: :data:`DEFAULT_PARAMS`)."""
    if text is None:
        return DEFAULT_PARAMS
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise InputError("identify: --params names no parameter")
    for n in names:
        if n not in PARAMETERS:
            raise InputError(f"identify: unknown parameter {n!r} (known: "
                             f"{', '.join(PARAMETERS)})")
    if len(set(names)) != len(names):
        raise InputError("identify: --params names a parameter twice")
    return names


def fit_params(cfg: config.Config, substep_s: float = FIT_SUBSTEP_S) -> config.Config:
    """The configuration the fit's model runs: ``cfg`` with the fit's integration substep."""
    return cfg.replace(plant={"max_substep_s": substep_s})


def simulate_angles(p: model.Params, volts: np.ndarray, dt_s: float, seq: np.ndarray
                    ) -> np.ndarray:
    """The model's angle (rad) at samples ``seq`` from its initial state, ``volts[k]`` applied
    over sample k -> k+1 (``dt_s`` seconds each); on the compiled kernel when it runs."""
    n = int(seq[-1]) + 1
    out = np.empty(n)
    if kernel.compiled():
        from ..kernel import layout
        from ..kernel.plant import simulate_angles as compiled

        compiled(layout.pack_params(p), layout.pack_state(model.initial_state(p)),
                 np.ascontiguousarray(volts[:n], dtype=float), float(dt_s), out)
        return out[seq]
    step = model.step
    s = model.initial_state(p)
    vs = volts.tolist()
    for k in range(n):
        out[k] = s.theta_rad
        s = step(p, s, vs[k], dt_s)
    return out[seq]


class Problem:
    """The least-squares problem: internal coordinates ``u`` (0 at the configured values, one
    unit a parameter's scale; a band's end as its width from the other end when both are
    fitted) to residuals in encoder counts over every log. A band's end fitted without its
    partner is bounded by the partner's configured value in every log (:data:`MIN_WIDTH_C`
    inside it), so neither way can the fit reach an inverted band. The model integrates with
    substeps of ``substep_s`` (None: each log's configuration's)."""

    def __init__(self, records: Sequence[Record], names: Sequence[str],
                 substep_s: float | None = None) -> None:
        self.records = list(records)
        self.names = tuple(names)
        self.substep_s = substep_s
        self.params = [PARAMETERS[n] for n in self.names]
        base = self.records[0].cfg
        self.nominal = np.array([float(getattr(getattr(base, p.table), p.key))
                                 for p in self.params])
        self.width_of = {i: self.names.index(_WIDTHS[n]) for i, n in enumerate(self.names)
                         if _WIDTHS.get(n) in self.names}
        # q = T z (+ nothing): physical values from the internal ones (z: values or widths)
        t = np.eye(len(self.names))
        for i, j in self.width_of.items():
            t[i, j] = 1.0
        self.T = t
        self.z0 = np.linalg.solve(t, self.nominal)
        self.scale = np.array([p.scale for p in self.params])
        lo = np.array([p.lower for p in self.params])
        hi = np.array([p.upper for p in self.params])
        for i in self.width_of:
            lo[i], hi[i] = MIN_WIDTH_C, 80.0
        #: A band's end fitted alone: its index, its fixed partner, and which bound that sets
        #: (0 lower, 1 upper).
        self.held_by: dict[int, tuple[str, int]] = {}
        for low_end, high_end in _BANDS:
            fixed = [self._configured(n) for n in (low_end, high_end)]
            if low_end in self.names and high_end not in self.names:
                i = self.names.index(low_end)
                hi[i] = min(hi[i], min(fixed[1]) - MIN_WIDTH_C)
                self.held_by[i] = (high_end, 1)
            elif high_end in self.names and low_end not in self.names:
                i = self.names.index(high_end)
                lo[i] = max(lo[i], max(fixed[0]) + MIN_WIDTH_C)
                self.held_by[i] = (low_end, 0)
        self.z_lo, self.z_hi = lo, hi
        self.evaluations = 0
        self.samples = sum(len(r.seq) for r in self.records)
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        #: Evaluates residuals of the problem ``key`` at points elsewhere (:func:`parallel`).
        self.spread: Callable[[str, list[np.ndarray]], list[np.ndarray]] | None = None
        self.key = ""

    def _configured(self, name: str) -> list[float]:
        """The parameter's configured value in each log (its unit)."""
        p = PARAMETERS[name]
        return [float(getattr(getattr(r.cfg, p.table), p.key)) for r in self.records]

    def __getstate__(self) -> dict[str, Any]:
        """What a worker process needs: not the spreading, nor the last evaluation."""
        return {**self.__dict__, "spread": None, "_last": None}

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The bounds in internal coordinates."""
        return (self.z_lo - self.z0) / self.scale, (self.z_hi - self.z0) / self.scale

    def values(self, u: np.ndarray) -> np.ndarray:
        """Physical parameter values (their units) at internal ``u``."""
        return self.T @ (self.z0 + self.scale * np.asarray(u))

    def configs(self, u: np.ndarray) -> list[config.Config]:
        """Each log's configuration with the parameters at ``u`` (InputError if invalid)."""
        q = self.values(u)
        out = []
        for r in self.records:
            groups: dict[str, dict[str, Any]] = {}
            for p, v in zip(self.params, q.tolist(), strict=True):
                groups.setdefault(p.table, {})[p.key] = v
            out.append(r.cfg.replace(**groups))
        return out

    def angles(self, u: np.ndarray) -> list[np.ndarray]:
        """The fit's model angle (rad) at each log's encoder samples, parameters at ``u``."""
        self.evaluations += 1
        sub = self.substep_s
        return [simulate_angles(model.Params.from_config(c if sub is None else
                                                         fit_params(c, sub)),
                                r.volts, r.dt_s, r.seq)
                for c, r in zip(self.configs(u), self.records, strict=True)]

    def residuals(self, u: np.ndarray) -> np.ndarray:
        """Model minus encoder, in counts, every log's samples in turn."""
        out = np.concatenate([(a - r.theta_rad) / r.rad_per_count
                              for a, r in zip(self.angles(u), self.records, strict=True)])
        self._last = (np.array(u, dtype=float), out)
        return out

    def many(self, points: Sequence[np.ndarray]) -> list[np.ndarray]:
        """:meth:`residuals` at each of ``points``, in the pool's processes when there is
        one (:func:`parallel`)."""
        if self.spread is None or len(points) < 2:
            return [self.residuals(u) for u in points]
        self.evaluations += len(points)
        return self.spread(self.key, list(points))

    def jacobian(self, u: np.ndarray) -> np.ndarray:
        """Forward differences of :meth:`residuals` at ``u`` (counts per internal unit),
        steps of :data:`DIFF_STEP` (times |u| beyond 1), backwards at an upper bound."""
        last = self._last
        r = last[1] if last is not None and np.array_equal(last[0], u) else self.residuals(u)
        _, hi = self.bounds
        steps = DIFF_STEP * np.maximum(1.0, np.abs(u))
        steps = np.where(u + steps > hi, -steps, steps)
        points = [u + h * e for h, e in zip(steps.tolist(), np.eye(len(u)), strict=True)]
        cols = self.many(points)
        self._last = (np.array(u, dtype=float), r)
        return np.column_stack([(c - r) / h for c, h in zip(cols, steps.tolist(), strict=True)])


#: The problems a pool's worker process holds, by key (set by its initializer).
_WORKER_PROBLEMS: dict[str, Problem] = {}


def _init_worker(problems: dict[str, Problem]) -> None:
    # Ctrl-C is the parent's to handle (it ends the pool); a worker forked inside the CLI's
    # raising handlers would otherwise die with a traceback of its own
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _WORKER_PROBLEMS.update(problems)


def _pooled_residuals(task: tuple[str, np.ndarray]) -> np.ndarray:
    key, u = task
    return _WORKER_PROBLEMS[key].residuals(u)


def _residuals_on(problem: Problem, u: np.ndarray) -> np.ndarray:
    return problem.residuals(u)


@contextlib.contextmanager
def parallel(problems: dict[str, Problem], jobs: int,
             scheduler: str | None = None) -> Iterator[str]:
    """Within the block, ``problems`` evaluate their finite differences, screening and checks
    in ``jobs`` local worker processes (1: in this one), or on the workers of the
    dask.distributed ``scheduler`` (the studies', :func:`sma_hil.studies.cluster.connect`), each
    holding the problems once. Yields where, in words."""
    if scheduler is not None:
        from ..studies import cluster

        with cluster.connect(scheduler) as (client, what):
            held = client.scatter(problems, broadcast=True)

            def on_cluster(key: str, points: list[np.ndarray]) -> list[np.ndarray]:
                futures = client.map(_residuals_on, [held[key]] * len(points), points,
                                     pure=False)
                return list(client.gather(futures))

            with _spread(problems, on_cluster):
                yield what
        return
    if jobs <= 1:
        yield "this process"
        return
    # fork: the workers inherit the problems (and a script that calls fit() needs no
    # __main__ guard); elsewhere the platform's default
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork") if "fork" in methods else None
    with ProcessPoolExecutor(jobs, mp_context=ctx, initializer=_init_worker,
                             initargs=(problems,)) as pool:

        def on_pool(key: str, points: list[np.ndarray]) -> list[np.ndarray]:
            return list(pool.map(_pooled_residuals, [(key, u) for u in points]))

        with _spread(problems, on_pool):
            yield f"{jobs} local worker processes"


@contextlib.contextmanager
def _spread(problems: dict[str, Problem],
            evaluate: Callable[[str, list[np.ndarray]], list[np.ndarray]]) -> Iterator[None]:
    for key, pr in problems.items():
        pr.spread, pr.key = evaluate, key
    try:
        yield
    finally:
        for pr in problems.values():
            pr.spread = None
