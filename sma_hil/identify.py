"""``sma-hil identify``: fit the plant's parameters to a rig's logs (docs/IDENTIFY.md).

From each log it takes the commanded voltage per sample (/rig/command ``duty`` by ``seq``, at
the resolution of the PWM_CMD frame that carried it, as effective volts; a sample without a
command holds the one before, as the rig's PWM stage does) and the
encoder's angle (/rig/encoder ``theta_rad`` by ``seq``). The plant model
(:func:`sma_hil.plant.model.step`, the emulator's own physics) is run from its initial state under
those voltages, and :func:`scipy.optimize.least_squares` moves the chosen parameters, within
bounds from physics, until the simulated angle matches the encoder's, from several starts.

The fit runs the model with substeps of :data:`FIT_SUBSTEP_S` (1 ms) rather than the
configuration's 0.5 ms: the arm's stiff mode is still integrated stably (its period is 4 ms)
and the angle differs from the 0.5 ms model's by a fraction of an encoder count
(docs/IDENTIFY.md gives the numbers), at half the cost.

What it reports per parameter: the estimate, its standard error and 95 % interval from the
Jacobian at the optimum with a covariance that allows for correlated residuals (the encoder's
quantisation error is constant while the arm rests: a Bartlett-weighted sandwich over the
residuals' correlation length), and a check of that interval against the model itself (the
cost at the interval's ends along the profile direction against the linearisation's).
Globally: the residual's RMS in counts against the quantisation's own (one count / sqrt(12)),
the scaled Jacobian's singular values and the parameters' correlations, with a warning and the
input that would separate them for every pair correlated beyond :data:`CORRELATION_WARN`.

A log in which the wire never transforms carries nothing of the transformation temperatures,
and the heat balance only through the thermal stress (a fraction of a count a degree): such a
log is refused before any fit (:data:`EXIT_NOT_IDENTIFIABLE`), as is a fit whose interval for
an asked parameter is wider than that parameter's plausible spread (:attr:`Parameter.spread`).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import math
import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from scipy import optimize, stats  # type: ignore[import-untyped]

from . import __version__, config, outputs
from .errors import InputError
from .plant import model

#: Exit code of a log (or logs) that cannot identify the asked parameters: nothing written.
EXIT_NOT_IDENTIFIABLE = 5
#: Integration substep of the fit's model (s); the emulator's is ``plant.max_substep_s``.
FIT_SUBSTEP_S = 0.001
#: |correlation| above which a pair is reported as not separately identified.
CORRELATION_WARN = 0.95
#: A heating transformation shows as the angle rising this fraction of the full stroke
#: (eps_L l0 / r_p, about 1.34 rad) above its start; a cooling one as its falling back as much.
STROKE_FRACTION = 0.05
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
_MIN_WIDTH_C = 0.5
#: How far from the configured value the extra starts lie, in scales (at most).
_START_SPAN = 4.0
#: Screening: candidate starts evaluated per full start.
_SCREEN_PER_START = 4
#: The starts' tolerance on the step (scaled units): the polish takes it from there.
COARSE_XTOL = 1e-3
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


@dataclass
class Record:
    """One log's data for the fit: its configuration, sample time (s), the voltage applied
    over each sample k -> k+1 (V), and the encoder's samples (seq, angle in rad)."""

    path: Path
    sha256: str
    cfg: config.Config
    dt_s: float
    volts: np.ndarray
    seq: np.ndarray
    theta_rad: np.ndarray

    @property
    def rad_per_count(self) -> float:
        """One encoder count (rad)."""
        return 2.0 * math.pi / self.cfg.encoder.counts_per_rev

    @property
    def duration_s(self) -> float:
        """From the first encoder sample to the last (s)."""
        return float(self.seq[-1] - self.seq[0]) * self.dt_s


