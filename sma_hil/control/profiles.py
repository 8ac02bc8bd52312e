"""Input profiles: wire voltage over time, and angle references for closed-loop runs.

A profile is named ``NAME[:key=value,...]`` (README, Profiles). :func:`voltage_profile`
and :func:`reference_profile` parse a name into a callable of time in seconds; bad names, keys
or values raise :class:`ProfileError` with one line.

Voltage profiles (effective volts: a level below 0 V is refused, as the wire can only be
heated; the sinusoid's sign is its phase, and it heats on both):

- ``constant:volts=7``
- ``switching-step[:high=9,low=6,t_high=10,t_low=20]``: ``high`` volts until ``t_high``, then
  ``low`` until ``t_low``, then 0 V (the paper's figure 5 input).
- ``sinusoid[:amplitude=10,omega=0.5,offset=0]``: the paper's figure 7 input
  V(t) = offset + amplitude sin(omega t); Joule heating follows V^2, so the wire heats on both
  signs and the effective voltage is |V(t)|.
- ``csv:path=FILE``: columns ``t_s, voltage_V``, linear interpolation, 0 V outside the file's
  time span.
- ``ident[:high=8.2,low=7.2,seed=0]``: the identification input of ``sma-hil identify``
  (docs/IDENTIFY.md), 60 s: ``high`` volts for 16 s (a full heating transformation and the
  heating transient), 0 V for 12 s (a full cooling transformation: the cooling transient, which
  the convection alone drives), ``low`` volts for 16 s (the transformation at a second power,
  which separates the heat balance from the transformation temperatures), 0 V after. A
  ``seed`` other than 0 jitters each level by up to 0.15 V and each duration by up to 10 %
  (repeated identifications on different realisations).

Reference profiles (radians):

- ``step:theta=0.2[,t=0]``: the plant's initial angle until ``t``, then ``theta``.
- ``constant:theta=0.2``
- ``sinusoid:amplitude=0.2,omega=0.5[,offset=0]``
- ``csv:path=FILE``: columns ``t_s, theta_rad``, linear interpolation, held outside.
"""

from __future__ import annotations

import bisect
import csv
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..errors import InputError

Profile = Callable[[float], float]


class ProfileError(InputError):
    """A profile specification that cannot be used; the message is one line."""


def parse_spec(spec: str) -> tuple[str, dict[str, str]]:
    """Split ``NAME[:key=value,...]`` into the name and its options."""
    name, _, rest = spec.strip().partition(":")
    if not name:
        raise ProfileError(f"profile: empty profile name in {spec!r}")
    options: dict[str, str] = {}
    for item in filter(None, (part.strip() for part in rest.split(","))):
        key, eq, value = item.partition("=")
        if not eq or not key.strip() or not value.strip():
            raise ProfileError(f"profile: {spec!r}: expected key=value, got {item!r}")
        if key.strip() in options:
            raise ProfileError(f"profile: {spec!r}: {key.strip()!r} given twice")
        options[key.strip()] = value.strip()
    return name, options


def _numbers(spec: str, options: dict[str, str], defaults: dict[str, float | None]
             ) -> dict[str, float]:
    unknown = set(options) - set(defaults)
    if unknown:
        raise ProfileError(f"profile: {spec!r}: unknown option {sorted(unknown)[0]!r} "
                           f"(known: {', '.join(defaults)})")
    out: dict[str, float] = {}
    for key, default in defaults.items():
        if key in options:
            try:
                value = float(options[key])
            except ValueError:
                raise ProfileError(f"profile: {spec!r}: {key} must be a number "
                                   f"(got {options[key]!r})") from None
            if not math.isfinite(value):
                raise ProfileError(f"profile: {spec!r}: {key} must be finite")
            out[key] = value
        elif default is None:
            raise ProfileError(f"profile: {spec!r}: {key}= is required")
        else:
            out[key] = default
    return out


def _read_table(spec: str, options: dict[str, str], column: str) -> tuple[np.ndarray, np.ndarray]:
    if set(options) != {"path"}:
        raise ProfileError(f"profile: {spec!r}: csv takes exactly path=FILE")
    path = Path(options["path"])
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ProfileError(f"profile: cannot read {path}: {exc}") from None
    if not rows or "t_s" not in rows[0] or column not in rows[0]:
        raise ProfileError(f"profile: {path}: needs a header with columns t_s and {column} "
                           "and at least one row")
    try:
        t = np.array([float(r["t_s"]) for r in rows])
        y = np.array([float(r[column]) for r in rows])
    except (TypeError, ValueError):
        raise ProfileError(f"profile: {path}: every t_s and {column} must be a number") from None
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
        raise ProfileError(f"profile: {path}: values must be finite")
    if np.any(np.diff(t) <= 0):
        raise ProfileError(f"profile: {path}: t_s must be strictly increasing")
    return t, y


def _interp(t: np.ndarray, y: np.ndarray, outside: float | None) -> Profile:
    """Linear interpolation; ``outside`` is the value beyond the span (None: hold the ends)."""
    ts, ys = t.tolist(), y.tolist()
    t0, t1 = ts[0], ts[-1]

    def value(time_s: float) -> float:
        if not t0 <= time_s <= t1:
            if outside is not None:
                return outside
            return ys[0] if time_s < t0 else ys[-1]
        i = bisect.bisect_right(ts, time_s) - 1
        if i >= len(ts) - 1:
            return ys[-1]
        frac = (time_s - ts[i]) / (ts[i + 1] - ts[i])
        return ys[i] + frac * (ys[i + 1] - ys[i])

    return value


