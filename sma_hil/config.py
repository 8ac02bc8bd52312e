"""Typed, validated configuration: every model, estimator, safety, bus and log figure.

The configuration is a set of groups (TOML tables), each a frozen dataclass whose field names
carry their unit. The model's defaults are docs/MODEL.md's parameters. :func:`load` reads TOML,
rejects unknown keys, wrong types and physically impossible values with a
:class:`ConfigError` whose message is one line naming the key; :func:`dumps` writes the complete
configuration back as TOML, and ``loads(dumps(c)) == c`` for every valid ``c``.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import re
import textwrap
import tomllib
import types
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, TypeVar, Union, cast, get_args, get_origin, get_type_hints

from .errors import InputError

AUTO = "auto"
T = TypeVar("T")


class ConfigError(InputError):
    """A configuration that cannot be used; the message is one line naming the key."""


@dataclass(frozen=True)
class Plant:
    """Initial state of the rig and the integrator of the plant model."""

    theta0_rad: float = -math.pi / 4
    omega0_rad_s: float = 0.0
    sigma0_Pa: float = 98.1e6
    temp0_C: float = 20.0
    xi0: float = 1.0
    max_substep_s: float = 0.0005


@dataclass(frozen=True)
class Wire:
    """The NiTi wire: geometry, Tanaka constitutive law, Liang-Rogers transformation, resistance."""

    d_m: float = 150e-6
    l0_m: float = 1.0
    D_A_Pa: float = 75e9
    D_M_Pa: float = 28e9
    Theta_T_Pa_per_C: float = 0.55e6
    eps_L: float = 0.067
    A_s_C: float = 68.0
    A_f_C: float = 78.0
    M_s_C: float = 52.0
    M_f_C: float = 42.0
    C_A_Pa_per_C: float = 10.3e6
    C_M_Pa_per_C: float = 10.3e6
    R_ohm_per_m: float = 50.8


@dataclass(frozen=True)
class Heat:
    """Heat transfer of the wire per unit length, convection h = h0 + h2 T^2."""

    c_p_J_per_kg_C: float = 837.4
    m_kg_per_m: float = 1.14e-4
    A_c_m2_per_m: float = 4.712e-4
    T_inf_C: float = 20.0
    h0_W_per_m2_C: float = 20.0
    h2_W_per_m2_C3: float = 1e-3


@dataclass(frozen=True)
class Arm:
    """The arm, its pulley and the bias spring. ``theta_s_rad = "auto"`` takes the spring's rest
    angle from the static balance at the initial state."""

    r_p_m: float = 0.05
    I_e_kg_m2: float = 1.0e-3
    c_N_m_s_per_rad: float = 0.05
    mgl_N_m: float = 0.05
    k_s_N_m_per_rad: float = 0.04
    theta_s_rad: float | str = AUTO


@dataclass(frozen=True)
class Encoder:
    """The arm's quadrature encoder."""

    counts_per_rev: int = 8000


@dataclass(frozen=True)
class Pwm:
    """The PWM stage: duty u in [0, 1] from the supply delivers V_eff = V_supply sqrt(u)."""

    V_supply_V: float = 12.0


@dataclass(frozen=True)
class Estimator:
    """The online state estimator (docs/MODEL.md, "The filters"), in the filters' units: rad,
    rad/s, MPa, degC.

    ``kind`` is ``coupled`` (full-model EKF) or ``paper`` (the 2004 paper's EKF). Measurement:
    ``sigma_v_rad`` is white angle noise, by default the encoder's quantisation noise
    (one count / sqrt(12)); the paper's filter takes it as its R. The coupled filter adds the
    quantisation error as what it is, an error constant while the arm rests and renewed as the
    arm travels (over ``bias_length_counts`` counts), and keeps the white part for the count
    steps. ``gate_chi2`` is the NIS threshold (1 degree of freedom) above which a sample is
    rejected: 25 (5 sigma). The coupled filter, when ``catch_up_after`` consecutive samples fail
    the gate on one side and the first of them was near it (within 4 times the gate), is behind
    rather than glitched: it widens its covariance and takes the sample (0: never). The paper's
    filter uses P0 = ``paper_p0`` I and, per sample,
    Q = ``paper_q`` I. The coupled filter's coordinates are the angle, its rate, the wire's
    temperature and xi's offset from its hysteresis branch (the model's error in the
    transformation): diagonal P0 ``p0_*`` and process noise spectral densities ``q_*`` (per
    second; Q per sample is q dt, so the tuning holds at any loop rate), except ``q_xi``, the
    offset's variance per unit of xi transformed. ``x0_error_*`` offsets the filter's initial
    state from the plant's.
    """

    kind: str = "coupled"
    sigma_v_rad: float = 2.27e-4
    gate_chi2: float = 25.0
    catch_up_after: int = 3
    paper_p0: float = 1.0
    paper_q: float = 1e-6
    bias_length_counts: float = 1.0
    p0_theta_rad2: float = 1e-2
    p0_omega_rad2_s2: float = 1.0
    p0_temp_C2: float = 100.0
    p0_xi: float = 1e-8
    p0_h0_W2_per_m4_C2: float = 16.0
    q_theta_rad2_per_s: float = 1e-9
    q_omega_rad2_per_s3: float = 0.01
    q_temp_C2_per_s: float = 0.2
    q_xi: float = 1e-3
    q_h0_W2_per_m4_C2_s: float = 1e-2
    x0_error_theta_rad: float = 0.0
    x0_error_omega_rad_s: float = 0.0
    x0_error_temp_C: float = 0.0