def _applied_volts(cfg: config.Config, duty: np.ndarray) -> np.ndarray:
    """The effective voltage the rig applies over each sample (V): the commanded duty as the
    PWM_CMD frame carries it (the DBC's resolution), held where a sample has no command."""
    from .rig import protocol

    codec = protocol.load()["PWM_CMD"]
    p = model.Params.from_config(cfg)
    applied: dict[float, float] = {}
    out = np.empty(len(duty))
    held = 0.0
    for k, d in enumerate(duty.tolist()):
        if d == d:
            if d not in applied:
                frame = codec.decode(codec.encode({"duty": min(max(d, 0.0), 1.0), "enable": 1,
                                                   "answers_seq": 0}))
                assert not isinstance(frame, protocol.Rejected), "a frame we encoded"
                applied[d] = model.duty_to_volts(p, float(frame.values["duty"]))
            held = applied[d]
        out[k] = held
    return out


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_record(path: str | Path) -> Record:
    """Read one log for the fit; :class:`InputError` (one line) for a file that is not an
    sma-hil log, carries no configuration, or has no encoder sample or no command."""
    from .log import reader

    log = reader.read_log(path)
    where = f"identify: {log.path}"
    text = log.metadata.get("config")
    if not text:
        raise InputError(f"{where}: the log carries no configuration")
    try:
        cfg = config.loads(text, drop_retired=True)
    except config.ConfigError as exc:
        raise InputError(f"{where}: its configuration does not load: {exc}") from None
    enc, cmd = log.series["/rig/encoder"], log.series["/rig/command"]
    if len(enc) == 0:
        raise InputError(f"{where}: no /rig/encoder samples: nothing to fit the angle to")
    if len(cmd) == 0:
        raise InputError(f"{where}: no /rig/command messages: the voltage is unknown")
    seq = enc["seq"].astype(np.int64)
    order = np.argsort(seq, kind="stable")
    seq, theta = seq[order], enc["theta_rad"][order]
    keep = np.concatenate(([True], np.diff(seq) > 0))
    seq, theta = seq[keep], theta[keep]
    if seq[0] < 0 or not np.all(np.isfinite(theta)):
        raise InputError(f"{where}: /rig/encoder has negative seqs or non-finite angles")
    n = int(seq[-1]) + 1
    duty = np.full(n, np.nan)
    for k, d in zip(cmd["seq"][::-1].tolist(), cmd["duty"][::-1].tolist(), strict=True):
        if 0 <= k < n and math.isfinite(d):
            duty[k] = d         # reversed: the first command of a seq wins, as on the rig
    volts = _applied_volts(cfg, duty)
    if log.recovery is not None:
        print(f"sma-hil identify: warning: {log.path}: {log.recovery.describe()}",
              file=sys.stderr)
    return Record(log.path, _sha256(log.path), cfg, 1.0 / cfg.loop.rate_Hz, volts, seq, theta)


@dataclass(frozen=True)
class Excitation:
    """What a log's angle shows of the transformations: the rise above its first sample and
    the fall back from its highest (rad), against the full stroke eps_L l0 / r_p."""

    rise_rad: float
    fall_rad: float
    full_stroke_rad: float

    @property
    def heated(self) -> bool:
        """The wire transformed on heating (a rise of :data:`STROKE_FRACTION` of the stroke)."""
        return self.rise_rad >= STROKE_FRACTION * self.full_stroke_rad

    @property
    def cooled(self) -> bool:
        """It transformed back on cooling, after the rise."""
        return self.heated and self.fall_rad >= STROKE_FRACTION * self.full_stroke_rad


def excitation(rec: Record) -> Excitation:
    """How far the log's angle shows each transformation (from the encoder alone)."""
    th = rec.theta_rad
    top = int(np.argmax(th))
    stroke = rec.cfg.wire.eps_L * rec.cfg.wire.l0_m / rec.cfg.arm.r_p_m
    return Excitation(float(th[top] - th[0]), float(th[top] - np.min(th[top:])), stroke)


#: Parameters that need a heating transformation in the logs; the rest need a cooling one too.
_NEED_HEATING = frozenset({"h0", "h2", "A_s", "A_f", "k_s", "C_A", "eps_L", "T_inf"})


