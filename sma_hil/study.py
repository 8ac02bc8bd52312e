"""Studies: many independent runs on dask.distributed (``sma-hil study FILE.toml``).

A study file (TOML, shipped under studies/) names its cells as products, one ``[matrix.NAME]``
table each, of named inputs (``[inputs.NAME]``: a voltage ``profile`` or ``controller = "pid"``
with a ``reference``, and ``duration_s``), truths (``[truths.NAME]``: changes to the plant's
configuration, tables of ``sma-hil config --defaults``, and ``disturbed = true`` for a plant
driven by the coupled filter's process noise with the filter's initial error drawn from its
P0), configurations (``[configs.NAME]``: changes for the estimator and controller side, e.g.
PID gains), estimators, initial estimate errors (``temp_error_C``, ``theta_error_rad``,
``omega_error_rad_s``), fault specifications (lockstep cells) and seeds. ``[study]`` names the
study, its ``runner`` (``offline``: :func:`sma_hil.runtime.offline.run`, the plant, estimator and
controller without a bus, the fast path; ``lockstep``: :class:`sma_hil.runtime.session.Run` in
lockstep on the virtual bus through the real loop), the sample rate, an optional base configuration
file and the figures per cell. Paths are relative to the study file.

:func:`execute` runs the cells not yet in DIR/table.csv on a dask.distributed cluster (a
LocalCluster of worker processes, or any scheduler's address) or in this process
(``sequential``), and appends a row per cell as it finishes. A row is keyed by its cell's
names and the hash of the cell's whole specification (:attr:`Cell.spec_hash`, the table's
``spec_hash`` column): a cell whose specification changed in the study file since its row was
written runs again, one that did not change does not. The rows of cells no longer in the file
(a changed cell's old row, a removed matrix's rows) stay in the table, the record of what ran,
and are left out of the summary, which counts them as the start line does; editing the file
back makes them the study's rows again without running anything. A table without the
``spec_hash`` column (an older sma-hil's) is refused, one line: give another --out. The hash
covers the specification, not sma-hil's code: after an upgrade that changes results, give a
fresh --out. Each cell is a pure function of
its parameters and seed, so its row is the same to the bit wherever it runs; a worker that dies
costs only the cells it held (the scheduler runs them again; :class:`Outcome` counts them); a
bounded number of cells is in flight, rows go to disk as they come, and a lockstep cell's log
is a temporary file deleted when the cell ends. Then DIR/summary.md (and summary.png) summarise
the table, and DIR/table.parquet mirrors it when pyarrow is importable.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import functools
import hashlib
import importlib
import importlib.util
import io
import json
import logging
import math
import os
import signal
import sys
import tempfile
import time
import tomllib
from collections import defaultdict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from . import config, outputs
from .config import Config
from .control import make_controller
from .errors import InputError
from .rig import faults
from .runtime import offline

RUNNERS = ("offline", "lockstep")
ESTIMATORS = ("paper", "coupled")
#: The columns that name a row's cell.
KEY = ("matrix", "input", "truth", "config", "estimator", "temp_error_C", "theta_error_rad",
       "omega_error_rad_s", "faults", "seed")
#: The column of the hash of the cell's whole specification (:attr:`Cell.spec_hash`).
SPEC = "spec_hash"
#: A row's key: its cell's names and the hash of its specification.
ROW_KEY = (*KEY, SPEC)
#: The figures each runner computes per cell (a study's ``figures`` picks among them).
FIGURES = {
    "offline": ("rms_theta_rad", "rms_omega_rad_s", "rms_sigma_MPa", "rms_temp_C", "nees_mean",
                "nees_median", "nees_theta_rad", "nees_omega_rad_s", "nees_sigma_MPa",
                "nees_temp_C", "nis_mean", "rejected", "longest_rejected_run", "catch_ups",
                "trip", "rms_tracking_rad"),
    "lockstep": ("rms_theta_rad", "rms_omega_rad_s", "rms_sigma_MPa", "rms_temp_C", "nis_mean",
                 "nis_within_95", "rejected", "trip", "rms_tracking_rad", "max_tracking_rad",
                 "cycles"),
}
#: What the summary tabulates by default (means over seeds; ``trip``: how many runs tripped).
SUMMARY = ("rms_theta_rad", "rms_sigma_MPa", "rms_temp_C", "nees_mean", "nis_mean", "trip")
TABLE, PARQUET, SUMMARY_MD, SUMMARY_PNG = "table.csv", "table.parquet", "summary.md", "summary.png"
#: Degrees of freedom of the coupled filter's NEES (its four coordinates).
NEES_DOF = 4

_STUDY_KEYS = {"name", "runner", "rate_Hz", "config", "figures", "summary", "plot"}
_INPUT_KEYS = {"profile", "controller", "reference", "duration_s"}
_MATRIX_KEYS = {"inputs", "truths", "configs", "estimators", "seeds", "temp_error_C",
                "theta_error_rad", "omega_error_rad_s", "faults"}
_TOP_KEYS = {"study", "inputs", "truths", "configs", "matrix"}
_ERRORS = {"temp_error_C": "x0_error_temp_C", "theta_error_rad": "x0_error_theta_rad",
           "omega_error_rad_s": "x0_error_omega_rad_s"}


@dataclass(frozen=True)
class Cell:
    """One run of a study: the names and values that key its row, and what it runs (all
    plain data, sent to a worker as is). ``files_sha256`` is the SHA-256 of the csv files its
    input reads (its profile's, its reference's; "" for none)."""

    matrix: str
    input: str
    truth: str
    config: str
    estimator: str
    temp_error_C: float
    theta_error_rad: float
    omega_error_rad_s: float
    faults: str
    seed: int
    runner: str
    duration_s: float
    profile: str
    controller: str
    reference: str
    cfg: Config
    truth_cfg: Config | None
    disturbed: bool
    figures: tuple[str, ...]
    files_sha256: str

    def key(self) -> tuple[str, ...]:
        """The cell's names as the table writes them (:data:`KEY`)."""
        return tuple(text(getattr(self, name)) for name in KEY)

    def row_key(self) -> tuple[str, ...]:
        """The row's key as the table writes it (:data:`ROW_KEY`): the names and the hash."""
        return (*self.key(), self.spec_hash)

    def spec(self) -> dict[str, Any]:
        """Everything that decides the cell's row, as plain JSON values: the runner, the
        input (a csv file by its content, not its path), the truth's and the run's whole
        configurations (the study's base file and rate included; each by the SHA-256 of its
        canonical JSON, :func:`config_digest`), the estimator, initial errors, faults, seed and
        figures."""
        return {
            "runner": self.runner,
            "input": {"profile": _by_content(self.profile),
                      "controller": self.controller,
                      "reference": _by_content(self.reference),
                      "duration_s": self.duration_s, "files_sha256": self.files_sha256},
            "truth": None if self.truth_cfg is None else config_digest(self.truth_cfg),
            "disturbed": self.disturbed,
            "config": config_digest(self.cfg),
            "estimator": self.estimator,
            "initial_errors": [self.temp_error_C, self.theta_error_rad, self.omega_error_rad_s],
            "faults": self.faults,
            "seed": self.seed,
            "figures": list(self.figures),
        }

    @functools.cached_property
    def spec_hash(self) -> str:
        """The first 16 hex digits of the SHA-256 of :meth:`spec` as canonical JSON
        (:func:`canonical_json`): the same in every process and on every machine, and another
        for any change to the cell's specification."""
        return hashlib.sha256(canonical_json(self.spec())).hexdigest()[:16]

    def task_key(self, study: str) -> str:
        """A name for the cell's task on a scheduler, the same for the same cell."""
        digest = hashlib.sha1("\x1f".join((study, *self.row_key())).encode()).hexdigest()[:16]
        return f"sma-hil-cell-{digest}"


