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

import dataclasses
import functools
import hashlib
import itertools
import json
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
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

_ERRORS = {"temp_error_C": "x0_error_temp_C", "theta_error_rad": "x0_error_theta_rad",
           "omega_error_rad_s": "x0_error_omega_rad_s"}


@dataclass(frozen=True)
class Head:
    """``[study]``: the study's name (default: the file's stem), its runner, the loop's rate
    (Hz; default the base configuration's), the base configuration file (relative to the study
    file), the figures each cell computes (default: all of the runner's), those the summary
    tabulates and the one it plots."""

    name: str = field(default="", metadata={"non_empty": True})
    runner: str = field(default="offline", metadata={"choices": RUNNERS})
    rate_Hz: float | None = None
    config: str = ""
    figures: tuple[str, ...] | None = None
    summary: tuple[str, ...] | None = None
    plot: str = ""


@dataclass(frozen=True)
class Input:
    """``[inputs.NAME]``: how long (s), and a voltage ``profile`` or ``controller = "pid"``
    with a ``reference`` (the profiles and references of ``sma-hil run``)."""

    duration_s: float = field(metadata={"above": 0})
    profile: str = ""
    controller: str = field(default="none", metadata={"choices": ("none", "pid")})
    reference: str = ""


@dataclass(frozen=True)
class Matrix:
    """``[matrix.NAME]``: the cells, every combination of the listed names and values. A list
    left out is every input, truth and configuration of the file; the initial estimate errors
    left out are the configuration's; ``seeds`` is a count or a list."""

    inputs: tuple[str, ...] | None = None
    truths: tuple[str, ...] | None = None
    configs: tuple[str, ...] | None = None
    estimators: tuple[str, ...] = field(default=("coupled",), metadata={"choices": ESTIMATORS})
    seeds: int | tuple[int, ...] = field(default=1, metadata={"min": 0})
    temp_error_C: tuple[float, ...] | None = None
    theta_error_rad: tuple[float, ...] | None = None
    omega_error_rad_s: tuple[float, ...] | None = None
    faults: tuple[str, ...] = ("",)


@dataclass(frozen=True)
class StudyFile:
    """A study file's tables, checked as a configuration file's are
    (:func:`sma_hil.config.check_table`). ``[truths.NAME]`` and ``[configs.NAME]`` hold
    configuration tables (checked by :meth:`sma_hil.config.Config.replace`); a truth also
    ``disturbed``."""

    study: Head = field(default_factory=Head)
    inputs: dict[str, Input] = field(default_factory=dict)
    truths: dict[str, dict[str, Any]] = field(default_factory=dict)
    configs: dict[str, dict[str, Any]] = field(default_factory=dict)
    matrix: dict[str, Matrix] = field(default_factory=dict)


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


def _names(listed: tuple[str, ...] | None, known: dict[str, Any], what: str,
           where: str) -> tuple[str, ...]:
    """The names a matrix lists (None: every one the file defines), each one it defines."""
    names = tuple(known) if listed is None else listed
    for name in names:
        if name not in known:
            raise InputError(f"{where}: unknown {what} {name!r} (known: "
                             f"{', '.join(known) or 'none'})")
    return names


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
    """``cfg`` with the configuration tables ``changes``, its errors named under ``where``."""
    for group, values in changes.items():
        config.check_value(f"{where}.{group}", values, dict[str, Any])
    try:
        return cfg.replace(**changes)
    except config.ConfigError as exc:
        raise InputError(f"{where}: {str(exc).removeprefix('config: ')}") from None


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
    f = config.check_table(data, StudyFile)
    head = f.study
    base_dir = source.parent.resolve()   # absolute: a worker may run in another directory
    base = config.load(base_dir / head.config) if head.config else Config()
    if head.rate_Hz is not None:
        base = _replace(base, {"loop": {"rate_Hz": head.rate_Hz}}, "study.rate_Hz")
    figures, summary, plot = _figures(head)
    inputs = {key: _input(spec, base, base_dir, f"inputs.{key}")
              for key, spec in f.inputs.items()}
    setups = {key: _replace(base, changes, f"configs.{key}") if changes else base
              for key, changes in (f.configs or {"default": {}}).items()}
    truths = {key: _truth(base, changes, head.runner, f"truths.{key}")
              for key, changes in (f.truths or {"exact": {}}).items()}
    if not f.matrix:
        raise InputError("the study has no [matrix.NAME] table: it names no cells")
    cells: list[Cell] = []
    for mname, matrix in f.matrix.items():
        made = _cells(mname, matrix, head.runner, inputs, truths, setups, figures)
        if not made:
            raise InputError(f"matrix.{mname} is empty: one of its lists names nothing")
        cells += made
    keys = [c.key() for c in cells]
    if len(set(keys)) != len(keys):
        raise InputError("two cells have the same key (a matrix lists a value twice)")
    return Study(name=head.name or source.stem, source=source, runner=head.runner,
                 cells=tuple(cells), figures=figures, summary=summary, plot=plot,
                 matrices=tuple(f.matrix))


