"""Study files: their matrices, their cells, and loading them (``sma-hil study FILE.toml``).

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

A cell is keyed by its names and the hash of its whole specification (:attr:`Cell.spec_hash`):
a cell whose specification changed in the study file is another cell. The hash covers the
specification, not sma-hil's code.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .. import config
from ..config import Config
from ..control import make_controller
from ..errors import InputError
from ..rig import faults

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