@dataclass(frozen=True)
class Study:
    """A study file, checked: its cells in the file's order, and how to report them."""

    name: str
    source: Path
    runner: str
    cells: tuple[Cell, ...]
    figures: tuple[str, ...]
    summary: tuple[str, ...]
    plot: str
    matrices: tuple[str, ...]

    @property
    def columns(self) -> tuple[str, ...]:
        """The table's columns: the row's key, then the figures."""
        return (*ROW_KEY, *self.figures)


def canonical_json(value: Any) -> bytes:
    """``value`` as canonical JSON: keys sorted, no spaces, floats by their shortest repr
    (which reads back to the same bits on any machine), UTF-8; non-finite numbers refused."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False,
                      ensure_ascii=False).encode("utf-8")


@functools.lru_cache(maxsize=1024)
def config_digest(cfg: Config) -> str:
    """The SHA-256 (hex) of a configuration's canonical JSON (every table of
    ``sma-hil config --defaults``); cached, as a study's cells share a few configurations."""
    return hashlib.sha256(canonical_json(config.to_dict(cfg))).hexdigest()


def text(value: Any) -> str:
    """A value as the table holds it: floats by repr (they read back to the same bits)."""
    if isinstance(value, float):        # numpy's float64 too, whose own repr names its type
        return repr(float(value))
    return str(value)