@dataclass(frozen=True)
class Safety:
    """Host-side safety supervisor; every trip drives the wire to 0 V."""

    V_max_V: float = 10.0
    T_max_C: float = 120.0
    encoder_timeout_s: float = 0.05
    innovation_fail_count: int = 50
    #: Also trip when the heat balance driven by the commanded voltage alone passes T_max.
    heat_balance_check: bool = True


@dataclass(frozen=True)
class Loop:
    """The real-time loop: its rate, duration, input and CPU."""

    rate_Hz: float = 1000.0
    duration_s: float = 30.0
    profile: str = "switching-step"
    controller: str = "none"
    reference: str = "step:theta=0.2"
    lockstep: bool = False
    #: Pin the cycle's thread to one CPU and keep the log writer's process off it.
    pin_cpu: bool = True
    #: That CPU; -1: the last CPU the process may run on.
    cpu: int = -1
    #: Real time, pinned: the cycle's thread under SCHED_FIFO at this priority where
    #: permitted; 0: off.
    rt_priority: int = 50


@dataclass(frozen=True)
class Controller:
    """PID on the arm angle, output in volts clamped to [0, safety.V_max_V]."""

    kp_V_per_rad: float = 20.0
    ki_V_per_rad_s: float = 20.0
    kd_V_s_per_rad: float = 3.0
    feedforward_V: float = 0.0


@dataclass(frozen=True)
class Emulator:
    """The plant emulator's firmware behaviour and fault injection."""

    watchdog_s: float = 0.05
    status_rate_Hz: float = 10.0
    faults: str = ""
    seed: int = 0


@dataclass(frozen=True)
class Bus:
    """The CAN bus. An empty interface means the embedded emulated rig on a virtual bus: a real
    bus must be named here or on the command line. ``python_can_config`` takes it from
    python-can's own configuration (CAN_INTERFACE, CAN_CHANNEL, ~/.canrc) instead."""

    interface: str = ""
    channel: str = ""
    bitrate: int = 1_000_000
    python_can_config: bool = False


@dataclass(frozen=True)
class Log:
    """The MCAP recorder."""

    dir: str = "runs"
    queue_size: int = 1 << 16
    chunk_size_bytes: int = 1 << 18
    flush_interval_s: float = 1.0
    can_frames: bool = True


@dataclass(frozen=True)
class Config:
    """The complete configuration, one attribute per TOML table."""

    plant: Plant = field(default_factory=Plant)
    wire: Wire = field(default_factory=Wire)
    heat: Heat = field(default_factory=Heat)
    arm: Arm = field(default_factory=Arm)
    encoder: Encoder = field(default_factory=Encoder)
    pwm: Pwm = field(default_factory=Pwm)
    estimator: Estimator = field(default_factory=Estimator)
    safety: Safety = field(default_factory=Safety)
    loop: Loop = field(default_factory=Loop)
    controller: Controller = field(default_factory=Controller)
    emulator: Emulator = field(default_factory=Emulator)
    bus: Bus = field(default_factory=Bus)
    log: Log = field(default_factory=Log)

    def replace(self, **groups: dict[str, Any]) -> Config:
        """A copy with the given fields of the given groups changed, validated.

        ``cfg.replace(loop={"rate_Hz": 500.0})``.
        """
        raw: dict[str, Any] = to_dict(self)
        for group, values in groups.items():
            raw[group] = {**raw[group], **values} if group in raw and isinstance(values, dict) \
                else values
        return from_dict(raw)