def _figures(head: Head) -> tuple[tuple[str, ...], tuple[str, ...], str]:
    """The study's figures, its summary's and its plot's, each one the runner computes."""
    known = FIGURES[head.runner]
    figures = known if head.figures is None else head.figures
    if not figures:
        raise InputError("study.figures is empty: a cell would compute nothing")
    for fig in figures:
        if fig not in known:
            raise InputError(f"study.figures: unknown figure {fig!r} for the {head.runner} "
                             f"runner (known: {', '.join(known)})")
    summary = tuple(f for f in SUMMARY if f in figures) if head.summary is None else head.summary
    for fig in summary:
        if fig not in figures:
            raise InputError(f"study.summary: {fig!r} is not one of the study's figures "
                             f"(they are: {', '.join(figures)})")
    plot = head.plot or ("rms_temp_C" if "rms_temp_C" in figures else figures[0])
    numeric = [f for f in figures if f != "trip"]
    if plot not in numeric:
        raise InputError(f"study.plot: {plot!r} is not one of the study's numeric figures "
                         f"(they are: {', '.join(numeric)})")
    return figures, summary, plot


def _input(spec: Input, base: Config, base_dir: Path, where: str) -> tuple[Input, str]:
    """An input with its csv paths made absolute, checked by building its controller; and
    the SHA-256 of the files it reads."""
    spec = dataclasses.replace(spec, profile=_relative(spec.profile, base_dir),
                               reference=_relative(spec.reference, base_dir))
    if spec.controller == "pid" and spec.profile:
        raise InputError(f"{where}: a pid input takes a reference, not a profile")
    if spec.controller != "pid" and spec.reference:
        raise InputError(f"{where}: a reference is for controller = \"pid\"")
    try:
        make_controller(base, 1.0 / base.loop.rate_Hz, profile=spec.profile or None,
                        controller=spec.controller, reference=spec.reference or None)
    except InputError as exc:
        raise InputError(f"{where}: {exc}") from None
    return spec, _files_sha256([spec.profile, spec.reference], where)


def _truth(base: Config, changes: dict[str, Any], runner: str, where: str
           ) -> tuple[dict[str, Any], bool]:
    """A truth's configuration changes (checked against ``base``) and whether it is
    disturbed."""
    changes = dict(changes)
    disturbed = config.check_value(f"{where}.disturbed", changes.pop("disturbed", False), bool)
    if runner == "lockstep" and disturbed:
        raise InputError(f"{where}: a disturbed truth (process noise) is the offline "
                         "runner's; a lockstep cell's rig is the emulator's plant")
    _replace(base, changes, where)
    return changes, disturbed


def _cells(mname: str, m: Matrix, runner: str, inputs: dict[str, tuple[Input, str]],
           truths: dict[str, tuple[dict[str, Any], bool]], setups: dict[str, Config],
           figures: tuple[str, ...]) -> list[Cell]:
    """The cells of one matrix, in the order of its lists."""
    where = f"matrix.{mname}"
    if runner == "offline" and any(m.faults):
        raise InputError(f"{where}: faults are injected by the emulated rig: they need "
                         "runner = \"lockstep\"")
    for spec_text in m.faults:
        try:
            faults.parse(spec_text)
        except InputError as exc:
            raise InputError(f"{where}.faults: {exc}") from None
    seeds = range(m.seeds) if isinstance(m.seeds, int) else m.seeds
    errors: list[tuple[float | None, ...]] = [
        (None,) if values is None else values
        for values in (m.temp_error_C, m.theta_error_rad, m.omega_error_rad_s)]
    cells: list[Cell] = []
    names = itertools.product(_names(m.inputs, inputs, "input", f"{where}.inputs"),
                              _names(m.truths, truths, "truth", f"{where}.truths"),
                              _names(m.configs, setups, "config", f"{where}.configs"))
    for (iname, tname, cname), given in itertools.product(names, itertools.product(*errors)):
        ispec, files = inputs[iname]
        changes, disturbed = truths[tname]
        setup = setups[cname]
        truth_cfg = setup.replace(**changes) if changes else None
        offsets = {_ERRORS[n]: v for n, v in zip(_ERRORS, given, strict=True) if v is not None}
        cfg = setup.replace(estimator=offsets) if offsets else setup
        e = cfg.estimator
        cells.extend(Cell(
            matrix=mname, input=iname, truth=tname, config=cname, estimator=kind,
            temp_error_C=float(e.x0_error_temp_C), theta_error_rad=float(e.x0_error_theta_rad),
            omega_error_rad_s=float(e.x0_error_omega_rad_s), faults=fspec, seed=seed,
            runner=runner, duration_s=float(ispec.duration_s), profile=ispec.profile,
            controller=ispec.controller, reference=ispec.reference, cfg=cfg,
            truth_cfg=truth_cfg, disturbed=disturbed, figures=figures, files_sha256=files)
            for kind in m.estimators for fspec in m.faults for seed in seeds)
    return cells