def _check_keys(table: dict[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise InputError(f"unknown key {unknown[0]!r} in {where} (known: "
                         f"{', '.join(sorted(allowed))})")


def _table(data: dict[str, Any], key: str, where: str) -> dict[str, Any]:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise InputError(f"{where} must be a table")
    return value


def _names(spec: dict[str, Any], key: str, known: dict[str, Any], where: str) -> list[str]:
    names = spec.get(key, list(known))
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise InputError(f"{where}: {key} must be a list of names")
    for name in names:
        if name not in known:
            raise InputError(f"{where}: unknown {key[:-1]} {name!r} (known: "
                             f"{', '.join(known) or 'none'})")
    return names


def _numbers(spec: dict[str, Any], key: str, where: str) -> list[float | None]:
    if key not in spec:
        return [None]
    values = spec[key]
    ok = isinstance(values, list) and all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
        for v in values)
    if not ok:
        raise InputError(f"{where}: {key} must be a list of finite numbers")
    return [float(v) for v in values]


def _seeds(spec: dict[str, Any], where: str) -> list[int]:
    seeds = spec.get("seeds", 1)
    if isinstance(seeds, int) and not isinstance(seeds, bool) and seeds >= 0:
        return list(range(seeds))
    if isinstance(seeds, list) and all(isinstance(s, int) and not isinstance(s, bool)
                                       and s >= 0 for s in seeds):
        return list(seeds)
    raise InputError(f"{where}: seeds must be a count or a list of seeds (integers >= 0)")


def _relative(spec: str, base: Path) -> str:
    """A profile with its csv path made relative to the study file's directory."""
    name, _, rest = spec.partition(":")
    if name == "csv" and rest.startswith("path="):
        path = Path(rest[len("path="):])
        return f"csv:path={path if path.is_absolute() else base / path}"
    return spec


def _csv_path(spec: str) -> Path | None:
    """The file of a ``csv:path=FILE`` profile or reference (None for any other)."""
    name, _, rest = spec.partition(":")
    return Path(rest[len("path="):]) if name == "csv" and rest.startswith("path=") else None


def _by_content(spec: str) -> str:
    """A profile or reference as the spec hash sees it: a csv file by its content (the
    cell's ``files_sha256``), not by its absolute path, which differs from machine to
    machine."""
    return "csv" if _csv_path(spec) is not None else spec


def _files_sha256(specs: Sequence[str], where: str) -> str:
    """The SHA-256 of the csv files ``specs`` read, in turn ("" when none reads a file)."""
    paths = [p for p in map(_csv_path, specs) if p is not None]
    if not paths:
        return ""
    h = hashlib.sha256()
    for path in paths:
        try:
            h.update(hashlib.sha256(path.read_bytes()).digest())
        except OSError as exc:
            raise InputError(f"{where}: cannot read {path}: {exc.strerror or exc}") from None
    return h.hexdigest()


def _replace(cfg: Config, changes: dict[str, Any], where: str) -> Config:
    if not all(isinstance(v, dict) for v in changes.values()):
        raise InputError(f"{where}: each key names a configuration table (a table of "
                         "`sma-hil config --defaults`)")
    try:
        return cfg.replace(**changes)
    except InputError as exc:
        raise InputError(f"{where}: {exc}") from None


def read(path: str | Path) -> dict[str, Any]:
    """The study file's TOML; :class:`InputError` (one line) if it is missing or not TOML."""
    source = Path(path)
    try:
        raw = source.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise InputError(f"cannot read the study file {source}: {reason}") from None
    try:
        return tomllib.loads(raw)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{source} is not a TOML file: {exc}") from None


def load(path: str | Path) -> Study:
    """The study file at ``path``, checked; :class:`InputError` (one line) if it is missing,
    not TOML, names an unknown key, profile, estimator or figure, or has no cells."""
    return parse(read(path), Path(path))


def parse(data: dict[str, Any], source: Path) -> Study:
    """A study from a study file's parsed TOML (``source`` locates its relative paths and
    names it in the one-line :class:`InputError`)."""
    try:
        return _parse(data, source)
    except InputError as exc:
        raise InputError(f"{source}: {exc}") from None


def _parse(data: dict[str, Any], source: Path) -> Study:
    _check_keys(data, _TOP_KEYS, "the study file")
    head = _table(data, "study", "[study]")
    _check_keys(head, _STUDY_KEYS, "[study]")
    name = head.get("name", source.stem)
    if not isinstance(name, str) or not name:
        raise InputError("[study] name must be a non-empty string")
    for key in ("figures", "summary"):
        if key in head and not (isinstance(head[key], list)
                                and all(isinstance(f, str) for f in head[key])):
            raise InputError(f"[study] {key} must be a list of figure names")
    runner = head.get("runner", "offline")
    if runner not in RUNNERS:
        raise InputError(f"[study] runner {runner!r} is unknown (known: {', '.join(RUNNERS)})")
    rate = head.get("rate_Hz")
    base_dir = source.parent.resolve()   # absolute: a worker may run in another directory
    if not isinstance(head.get("config", ""), str):
        raise InputError("[study] config must be the path of a configuration file")
    base = config.load(base_dir / head["config"]) if "config" in head else Config()
    if rate is not None:
        base = _replace(base, {"loop": {"rate_Hz": rate}}, "[study] rate_Hz")
    figures = tuple(head.get("figures", FIGURES[runner]))
    if not figures:
        raise InputError("[study] figures is empty: a cell would compute nothing")
    for fig in figures:
        if fig not in FIGURES[runner]:
            raise InputError(f"[study] figures: unknown figure {fig!r} for the {runner} runner "
                             f"(known: {', '.join(FIGURES[runner])})")
    summary = tuple(head.get("summary", [f for f in SUMMARY if f in figures]))
    for fig in summary:
        if fig not in figures:
            raise InputError(f"[study] summary: {fig!r} is not one of the study's figures")
    plot = head.get("plot", "rms_temp_C" if "rms_temp_C" in figures else figures[0])
    if plot not in figures or plot == "trip":
        raise InputError(f"[study] plot: {plot!r} is not one of the study's numeric figures")

    dt = 1.0 / base.loop.rate_Hz
    inputs = _table(data, "inputs", "[inputs]")
    files: dict[str, str] = {}
    for key, spec in inputs.items():
        where = f"[inputs.{key}]"
        if not isinstance(spec, dict):
            raise InputError(f"{where} must be a table")
        _check_keys(spec, _INPUT_KEYS, where)
        duration = spec.get("duration_s")
        if not isinstance(duration, int | float) or isinstance(duration, bool) or \
                not duration > 0:
            raise InputError(f"{where}: duration_s (s) must be a number > 0")
        for item in ("profile", "reference"):
            if item in spec:
                spec[item] = _relative(str(spec[item]), base_dir)
        if spec.get("controller", "none") == "pid" and "profile" in spec:
            raise InputError(f"{where}: a pid input takes a reference, not a profile")
        if spec.get("controller", "none") != "pid" and "reference" in spec:
            raise InputError(f"{where}: a reference is for controller = \"pid\"")
        try:
            make_controller(base, dt, profile=spec.get("profile") or None,
                            controller=spec.get("controller", "none"),
                            reference=spec.get("reference") or None)
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None
        files[key] = _files_sha256([spec.get("profile", ""), spec.get("reference", "")], where)
    truths = _table(data, "truths", "[truths]") or {"exact": {}}
    configs = _table(data, "configs", "[configs]") or {"default": {}}
    setups = {}
    for key, changes in configs.items():
        if not isinstance(changes, dict):
            raise InputError(f"[configs.{key}] must be a table")
        setups[key] = _replace(base, changes, f"[configs.{key}]") if changes else base
    truth_changes: dict[str, tuple[dict[str, Any], bool]] = {}
    for key, changes in truths.items():
        where = f"[truths.{key}]"
        if not isinstance(changes, dict):
            raise InputError(f"{where} must be a table")
        changes = dict(changes)
        disturbed = changes.pop("disturbed", False)
        if not isinstance(disturbed, bool):
            raise InputError(f"{where}: disturbed must be true or false")
        if runner == "lockstep" and disturbed:
            raise InputError(f"{where}: a disturbed truth (process noise) is the offline "
                             "runner's; a lockstep cell's rig is the emulator's plant")
        _replace(base, changes, where)
        truth_changes[key] = (changes, disturbed)

    matrices = _table(data, "matrix", "[matrix]")
    if not matrices:
        raise InputError("the study has no [matrix.NAME] table: it names no cells")
    cells: list[Cell] = []
    for mname, spec in matrices.items():
        where = f"[matrix.{mname}]"
        if not isinstance(spec, dict):
            raise InputError(f"{where} must be a table")
        _check_keys(spec, _MATRIX_KEYS, where)
        estimators = spec.get("estimators", ["coupled"])
        if not isinstance(estimators, list):
            raise InputError(f"{where}: estimators must be a list")
        for kind in estimators:
            if kind not in ESTIMATORS:
                raise InputError(f"{where}: unknown estimator {kind!r} (known: "
                                 f"{', '.join(ESTIMATORS)})")
        fault_specs = spec.get("faults", [""])
        if not isinstance(fault_specs, list) or not all(isinstance(f, str) for f in fault_specs):
            raise InputError(f"{where}: faults must be a list of fault specifications")
        if runner == "offline" and any(fault_specs):
            raise InputError(f"{where}: faults are injected by the emulated rig: they need "
                             "runner = \"lockstep\"")
        for spec_text in fault_specs:
            try:
                faults.parse(spec_text)
            except InputError as exc:
                raise InputError(f"{where}: {exc}") from None
        axes = {name: _numbers(spec, name, where) for name in _ERRORS}
        seeds = _seeds(spec, where)
        before = len(cells)
        for iname in _names(spec, "inputs", inputs, where):
            ispec = inputs[iname]
            for tname in _names(spec, "truths", truths, where):
                changes, disturbed = truth_changes[tname]
                for cname in _names(spec, "configs", configs, where):
                    setup = setups[cname]
                    truth_cfg = setup.replace(**changes) if changes else None
                    for terr in axes["temp_error_C"]:
                        for therr in axes["theta_error_rad"]:
                            for omerr in axes["omega_error_rad_s"]:
                                given = {_ERRORS[n]: v for n, v in
                                         (("temp_error_C", terr), ("theta_error_rad", therr),
                                          ("omega_error_rad_s", omerr)) if v is not None}
                                cfg = setup.replace(estimator=given) if given else setup
                                e = cfg.estimator
                                for kind in estimators:
                                    for fspec in fault_specs:
                                        cells.extend(Cell(
                                            matrix=mname, input=iname, truth=tname,
                                            config=cname, estimator=kind,
                                            temp_error_C=float(e.x0_error_temp_C),
                                            theta_error_rad=float(e.x0_error_theta_rad),
                                            omega_error_rad_s=float(e.x0_error_omega_rad_s),
                                            faults=fspec, seed=seed, runner=runner,
                                            duration_s=float(ispec["duration_s"]),
                                            profile=ispec.get("profile", ""),
                                            controller=ispec.get("controller", "none"),
                                            reference=ispec.get("reference", ""),
                                            cfg=cfg, truth_cfg=truth_cfg, disturbed=disturbed,
                                            figures=figures, files_sha256=files[iname])
                                            for seed in seeds)
        if len(cells) == before:
            raise InputError(f"{where} is empty: one of its lists names nothing")
    keys = [c.key() for c in cells]
    if len(set(keys)) != len(keys):
        raise InputError("two cells have the same key (a matrix lists a value twice)")
    return Study(name=name, source=source, runner=runner, cells=tuple(cells),
                 figures=figures, summary=summary, plot=plot, matrices=tuple(matrices))


def run_cell(cell: Cell) -> dict[str, str]:
    """Run one cell; its row as the table holds it (:data:`ROW_KEY` and the figures, as
    text)."""
    figures = _run_offline(cell) if cell.runner == "offline" else _run_lockstep(cell)
    row = dict(zip(ROW_KEY, cell.row_key(), strict=True))
    row.update((name, text(figures[name])) for name in cell.figures)
    return row


def _run_offline(cell: Cell) -> dict[str, Any]:
    result = offline.run(offline.Scenario(
        cfg=cell.cfg, duration_s=cell.duration_s, profile=cell.profile,
        controller=cell.controller, reference=cell.reference, truth_cfg=cell.truth_cfg,
        estimator=cell.estimator, seed=cell.seed, disturbed=cell.disturbed))
    return result.figures()


def _none_nan(value: float | None) -> float:
    return math.nan if value is None else float(value)


def _run_lockstep(cell: Cell) -> dict[str, Any]:
    """The cell as ``sma-hil run --lockstep`` on the embedded rig (its plant the cell's truth:
    ``Run``'s ``rig_cfg``): its log in a temporary directory (deleted with it), its figures the
    recorder's (the log's review figures)."""
    from .runtime.session import Run, RunOptions

    cfg = cell.cfg.replace(loop={"pin_cpu": False}, emulator={"seed": cell.seed})
    rig = None if cell.truth_cfg is None else cell.truth_cfg.replace(emulator={"seed": cell.seed})
    with tempfile.TemporaryDirectory(prefix="sma-hil-cell-") as tmp:
        opts = RunOptions(profile=cell.profile or None, controller=cell.controller,
                          reference=cell.reference or None, duration_s=cell.duration_s,
                          estimator=cell.estimator, lockstep=True, faults=cell.faults,
                          log=str(Path(tmp) / "cell.mcap"))
        with Run(cfg, opts, out=io.StringIO(), rig_cfg=rig) as assembled:
            outcome = assembled.execute()
    figs = outcome.figures
    if figs is None:
        raise RuntimeError(f"the cell's log is incomplete: {outcome.log_error}")
    rms, nis, track = figs["rms_error"], figs["nis"], figs["tracking"] or {}
    out: dict[str, Any] = {f"rms_{name}": _none_nan(rms[name]) for name in offline.STATES}
    out.update(nis_mean=_none_nan(nis["mean"]), nis_within_95=_none_nan(nis["within_95"]),
               rejected=int(figs["frames"]["rejected"]), trip=outcome.trip or "",
               rms_tracking_rad=_none_nan(track.get("rms_rad")),
               max_tracking_rad=_none_nan(track.get("max_abs_rad")), cycles=figs["cycles"])
    return out


def worker_deaths(keys: Sequence[str], dask_scheduler: Any = None) -> dict[str, int]:
    """On the scheduler (``Client.run_on_scheduler``): how many times a worker died while it
    held each of these tasks (the scheduler's ``suspicious`` count)."""
    tasks = dask_scheduler.tasks
    return {k: tasks[k].suspicious for k in keys if k in tasks}


class Table:
    """DIR/table.csv: a header, then one line per finished cell, appended whole (each line in
    one write with SIGINT and SIGTERM held off), so an interrupt leaves every row complete. A
    last line without its newline (a machine that died mid-write) is cut off when the table is
    read again, and its cell runs again. Rows are appended inside ``with table:``."""

    def __init__(self, path: Path, columns: Sequence[str]) -> None:
        self.path = path
        self.columns = tuple(columns)
        self._fd = -1

    def read(self) -> list[dict[str, str]]:
        """The rows already in the table (none if there is none); its header must be the
        study's columns."""
        if not self.path.exists():
            return []
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            data = data[:data.rfind(b"\n") + 1]
            with self.path.open("r+b") as fh:
                fh.truncate(len(data))
        if not data:
            return []
        reader = csv.DictReader(io.StringIO(data.decode("utf-8")))
        header = tuple(reader.fieldnames or ())
        if header != self.columns:
            if SPEC not in header and set(KEY) <= set(header):
                raise InputError(f"{self.path} is a table without the {SPEC} column (an older "
                                 "sma-hil's): its rows cannot tell a changed cell from its old "
                                 "self; give another --out, or remove the table to run every "
                                 "cell again")
            raise InputError(f"{self.path} holds a table with other columns (another study's?): "
                             "give another --out")
        return list(reader)

    def __enter__(self) -> Table:
        """Open the table to append, the only writer (a second study on the same directory is
        refused), its header written if it is new; :class:`InputError` (one line) if it cannot
        be opened."""
        try:
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        except OSError as exc:
            raise InputError(f"cannot write {self.path}: {exc.strerror or exc}") from None
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._fd)
            raise InputError(f"{self.path} is being written by another study: wait for it, or "
                             "give another --out") from None
        if os.fstat(self._fd).st_size == 0:
            self._write(self.columns)
        return self

    def __exit__(self, *exc: object) -> None:
        os.close(self._fd)

    def append(self, row: dict[str, str]) -> None:
        """Write one row, whole."""
        self._write([row[c] for c in self.columns])

    def _write(self, values: Sequence[str]) -> None:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(values)
        data = buf.getvalue().encode("utf-8")
        held = {signal.SIGINT, signal.SIGTERM}
        old = signal.pthread_sigmask(signal.SIG_BLOCK, held)
        try:
            while data:
                data = data[os.write(self._fd, data):]
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