def _not_negative(spec: str, **volts: float) -> None:
    """Refuse a level below 0 V: the PWM stage only heats the wire (0 V is off), so a negative
    level could only be run as 0 V, which is not what was asked."""
    for key, value in volts.items():
        if value < 0:
            raise ProfileError(f"profile: {spec!r}: {key} must be >= 0 V (got {value:g}; the "
                               "wire can only be heated, 0 V is off)")


def voltage_profile(spec: str) -> Profile:
    """The voltage profile named by ``spec``: a function of time (s) giving volts >= 0."""
    name, options = parse_spec(spec)
    if name == "constant":
        volts = _numbers(spec, options, {"volts": None})["volts"]
        _not_negative(spec, volts=volts)
        return lambda t: volts
    if name == "switching-step":
        o = _numbers(spec, options, {"high": 9.0, "low": 6.0, "t_high": 10.0, "t_low": 20.0})
        if not 0 <= o["t_high"] <= o["t_low"]:
            raise ProfileError(f"profile: {spec!r}: needs 0 <= t_high <= t_low")
        _not_negative(spec, high=o["high"], low=o["low"])
        high, low, t_high, t_low = o["high"], o["low"], o["t_high"], o["t_low"]
        return lambda t: high if t < t_high else low if t < t_low else 0.0
    if name == "sinusoid":
        o = _numbers(spec, options, {"amplitude": 10.0, "omega": 0.5, "offset": 0.0})
        amp, omega, offset = o["amplitude"], o["omega"], o["offset"]
        return lambda t: abs(offset + amp * math.sin(omega * t))
    if name == "csv":
        t, v = _read_table(spec, options, "voltage_V")
        if np.any(v < 0):
            raise ProfileError(f"profile: {options['path']}: voltage_V must be >= 0 (got "
                               f"{float(v.min()):g} V; the wire can only be heated, 0 V is off)")
        return _interp(t, v, 0.0)
    if name == "ident":
        return _ident(spec, options)
    raise ProfileError(f"profile: unknown voltage profile {name!r} "
                       "(known: constant, switching-step, sinusoid, csv, ident)")


#: The ident profile's segments: (duration in s, which level) with 0 for 0 V.
IDENT_SEGMENTS = ((16.0, "high"), (12.0, "off"), (16.0, "low"), (16.0, "off"))


def _ident(spec: str, options: dict[str, str]) -> Profile:
    """The ``ident`` profile (module docstring): its segments' ends and levels, seeded."""
    o = _numbers(spec, options, {"high": 8.2, "low": 7.2, "seed": 0.0})
    _not_negative(spec, high=o["high"], low=o["low"])
    if o["seed"] != int(o["seed"]) or o["seed"] < 0:
        raise ProfileError(f"profile: {spec!r}: seed must be a whole number >= 0")
    rng = np.random.default_rng(int(o["seed"])) if o["seed"] else None
    ends: list[float] = []
    levels: list[float] = []
    t_end = 0.0
    for duration_s, level in IDENT_SEGMENTS:
        volts = 0.0 if level == "off" else o[level]
        if rng is not None:
            duration_s *= float(rng.uniform(0.9, 1.1))
            if volts:
                volts = max(volts + float(rng.uniform(-0.15, 0.15)), 0.0)
        t_end += duration_s
        ends.append(t_end)
        levels.append(volts)

    def value(t_s: float) -> float:
        if t_s < 0.0:
            return 0.0
        i = bisect.bisect_right(ends, t_s)
        return levels[i] if i < len(levels) else 0.0

    return value


def reference_profile(spec: str, theta0_rad: float) -> Profile:
    """The angle reference named by ``spec``: a function of time (s) giving radians. Its
    errors are labelled ``reference:`` (a voltage profile's ``profile:``)."""
    try:
        return _reference(spec, theta0_rad)
    except ProfileError as exc:
        raise ProfileError(f"reference: {exc.message.removeprefix('profile: ')}") from None


def _reference(spec: str, theta0_rad: float) -> Profile:
    name, options = parse_spec(spec)
    if name == "step":
        o = _numbers(spec, options, {"theta": None, "t": 0.0})
        theta, t_step = o["theta"], o["t"]
        return lambda t: theta if t >= t_step else theta0_rad
    if name == "constant":
        theta = _numbers(spec, options, {"theta": None})["theta"]
        return lambda t: theta
    if name == "sinusoid":
        o = _numbers(spec, options, {"amplitude": None, "omega": None, "offset": 0.0})
        amp, omega, offset = o["amplitude"], o["omega"], o["offset"]
        return lambda t: offset + amp * math.sin(omega * t)
    if name == "csv":
        t, y = _read_table(spec, options, "theta_rad")
        return _interp(t, y, None)
    raise ProfileError(f"profile: unknown reference profile {name!r} "
                       "(known: step, constant, sinusoid, csv)")