_POSITIVE = {
    "plant": ("max_substep_s",),
    "wire": ("d_m", "l0_m", "D_A_Pa", "D_M_Pa", "eps_L", "C_A_Pa_per_C", "C_M_Pa_per_C",
             "R_ohm_per_m"),
    "heat": ("c_p_J_per_kg_C", "m_kg_per_m", "A_c_m2_per_m", "h0_W_per_m2_C"),
    "arm": ("r_p_m", "I_e_kg_m2"),
    "encoder": ("counts_per_rev",),
    "pwm": ("V_supply_V",),
    "estimator": ("sigma_v_rad", "gate_chi2", "paper_p0", "paper_q", "bias_length_counts",
                  "p0_theta_rad2", "p0_omega_rad2_s2", "p0_temp_C2", "p0_xi",
                  "p0_h0_W2_per_m4_C2", "q_theta_rad2_per_s", "q_omega_rad2_per_s3",
                  "q_temp_C2_per_s", "q_xi", "q_h0_W2_per_m4_C2_s"),
    "safety": ("V_max_V", "encoder_timeout_s", "innovation_fail_count"),
    "loop": ("rate_Hz", "duration_s"),
    "emulator": ("watchdog_s", "status_rate_Hz"),
    "log": ("queue_size", "chunk_size_bytes", "flush_interval_s"),
}
_NON_NEGATIVE = {
    "wire": ("Theta_T_Pa_per_C",),
    "heat": ("h2_W_per_m2_C3",),
    "arm": ("c_N_m_s_per_rad", "k_s_N_m_per_rad"),
    "controller": ("kp_V_per_rad", "ki_V_per_rad_s", "kd_V_s_per_rad", "feedforward_V"),
    "estimator": ("catch_up_after",),
    "emulator": ("seed",),
    "bus": ("bitrate",),
}
_CHOICES = {("estimator", "kind"): ("coupled", "paper"), ("loop", "controller"): ("none", "pid")}


def _check_values(cfg: Config) -> None:
    """Raise ConfigError for the first physically impossible value."""
    for group, names in _POSITIVE.items():
        for name in names:
            if not getattr(getattr(cfg, group), name) > 0:
                raise ConfigError(f"config: {group}.{name} must be > 0 "
                                  f"(got {getattr(getattr(cfg, group), name)!r})")
    for group, names in _NON_NEGATIVE.items():
        for name in names:
            if not getattr(getattr(cfg, group), name) >= 0:
                raise ConfigError(f"config: {group}.{name} must be >= 0 "
                                  f"(got {getattr(getattr(cfg, group), name)!r})")
    for (group, name), allowed in _CHOICES.items():
        value = getattr(getattr(cfg, group), name)
        if value not in allowed:
            raise ConfigError(f"config: {group}.{name} must be one of {', '.join(allowed)} "
                              f"(got {value!r})")
    w, p = cfg.wire, cfg.plant
    if not w.A_f_C > w.A_s_C:
        raise ConfigError(f"config: wire.A_f_C must be > wire.A_s_C (got {w.A_f_C} <= {w.A_s_C})")
    if not w.M_s_C > w.M_f_C:
        raise ConfigError(f"config: wire.M_s_C must be > wire.M_f_C (got {w.M_s_C} <= {w.M_f_C})")
    if not w.eps_L < 1:
        raise ConfigError(f"config: wire.eps_L must be < 1 (got {w.eps_L})")
    if not 0 <= p.xi0 <= 1:
        raise ConfigError(f"config: plant.xi0 must be in [0, 1] (got {p.xi0})")
    if not p.sigma0_Pa >= 0:
        raise ConfigError(f"config: plant.sigma0_Pa must be >= 0 (got {p.sigma0_Pa})")
    for where, temp in (("plant.temp0_C", p.temp0_C), ("heat.T_inf_C", cfg.heat.T_inf_C)):
        if not temp > -273.15:
            raise ConfigError(f"config: {where} must be above absolute zero (got {temp})")
    if isinstance(cfg.arm.theta_s_rad, str) and cfg.arm.theta_s_rad != AUTO:
        raise ConfigError(f"config: arm.theta_s_rad must be a number or \"auto\" "
                          f"(got {cfg.arm.theta_s_rad!r})")
    if not 100 <= cfg.loop.rate_Hz <= 2000:
        raise ConfigError(f"config: loop.rate_Hz must be in [100, 2000] (got {cfg.loop.rate_Hz})")
    if not 0 <= cfg.loop.rt_priority <= 99:
        raise ConfigError(f"config: loop.rt_priority must be in [0, 99] "
                          f"(got {cfg.loop.rt_priority})")
    if cfg.loop.cpu < -1:
        raise ConfigError(f"config: loop.cpu must be -1 (the last CPU) or a CPU number "
                          f"(got {cfg.loop.cpu})")
    if not cfg.safety.V_max_V <= cfg.pwm.V_supply_V:
        raise ConfigError(f"config: safety.V_max_V must be <= pwm.V_supply_V "
                          f"(got {cfg.safety.V_max_V} > {cfg.pwm.V_supply_V})")
    if not cfg.safety.T_max_C > cfg.heat.T_inf_C:
        raise ConfigError(f"config: safety.T_max_C must be > heat.T_inf_C "
                          f"(got {cfg.safety.T_max_C})")