@dataclass
class Outcome:
    """How a study's invocation ended."""

    cells: int
    skipped: int
    ran: int = 0
    #: Rows in the table of cells not in the study as it is now (a changed cell's old row, a
    #: removed cell's): kept in the table, left out of the summary.
    stale: int = 0
    failed: list[tuple[Cell, str]] = field(default_factory=list)
    #: Cells run again because their worker died (None: the scheduler could not say).
    retried: int | None = 0
    elapsed_s: float = 0.0
    where: str = ""

    @property
    def exit_code(self) -> int:
        """0 when every cell is in the table, 1 when some failed (the table holds the rest)."""
        return 1 if self.failed else 0


Summariser = Callable[[Study, list[dict[str, str]], Outcome], str]


def execute(study: Study, out_dir: Path, *, scheduler: str | None = None,
            workers: int | None = None, sequential: bool = False, client: Any = None,
            summarise: Summariser | None = None, plot: bool = True,
            show_progress: bool | None = None, out: TextIO | None = None) -> Outcome:
    """Run the study's cells that are not in ``out_dir``'s table yet and write the summary.

    On the scheduler at ``scheduler`` (``tcp://HOST:PORT``), else on a LocalCluster of
    ``workers`` processes (default: one per CPU), or on ``client`` (a distributed.Client the
    caller holds, e.g. from :func:`connect`), or in this process one after the other with
    ``sequential``. ``summarise`` writes the markdown summary (default :func:`summary_md`).
    Progress lines go to ``out`` (None: sys.stderr as it is when called).
    """
    out = sys.stderr if out is None else out
    out_dir.mkdir(exist_ok=True)
    table = Table(out_dir / TABLE, study.columns)
    outcome = Outcome(cells=len(study.cells), skipped=0)
    started = time.perf_counter()
    try:
        with table:
            done = {tuple(r[k] for k in ROW_KEY) for r in table.read()}
            todo = [c for c in study.cells if c.row_key() not in done]
            outcome.skipped = len(study.cells) - len(todo)
            outcome.stale = len(done - {c.row_key() for c in study.cells})
            bar = sys.stderr.isatty() if show_progress is None else show_progress
            with outputs.progress(len(todo), f"study {study.name}", show=bar) as shown:
                progress = shown if bar else _tenths(len(todo), started, out)
                if sequential:
                    outcome.where = "this process, one cell after another"
                    print(_start_line(study, outcome, table.path), file=out, flush=True)
                    for cell in todo:
                        _record(table, outcome, cell, run_cell, progress)
                else:
                    with contextlib.nullcontext((client, "the given client")) \
                            if client is not None else connect(scheduler, workers) \
                            as (dask_client, where):
                        outcome.where = where
                        print(_start_line(study, outcome, table.path), file=out, flush=True)
                        _run_dask(study, todo, table, outcome, progress, dask_client)
    except outputs.Interrupted:
        print(f"study {study.name}: interrupted; {table.path} holds "
              f"{outcome.skipped + outcome.ran} of {outcome.cells} cells (run the study again "
              "with the same --out to run the rest)", file=out, flush=True)
        raise
    outcome.elapsed_s = time.perf_counter() - started
    rows = _rows_of(study, table.read())
    summary = (summarise or summary_md)(study, rows, outcome)
    with outputs.atomic(out_dir / SUMMARY_MD) as tmp:
        tmp.write_text(summary, encoding="utf-8")
    if plot and rows:
        plot_summary(study, rows, out_dir / SUMMARY_PNG)
    if importlib.util.find_spec("pyarrow") is not None:
        write_parquet(table.path, out_dir / PARQUET)
    return outcome