def check_excitation(records: Sequence[Record], names: Sequence[str]) -> str | None:
    """Why the logs cannot identify ``names`` (None when they can): the wire must transform on
    heating in at least one log, and back on cooling for the cooling transformation's."""
    ex = [excitation(r) for r in records]
    if not any(e.heated for e in ex):
        rise = max(e.rise_rad for e in ex)
        return (f"the wire never transformed: the angle rose at most {rise:.4f} rad "
                f"({rise / records[0].rad_per_count:.0f} counts) above its start, where a "
                f"transformation moves it up to {ex[0].full_stroke_rad:.2f} rad; the log "
                "carries nothing of the transformation temperatures and the heat balance only "
                "through the thermal stress. Log an input that heats the wire through its "
                "transformation and lets it cool: the ident profile (docs/IDENTIFY.md)")
    cooling = [n for n in names if n not in _NEED_HEATING]
    if cooling and not any(e.cooled for e in ex):
        return (f"the wire transformed on heating but never back on cooling, so "
                f"{', '.join(cooling)} are not identified: log 0 V after the heating until the "
                "arm is down again (the ident profile), or leave them out of --params")
    return None


def fit_params(cfg: config.Config, substep_s: float = FIT_SUBSTEP_S) -> config.Config:
    """The configuration the fit's model runs: ``cfg`` with the fit's integration substep."""
    return cfg.replace(plant={"max_substep_s": substep_s})


def simulate_angles(p: model.Params, volts: np.ndarray, dt_s: float, seq: np.ndarray
                    ) -> np.ndarray:
    """The model's angle (rad) at samples ``seq`` from its initial state, ``volts[k]`` applied
    over sample k -> k+1 (``dt_s`` seconds each)."""
    n = int(seq[-1]) + 1
    out = np.empty(n)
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
    partner is bounded by the partner's configured value in every log (:data:`_MIN_WIDTH_C`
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
            lo[i], hi[i] = _MIN_WIDTH_C, 80.0
        #: A band's end fitted alone: its index, its fixed partner, and which bound that sets
        #: (0 lower, 1 upper).
        self.held_by: dict[int, tuple[str, int]] = {}
        for low_end, high_end in _BANDS:
            fixed = [self._configured(n) for n in (low_end, high_end)]
            if low_end in self.names and high_end not in self.names:
                i = self.names.index(low_end)
                hi[i] = min(hi[i], min(fixed[1]) - _MIN_WIDTH_C)
                self.held_by[i] = (high_end, 1)
            elif high_end in self.names and low_end not in self.names:
                i = self.names.index(high_end)
                lo[i] = max(lo[i], max(fixed[0]) + _MIN_WIDTH_C)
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