def _did_you_mean(word: str, known: Iterable[str], prefix: str = "") -> str:
    """``; did you mean X?`` for the known name closest to ``word`` (case aside), else ""."""
    names = {name.lower(): name for name in known}
    close = difflib.get_close_matches(word.lower(), names, n=1, cutoff=0.6)
    return f"; did you mean {prefix}{names[close[0]]}?" if close else ""


@functools.cache
def _hints(schema: type) -> dict[str, Any]:
    return get_type_hints(schema)


#: What a value of each type must be, in the messages.
_EXPECTED = {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}


def _expected(hint: Any) -> str:
    """A type hint in words: "a number", "a list of strings", "a table"."""
    origin, args = get_origin(hint), get_args(hint)
    if origin in (Union, types.UnionType):
        return " or ".join(_expected(a) for a in args if a is not type(None))
    if origin in (list, tuple):
        item = _expected(args[0]).removeprefix("a ").removeprefix("an ")
        return f"a list of {item}s" if item != "boolean" else "a list of booleans"
    if origin is dict or dataclasses.is_dataclass(hint) or hint is dict:
        return "a table"
    return _EXPECTED.get(hint, "a value")


def _is(value: Any, hint: Any) -> bool:
    """Whether ``value``'s TOML type is the one ``hint`` takes (ints are numbers)."""
    origin = get_origin(hint)
    if hint is Any:
        return True
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin in (list, tuple):
        return isinstance(value, list)
    return isinstance(value, dict) and (origin is dict or hint is dict
                                        or dataclasses.is_dataclass(hint))


def check_value(where: str, value: Any, hint: Any, rules: Mapping[str, Any] | None = None
                ) -> Any:
    """One TOML value checked against a field's type hint and its ``rules`` (a field's
    metadata: ``choices``, a tuple of the allowed values; ``min``, the smallest allowed;
    ``above``, a bound it must exceed; ``non_empty``), applied to each item of a list.
    Ints are accepted as floats, a list gives a tuple, a table of a dataclass type is checked
    as that table (:func:`check_table`); ``where`` is the value's dotted name in every message
    (:class:`ConfigError`, one line)."""
    rules = rules or {}
    origin, args = get_origin(hint), get_args(hint)
    if origin in (Union, types.UnionType):
        for alternative in (a for a in args if a is not type(None)):
            if _is(value, alternative):
                return check_value(where, value, alternative, rules)
    elif _is(value, hint):
        if origin in (list, tuple):
            return tuple(check_value(f"{where}[{i}]", v, args[0], rules)
                         for i, v in enumerate(value))
        if origin is dict:
            return {k: check_value(f"{where}.{k}", v, args[1], rules) for k, v in value.items()}
        if dataclasses.is_dataclass(hint):
            return check_table(value, hint, where)  # type: ignore[arg-type]
        if hint is float:
            value = float(value)
            if not math.isfinite(value):
                raise ConfigError(f"{where} must be finite (got {value!r})")
        _check_rules(where, value, rules)
        return value
    raise ConfigError(f"{where} must be {_expected(hint)} (got {type(value).__name__} "
                      f"{value!r})")


def _check_rules(where: str, value: Any, rules: Mapping[str, Any]) -> None:
    choices = rules.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(f"{where} must be one of {', '.join(map(str, choices))} "
                          f"(got {value!r})")
    if "min" in rules and not value >= rules["min"]:
        raise ConfigError(f"{where} must be >= {rules['min']} (got {value!r})")
    if "above" in rules and not value > rules["above"]:
        raise ConfigError(f"{where} must be > {rules['above']} (got {value!r})")
    if rules.get("non_empty") and not value:
        raise ConfigError(f"{where} must not be empty")