def _tenths(total: int, started: float, out: TextIO) -> Callable[[float], None]:
    """Progress without a bar (not on a terminal): a line at each tenth of the cells."""
    step = max(1, math.ceil(total / 10))
    last = 0.0

    def report(done: float) -> None:
        nonlocal last
        if done // step > last // step or (done == total and last < total):
            print(f"  {done:.0f} of {total} cells in {time.perf_counter() - started:.0f} s",
                  file=out, flush=True)
        last = done

    return report


def _start_line(study: Study, outcome: Outcome, path: Path) -> str:
    stale = (f"; {outcome.stale} rows of cells no longer in the study file (changed or removed) "
             "stay in the table, left out of the summary" if outcome.stale else "")
    return (f"study {study.name}: {outcome.cells} cells, {outcome.skipped} already in {path}, "
            f"{outcome.cells - outcome.skipped} to run on {outcome.where}{stale}")


def _record(table: Table, outcome: Outcome, cell: Cell, fn: Callable[[Cell], dict[str, str]],
            progress: Callable[[float], None]) -> None:
    try:
        row = fn(cell)
    except Exception as exc:
        outcome.failed.append((cell, f"{type(exc).__name__}: {exc}"))
    else:
        table.append(row)
        outcome.ran += 1
    progress(outcome.ran + len(outcome.failed))