#: A start has reached the best one's minimum when its cost is within this fraction of the
#: best's and its every coordinate within :data:`SAME_MINIMUM_SCALES` scales of the best's.
REACHED_COST = 1e-3
SAME_MINIMUM_SCALES = 1.0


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
    dask.distributed ``scheduler`` (the study runner's, :func:`sma_hil.study.connect`), each
    holding the problems once. Yields where, in words."""
    if scheduler is not None:
        from . import study

        with study.connect(scheduler) as (client, what):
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
    ratio = _profile_check(exact, u, r, jac, c.cov_u, zq)
    out = Fit(tuple(names), exact.nominal, value, c.std, value - zq * c.std,
              value + zq * c.std, c.corr, c.singular_values, float(math.sqrt(np.mean(r * r))),
              1.0 / math.sqrt(12.0), exact.samples, c.bandwidth, ratio, runs, polish, jac, r,
              c.dq_du)
    _judge(out, runs)
    for i, (partner, side) in exact.held_by.items():
        if math.isclose(u[i], exact.bounds[side][i], abs_tol=1e-6):
            p = PARAMETERS[names[i]]
            out.warnings.append(
                f"{p.name} ended at its band's limit, {value[i]:.6g} {p.unit} ({_MIN_WIDTH_C} "
                f"degC from {partner}, which is not fitted): the logs put it beyond "
                f"{partner}'s configured value; fit {partner} with it")
    return out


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


def _profile_check(problem: Problem, u: np.ndarray, r: np.ndarray, jac: np.ndarray,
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


def _judge(f: Fit, runs: list[Start]) -> None:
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


def table(f: Fit) -> str:
    """The fit as plain text (the command's output)."""
    lines = [f"{'parameter':<10} {'configured':>12} {'fitted':>12} {'std':>10} "
             f"{'95 % interval':>27}  unit"]
    for i, n in enumerate(f.names):
        lines.append(f"{n:<10} {f.nominal[i]:>12.6g} {f.value[i]:>12.6g} {f.std[i]:>10.3g} "
                     f"[{f.low[i]:>12.6g}, {f.high[i]:>12.6g}]  {PARAMETERS[n].unit}")
    lines.append(f"residual {f.rms_counts:.3f} counts RMS over {f.samples} samples (the "
                 f"encoder's quantisation alone: {f.quantisation_rms_counts:.3f}); residual "
                 f"correlation length {f.correlation_length_samples} samples")
    lines.append("scaled Jacobian's singular values: "
                 + ", ".join(f"{s:.3g}" for s in f.singular_values))
    for k, s in enumerate(f.starts):
        lines.append(f"start {k + 1}: cost {s.cost:.6g} counts^2, {s.evaluations} evaluations, "
                     f"{s.seconds:.1f} s")
    if f.polish is not None:
        lines.append(f"polish (the logs' own model): cost {f.polish.cost:.6g} counts^2, "
                     f"{f.polish.evaluations} evaluations, {f.polish.seconds:.1f} s")
    lines.extend(f"note: {w}" for w in f.notes)
    lines.extend(f"warning: {w}" for w in f.warnings)
    return "\n".join(lines)


def config_text(f: Fit, records: Sequence[Record], when: _dt.datetime) -> str:
    """The configuration file: the first log's configuration with the fitted values (its
    [loop] input keys back to the defaults: they described the identification run), preceded
    by a comment block of the fit's provenance."""
    base = records[0].cfg
    groups: dict[str, dict[str, Any]] = {}
    for n, v in zip(f.names, f.value.tolist(), strict=True):
        p = PARAMETERS[n]
        groups.setdefault(p.table, {})[p.key] = v
    d = config.Loop()
    groups["loop"] = {"profile": d.profile, "controller": d.controller,
                      "reference": d.reference, "duration_s": d.duration_s,
                      "lockstep": d.lockstep}
    cfg = base.replace(**groups)
    head = [f"# sma-hil identify ({__version__}), {when.strftime('%Y-%m-%d %H:%M:%S UTC')}",
            "# logs:"]
    head += [f"#   {r.path.name}  sha256 {r.sha256}  {len(r.seq)} samples, "
             f"{r.duration_s:.1f} s" for r in records]
    head.append(f"# residual {f.rms_counts:.3f} counts RMS (quantisation alone "
                f"{f.quantisation_rms_counts:.3f}); {len(f.starts)} starts, best cost "
                f"{min(s.cost for s in f.starts):.6g} counts^2")
    head.append("# fitted (95 % interval), the rest as the first log's configuration:")
    for i, n in enumerate(f.names):
        p = PARAMETERS[n]
        head.append(f"#   {p.table}.{p.key} = {f.value[i]:.6g}  [{f.low[i]:.6g}, "
                    f"{f.high[i]:.6g}]  (was {f.nominal[i]:.6g})")
    head.extend(f"# note: {w}" for w in f.notes)
    head.extend(f"# warning: {w}" for w in f.warnings)
    head.append("")
    return "\n".join(head) + config.dumps(cfg)


def plot(f: Fit, records: Sequence[Record], path: Path) -> None:
    """The measured and fitted angle of each log and the residual in counts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    problem = Problem(records, f.names)
    u = np.linalg.solve(problem.T, f.value) - problem.z0
    angles = problem.angles(u / problem.scale)
    fig, axes = plt.subplots(2, len(records), figsize=(9 * len(records), 6), squeeze=False,
                             sharex="col")
    for k, (rec, a) in enumerate(zip(records, angles, strict=True)):
        t = rec.seq * rec.dt_s
        axes[0, k].plot(t, rec.theta_rad, lw=0.8, label="encoder")
        axes[0, k].plot(t, a, lw=0.8, label="fitted model")
        axes[0, k].set_ylabel("theta (rad)")
        axes[0, k].set_title(rec.path.name)
        axes[0, k].legend()
        axes[1, k].plot(t, (a - rec.theta_rad) / rec.rad_per_count, lw=0.5)
        axes[1, k].set_ylabel("model - encoder (counts)")
        axes[1, k].set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def emulated_log(cfg: config.Config, truth: config.Config, path: str | Path, *,
                 profile: str = "ident", reference: str | None = None,
                 duration_s: float = 60.0, force: bool = False,
                 out: TextIO | None = None) -> Path:
    """A lockstep run's log (``sma-hil run --lockstep --profile P``, or with a ``reference``
    ``--controller pid --reference R``) on the embedded emulated rig, whose plant has
    ``truth``'s parameters while the run (its estimator, the log's configuration) has
    ``cfg``'s (:class:`sma_hil.runtime.session.Run`'s ``rig_cfg``). Returns the log's path."""
    from .runtime import session

    opts = session.RunOptions(lockstep=True, duration_s=duration_s, log=str(path),
                              force=force)
    if reference is None:
        opts.profile, opts.controller = profile, "none"
    else:
        opts.reference, opts.controller = reference, "pid"
    with session.Run(cfg, opts, rig_cfg=truth, out=out or sys.stderr) as run:
        outcome = run.execute()
    if outcome.exit_code != 0:
        raise InputError(f"identify: the emulated run ended with exit code "
                         f"{outcome.exit_code} ({outcome.reason})")
    return outcome.log_path