def check_table(values: Any, schema: type[T], where: str = "") -> T:
    """The TOML table ``values`` as the dataclass ``schema``: each key a field, its value
    checked against the field's type hint and metadata (:func:`check_value`), missing keys
    the fields' defaults. An unknown key, a wrong type or a value against its field's rules is
    a :class:`ConfigError` (one line) naming the key by its dotted name under ``where`` (the
    table's own, "" for a file's top level, whose keys are tables), with the closest known
    name where one is close."""
    if not isinstance(values, dict):
        raise ConfigError(f"{where} must be a table")
    known = {f.name: f for f in fields(schema)}  # type: ignore[arg-type]
    hints = _hints(cast(type, schema))
    kwargs = {}
    for key, value in values.items():
        if key not in known:
            if not where:
                raise ConfigError(f"unknown table [{key}]{_did_you_mean(key, known)} "
                                  f"(known: {', '.join(known)})")
            raise ConfigError(f"unknown key {where}.{key}"
                              f"{_did_you_mean(key, known, f'{where}.')}")
        name = f"{where}.{key}" if where else key
        kwargs[key] = check_value(name, value, hints[key], known[key].metadata)
    for f in known.values():
        if f.name not in kwargs and f.default is dataclasses.MISSING \
                and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{where}.{f.name} is missing ({_expected(hints[f.name])})")
    return schema(**kwargs)


#: Keys of earlier versions that no longer exist, and why: a file that gives one is refused
#: with the reason; a log's configuration (replay) drops them.
RETIRED = {
    ("estimator", "p0_sigma_MPa2"): "the coupled filter's stress is no longer a state of its "
                                    "own (docs/MODEL.md); its xi offset is: p0_xi",
    ("estimator", "q_sigma_MPa2_per_s"): "the coupled filter's stress is no longer a state of "
                                         "its own (docs/MODEL.md); its xi offset is: q_xi",
    ("estimator", "x0_error_sigma_MPa"): "the stress follows from the initial angle and "
                                         "temperature",
}


def from_dict(raw: dict[str, Any], *, drop_retired: bool = False) -> Config:
    """Build and validate a Config from nested dicts (TOML tables); missing keys take defaults
    (:func:`check_table` over :class:`Config`'s tables, then the values' physics).

    A key of :data:`RETIRED` is refused with its reason, or with ``drop_retired`` (the
    configuration a log of an earlier version carries) left out."""
    kept = dict(raw)
    for name, values in raw.items():
        retired = [k for k in values if (name, k) in RETIRED] if isinstance(values, dict) else []
        if retired and not drop_retired:
            raise ConfigError(f"config: {name}.{retired[0]} was retired in sma-hil 0.2: "
                              f"{RETIRED[name, retired[0]]}")
        if retired:
            kept[name] = {k: v for k, v in values.items() if k not in retired}
    try:
        cfg = check_table(kept, Config)
    except ConfigError as exc:
        raise ConfigError(f"config: {exc}") from None
    _check_values(cfg)
    return cfg


def loads(text: str, *, drop_retired: bool = False) -> Config:
    """Parse and validate TOML text (``drop_retired``: see :func:`from_dict`)."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config: malformed TOML: {exc}") from None
    return from_dict(raw, drop_retired=drop_retired)


def load(path: str | Path | None) -> Config:
    """Read a TOML file (None: the defaults)."""
    if path is None:
        return Config()
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config: cannot read {path}: {exc}") from None
    try:
        return loads(text)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    """The configuration as nested dicts, one per table."""
    return {f.name: dataclasses.asdict(getattr(cfg, f.name)) for f in fields(Config)}


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    text = str(value).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{text}"'


#: Sphinx markup in a docstring: ``literal``, :role:`target`.
_MARKUP = re.compile(r"``([^`]+)``|:\w+:`~?([^`]+)`")


def plain(doc: str, width: int = 88, prefix: str = "") -> list[str]:
    """A docstring as plain text: its markup dropped (````x````, ``:data:`x``` read x), its
    words wrapped at ``width`` columns, each line starting with ``prefix``."""
    text = _MARKUP.sub(lambda m: m.group(1) or m.group(2), " ".join(doc.split()))
    return textwrap.wrap(text, width, initial_indent=prefix, subsequent_indent=prefix,
                         break_long_words=False, break_on_hyphens=False)


def dumps(cfg: Config) -> str:
    """The complete configuration as TOML, with each group's docstring as a comment (plain
    text, wrapped at 88 columns)."""
    out = []
    for f in fields(Config):
        group = getattr(cfg, f.name)
        out.extend(plain(type(group).__doc__ or "", prefix="# "))
        out.append(f"[{f.name}]")
        for g in fields(group):
            out.append(f"{g.name} = {_toml_value(getattr(group, g.name))}")
        out.append("")
    return "\n".join(out)