@contextlib.contextmanager
def connect(scheduler: str | None = None, workers: int | None = None
            ) -> Iterator[tuple[Any, str]]:
    """A dask.distributed client on the scheduler, or on a LocalCluster of single-thread
    processes on the loopback interface (no dashboard, no worker profiler); and what it is, in
    words."""
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise InputError(f"cannot reach the scheduler {scheduler}: {exc}") from None
        with client:
            n = len(client.scheduler_info()["workers"])
            yield client, f"the scheduler {scheduler} ({n} workers now)"
        return
    import dask

    n = workers or os.cpu_count() or 1
    # no dashboard, so no reader of the workers' statistical profiler (a few % of a cell)
    with dask.config.set({"distributed.worker.profile.enabled": False}), \
            LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                         dashboard_address=None, silence_logs=logging.ERROR) as cluster, \
            Client(cluster) as client:
        yield client, f"a local cluster of {n} worker process{'es' if n > 1 else ''}"


def _run_dask(study: Study, todo: list[Cell], table: Table, outcome: Outcome,
              progress: Callable[[float], None], client: Any) -> None:
    """The cells on the client's cluster, a bounded number in flight (twice its threads)."""
    from distributed import as_completed

    cells = iter(todo)
    pending: dict[str, Cell] = {}
    finished = as_completed()
    window, checked = 0, -math.inf

    def refill() -> None:
        nonlocal window, checked
        now = time.monotonic()
        if now - checked > 2.0:   # workers may join a scheduler while the study runs
            threads = sum(client.nthreads().values())
            window, checked = max(4, 2 * threads), now
        while len(pending) < window:
            cell = next(cells, None)
            if cell is None:
                return
            key = cell.task_key(study.name)
            pending[key] = cell
            finished.add(client.submit(run_cell, cell, key=key))

    refill()
    for batch in finished.batches():      # what finished since the last look, in one go
        keys = [future.key for future in batch]
        if outcome.retried is not None:
            try:
                outcome.retried += sum(client.run_on_scheduler(worker_deaths, keys).values())
            except Exception:           # a scheduler that cannot run sma_hil's code
                outcome.retried = None
        for future in batch:
            cell = pending.pop(future.key)
            if future.status == "finished":
                table.append(future.result())
                outcome.ran += 1
            else:
                exc = future.exception() if future.status == "error" else None
                outcome.failed.append((cell, f"{type(exc).__name__}: {exc}" if exc
                                       else future.status))
            future.release()
        progress(outcome.ran + len(outcome.failed))
        refill()