def _probe(path: Path) -> None:
    """InputError now, before the fit, if a file cannot be created beside ``path``."""
    probe = path.with_name(f".{path.stem}.probe-{os.getpid()}")
    try:
        probe.touch(exist_ok=False)
        probe.unlink()
    except OSError as exc:
        raise InputError(f"identify: cannot write {path}: {exc.strerror or exc}") from None


def main(logs: Sequence[str], params: str | None, out: str | None, plot_path: str | None,
         as_json: bool, force: bool, starts: int = 3, jobs: int | None = None,
         scheduler: str | None = None, stream: TextIO | None = None) -> int:
    """``sma-hil identify``: bad input raises :class:`InputError` before any work; a log
    without the excitation the parameters need returns :data:`EXIT_NOT_IDENTIFIABLE` with
    one line on stderr and writes nothing. ``jobs`` (None: one per CPU this process may use)
    worker processes evaluate the finite differences, or the workers of ``scheduler``."""
    stream = stream or sys.stdout
    names = parse_params(params)
    if starts < 1:
        raise InputError("identify: --starts must be at least 1")
    if jobs is None:
        jobs = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
    if jobs < 1:
        raise InputError("identify: --jobs must be at least 1")
    outs = [outputs.check(p, opt, force=force, inputs=tuple(logs))
            for p, opt in ((out, "--out"), (plot_path, "--plot")) if p]
    if out and Path(out).suffix.lower() != ".toml":
        raise InputError(f"identify: --out must end in .toml (got {out})")
    if plot_path and Path(plot_path).suffix.lower() != ".png":
        raise InputError(f"identify: --plot must end in .png (got {plot_path})")
    for o in outs:
        _probe(o)
    records = [load_record(p) for p in logs]
    why = check_excitation(records, names)
    if why is not None:
        print(f"sma-hil identify: not identifiable: {why}", file=sys.stderr)
        return EXIT_NOT_IDENTIFIABLE
    show = sys.stderr.isatty()
    result = fit(records, names, starts=starts, jobs=min(jobs, len(names)), scheduler=scheduler,
                 report=lambda line: print(f"sma-hil identify: {line}", file=sys.stderr)
                 if show else None)
    if as_json:
        print(json.dumps(result.figures(), indent=2, allow_nan=False), file=stream)
    else:
        print(table(result), file=stream)
    if result.not_identified:
        print(f"sma-hil identify: not identifiable: the 95 % intervals of "
              f"{', '.join(result.not_identified)} are wider than their plausible spread: "
              "this log does not determine them; log the ident profile, or leave them out of "
              "--params", file=sys.stderr)
        return EXIT_NOT_IDENTIFIABLE
    try:
        if out:
            text = config_text(result, records, _dt.datetime.now(_dt.UTC))
            with outputs.atomic(outs[0]) as tmp:
                tmp.write_text(text, encoding="utf-8")
            print(f"sma-hil identify: wrote {out}", file=sys.stderr)
        if plot_path:
            with outputs.atomic(outs[-1]) as tmp:
                plot(result, records, tmp)
            print(f"sma-hil identify: wrote {plot_path}", file=sys.stderr)
    except OSError as exc:
        raise InputError(f"identify: cannot write: {exc}") from None
    return 0