def read_rows(study: Study, out_dir: Path) -> list[dict[str, str]]:
    """The rows of the study's cells, as the study file specifies them now, in ``out_dir``'s
    table, in the study's order."""
    return _rows_of(study, Table(out_dir / TABLE, study.columns).read())


def _rows_of(study: Study, rows: list[dict[str, str]]) -> list[dict[str, str]]:
    """The table's rows of this study's cells, in the study's order (so the summary does not
    depend on the order the cells finished in)."""
    by_key = {tuple(r[k] for k in ROW_KEY): r for r in rows}
    return [by_key[c.row_key()] for c in study.cells if c.row_key() in by_key]


def _float(value: str) -> float:
    return float(value) if value else math.nan


def nees_bounds(runs: int) -> tuple[float, float]:
    """The two-sided 95 % chi-square bounds of the mean over ``runs`` runs of a run-averaged
    NEES of :data:`NEES_DOF` degrees of freedom (a consistent filter's lies within)."""
    from scipy.stats import chi2  # type: ignore[import-untyped]

    lo, hi = chi2.ppf([0.025, 0.975], NEES_DOF * runs) / runs
    return float(lo), float(hi)


def _groups(study: Study, rows: list[dict[str, str]]
            ) -> dict[str, tuple[list[str], dict[tuple[str, ...], list[dict[str, str]]]]]:
    """Per matrix: the key columns that vary in it (seed aside) and its rows grouped by them,
    in the study's order."""
    out = {}
    for mname in study.matrices:
        cells = [c for c in study.cells if c.matrix == mname]
        axes = [k for k in KEY[1:-1] if len({c.key()[KEY.index(k)] for c in cells}) > 1]
        groups: dict[tuple[str, ...], list[dict[str, str]]] = defaultdict(list)
        for cell in cells:
            groups.setdefault(tuple(cell.key()[KEY.index(k)] for k in axes), [])
        for r in rows:
            if r["matrix"] == mname:
                groups[tuple(r[k] for k in axes)].append(r)
        out[mname] = (axes, groups)
    return out


def summary_md(study: Study, rows: list[dict[str, str]], outcome: Outcome) -> str:
    """The markdown summary: per matrix, a line per combination of the values that vary in it,
    with the number of runs, the mean over them of each summary figure (``trip``: how many
    tripped) and, with the NEES, its 95 % bounds for that many runs."""
    lines = [f"# Study: {study.name}", "",
             f"{len(rows)} of {len(study.cells)} cells of `{study.source.name}` ({study.runner} "
             f"runner) in the table; figures are means over the seeds of each line.", ""]
    for mname, (axes, groups) in _groups(study, rows).items():
        head = [*axes, "runs", *study.summary]
        if "nees_mean" in study.summary:
            head.append("NEES 95 % bounds")
        lines += [f"## {mname}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for values, group in groups.items():
            cols = [*(v or "-" for v in values), str(len(group))]
            for fig in study.summary:
                if fig == "trip":
                    cols.append(str(sum(1 for r in group if r["trip"])))
                else:
                    vals = [_float(r[fig]) for r in group]
                    cols.append(f"{sum(vals) / len(vals):.4g}" if vals else "-")
            if "nees_mean" in study.summary:
                cols.append("{:.2f} .. {:.2f}".format(*nees_bounds(len(group))) if group
                            else "-")
            lines.append("| " + " | ".join(cols) + " |")
        lines.append("")
    missing = len(study.cells) - len(rows)
    if missing:
        lines += [f"Cells not in the table: {missing} (run the study again with the same --out "
                  "to fill them).", ""]
    if outcome.stale:
        lines += [f"Rows left out: {outcome.stale} of the table's rows are of cells no longer in "
                  f"the study file (changed or removed since they ran; `{SPEC}` tells them "
                  "apart).", ""]
    for cell, why in outcome.failed[:10]:
        lines.append(f"- failed: {' / '.join(cell.key())}: {why}")
    if outcome.failed:
        lines.append("")
    return "\n".join(lines)


def plot_summary(study: Study, rows: list[dict[str, str]], path: Path) -> None:
    """summary.png: per matrix, the study's ``plot`` figure over the seeds of each line (box
    plots, one per combination of the values that vary; a log scale when they span more than
    a factor of 100)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = _groups(study, rows)
    fig, axes = plt.subplots(len(groups), 1, squeeze=False,
                             figsize=(9, 1.2 + sum(0.28 * max(len(g), 1)
                                                   for _, g in groups.values())))
    for ax, (mname, (_, group)) in zip(axes[:, 0], groups.items(), strict=True):
        labels = [" / ".join(v or "-" for v in k) or mname for k in group][::-1]   # top down
        data = [[_float(r[study.plot]) for r in g] or [math.nan] for g in group.values()][::-1]
        ax.boxplot(data, orientation="horizontal", tick_labels=labels)
        values = [v for d in data for v in d if math.isfinite(v)]
        if values and min(values) > 0 and max(values) > 100 * min(values):
            ax.set_xscale("log")
        ax.set_title(mname, fontsize=9)
        ax.set_xlabel(study.plot, fontsize=8)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    with outputs.atomic(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def write_parquet(csv_path: Path, path: Path) -> None:
    """The table as Parquet (pyarrow must be importable)."""
    pa_csv = importlib.import_module("pyarrow.csv")
    parquet = importlib.import_module("pyarrow.parquet")
    with outputs.atomic(path) as tmp:
        parquet.write_table(pa_csv.read_csv(csv_path), tmp)


def main(file: str, *, scheduler: str | None = None, workers: int | None = None,
         out_dir: str | None = None, out: TextIO | None = None) -> int:
    """``sma-hil study``: run the study file and print what it did (to ``out``; None:
    sys.stdout as it is when called); returns the exit code."""
    out = sys.stdout if out is None else out
    study = load(file)
    if scheduler is not None and workers is not None:
        raise InputError("--workers sizes the local cluster; a --scheduler's workers are its own")
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be at least 1 (got {workers})")
    target = Path(out_dir) if out_dir else Path("runs") / f"study-{study.name}"
    if not target.parent.is_dir() and out_dir:
        raise InputError(f"--out {target}: the directory {target.parent} does not exist")
    if target.exists() and not target.is_dir():
        raise InputError(f"--out {target} is not a directory")
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--out {target}: cannot create it: {exc.strerror or exc}") from None
    if not os.access(target, os.W_OK | os.X_OK):
        raise InputError(f"--out {target}: the directory is not writable")
    outcome = execute(study, target, scheduler=scheduler, workers=workers)
    rate = outcome.ran / outcome.elapsed_s if outcome.elapsed_s > 0 else 0.0
    retried = "not known" if outcome.retried is None else str(outcome.retried)
    print(f"study {study.name}: ran {outcome.ran} cells in {outcome.elapsed_s:.1f} s "
          f"({rate:.2f} cells/s); {outcome.skipped} were in the table already; "
          f"{retried} re-run after their worker died; {len(outcome.failed)} failed", file=out)
    for cell, why in outcome.failed[:5]:
        print(f"  failed: {' / '.join(cell.key())}: {why}", file=out)
    print(f"wrote {target / TABLE} and {target / SUMMARY_MD}", file=out)
    return outcome.exit_code
