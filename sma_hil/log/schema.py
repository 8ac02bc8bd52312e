"""The log's schema: its topics, their fields and JSON schemas, the metadata record's name, the
event levels, and the encoders that turn a hand-off tuple into the JSON bytes the file holds.

This is the contract docs/LOG.md describes; the recorder, its writer process, the reader and
the tools that validate a log all take it from here. Topic codes (:data:`ENCODER` ...
:data:`EVENT`) index :data:`TOPIC_NAMES` and :data:`ENCODERS`: a hand-off tuple is
``(code, log time ns, *fields)``.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from typing import Any

METADATA_NAME = "sma_hil"
#: The log format's version, the metadata's ``log_format`` (docs/LOG.md, "Versions"): 3 is the
#: first to carry it (`/rig/command`'s ``reference_rad`` and the `/events/log` twins); 4 adds
#: /loop/timing's ``arrival_us`` and ``late_arrival``.
LOG_FORMAT = 4
LEVELS = ("info", "warning", "error")
DIRECTIONS = ("rx", "tx")

_NUM = {"type": ["number", "null"]}
_INT = {"type": "integer"}


def _num(description: str) -> dict[str, Any]:
    return {**_NUM, "description": description}


def _int(description: str, minimum: int | None = 0) -> dict[str, Any]:
    out: dict[str, Any] = {**_INT, "description": description}
    if minimum is not None:
        out["minimum"] = minimum
    return out


_SEQ = _int("encoder sample index this message belongs to")

#: topic -> (schema name, properties in field order). Numbers are nullable: a NaN is written as
#: null (e.g. the innovation before the filter's first update).
TOPICS: dict[str, tuple[str, dict[str, dict[str, Any]]]] = {
    "/rig/encoder": ("sma_hil.Encoder", {
        "seq": _SEQ,
        "counts": _int("encoder position in counts", minimum=None),
        "theta_rad": _num("arm angle from the horizontal, positive up, rad"),
        "rig_time_us": _int("the rig's own timestamp of the sample, us", minimum=None),
    }),
    "/rig/command": ("sma_hil.Command", {
        "seq": _SEQ,
        "duty": _num("PWM duty in [0, 1]"),
        "voltage_V": _num("commanded effective voltage, V"),
        "reference_rad": _num("the controller's angle reference, rad (null in open loop)"),
    }),
    "/ekf/state": ("sma_hil.EkfState", {
        "seq": _SEQ,
        "theta_rad": _num("estimated arm angle, rad"),
        "omega_rad_s": _num("estimated arm angular velocity, rad/s"),
        "sigma_MPa": _num("estimated wire stress, MPa"),
        "temp_C": _num("estimated wire temperature, degC"),
        "var": {"type": "array", "items": _NUM, "minItems": 4, "maxItems": 4,
                "description": "state variances, same order: rad^2, (rad/s)^2, MPa^2, degC^2"},
        "innovation_rad": _num("measurement innovation, rad"),
        "nis": _num("normalised innovation squared"),
    }),
    "/plant/truth": ("sma_hil.PlantTruth", {
        "seq": _SEQ,
        "theta_rad": _num("true arm angle, rad"),
        "omega_rad_s": _num("true arm angular velocity, rad/s"),
        "sigma_MPa": _num("true wire stress, MPa"),
        "temp_C": _num("true wire temperature, degC"),
        "xi": _num("martensite fraction"),
        "strain": _num("wire strain"),
    }),
    "/loop/timing": ("sma_hil.LoopTiming", {
        "cycle": _int("control cycle index"),
        "latency_us": _num("encoder frame received to command sent, us"),
        "period_us": _num("time since the previous cycle, us"),
        "deadline_miss": {"type": "boolean", "description": "the command was late"},
        "arrival_us": _num("how long past its slot the host waited for the encoder frame, us "
                           "(null in lockstep)"),
        "late_arrival": {"type": "boolean",
                         "description": "a deadline miss whose larger part was the frame "
                                        "coming late, not the host answering late"},
    }),
    "/can/frames": ("sma_hil.CanFrame", {
        "id": _int("CAN arbitration id"),
        "dlc": _int("data length, bytes"),
        "data_hex": {"type": "string", "pattern": "^([0-9a-f]{2})*$",
                     "description": "payload as lower-case hex"},
        "dir": {"type": "string", "enum": list(DIRECTIONS),
                "description": "rx: received by the host, tx: sent by the host"},
    }),
    "/events": ("sma_hil.Event", {
        "level": {"type": "string", "enum": list(LEVELS)},
        "kind": {"type": "string", "description": "machine-readable kind, e.g. trip, fault"},
        "message": {"type": "string"},
    }),
}

TOPIC_NAMES = tuple(TOPICS)
ENCODER, COMMAND, EKF, TRUTH, TIMING, FRAME, EVENT = range(len(TOPIC_NAMES))
#: The states /ekf/state estimates and /plant/truth gives, in the order of both topics' fields.
STATES = ("theta_rad", "omega_rad_s", "sigma_MPa", "temp_C")


#: The events again, for Foxglove's Log panel (which reads only this schema): every message on
#: ``/events`` has its twin here, at the same log time, written by the writer process.
LOG_TOPIC = "/events/log"
LOG_SCHEMA_NAME = "foxglove.Log"
#: An event's level as Foxglove's LogLevel (0 UNKNOWN, 1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR,
#: 5 FATAL).
FOXGLOVE_LEVELS = {"info": 2, "warning": 3, "error": 4}


def log_schema() -> dict[str, Any]:
    """The JSON schema (draft 2020-12) of :data:`LOG_TOPIC`'s messages: Foxglove's Log with
    the event's kind as its ``name``, no source ``file`` (empty) and ``line`` 0."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema", "title": LOG_SCHEMA_NAME,
        "description": "an sma-hil event as a Foxglove log message", "type": "object",
        "properties": {
            "timestamp": {"type": "object", "description": "the event's log time",
                          "properties": {"sec": _int("seconds"),
                                         "nsec": {**_int("nanoseconds"), "maximum": 999999999}},
                          "required": ["sec", "nsec"], "additionalProperties": False},
            "level": {"type": "integer", "enum": sorted(FOXGLOVE_LEVELS.values()),
                      "description": "Foxglove's LogLevel: 2 info, 3 warning, 4 error"},
            "message": {"type": "string"},
            "name": {"type": "string", "description": "the event's kind"},
            "file": {"type": "string", "description": "always empty"},
            "line": {**_int("always 0"), "maximum": 0},
        },
        "required": ["timestamp", "level", "message", "name", "file", "line"],
        "additionalProperties": False}


#: What the emulated rig applied, for its own live view (``sma-hil emulate --live``): not a
#: topic of the log. /rig/command is what the host commanded (with its controller's reference,
#: which the rig never sees); this is each valid PWM_CMD the rig applied and the voltage its
#: PWM stage then delivers.
APPLIED_TOPIC = "/rig/applied"
APPLIED_SCHEMA_NAME = "sma_hil.AppliedCommand"
APPLIED_FIELDS: dict[str, dict[str, Any]] = {
    "seq": _int("the encoder sample the command answers"),
    "duty": _num("PWM duty in [0, 1], as received"),
    "enable": {"type": "boolean", "description": "the command's enable, as received"},
    "voltage_V": _num("effective voltage the PWM stage delivers from then on, V (0 unless "
                      "running and enabled; with the supply as it is, a sag included)"),
}


_APPLIED_TEMPLATE = '{"seq":%d,"duty":%s,"enable":%s,"voltage_V":%s}'


def applied_schema() -> dict[str, Any]:
    """The JSON schema (draft 2020-12) of :data:`APPLIED_TOPIC`'s messages."""
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": APPLIED_SCHEMA_NAME, "type": "object", "properties": APPLIED_FIELDS,
            "required": list(APPLIED_FIELDS), "additionalProperties": False}


def encode_applied(seq: int, duty: float, enable: bool, voltage_V: float) -> bytes:
    """The JSON bytes of one :data:`APPLIED_TOPIC` message."""
    return _json(_APPLIED_TEMPLATE % (seq, duty, "true" if enable else "false", voltage_V))


def encode_log(log_time_ns: int, level: str, kind: str, message: str) -> bytes:
    """The JSON bytes of the :data:`LOG_TOPIC` twin of an event (already checked by
    :func:`encode_event`)."""
    sec, nsec = divmod(log_time_ns, 1_000_000_000)
    return json.dumps({"timestamp": {"sec": sec, "nsec": nsec},
                       "level": FOXGLOVE_LEVELS[level], "message": message, "name": kind,
                       "file": "", "line": 0}).encode()


def schema_of(topic: str) -> dict[str, Any]:
    """The JSON schema (draft 2020-12) of ``topic``'s messages."""
    name, props = TOPICS[topic]
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": name,
            "type": "object", "properties": props, "required": list(props),
            "additionalProperties": False}


# JSON templates in field order. No field name contains "nan", "inf" or "None", so those
# substrings in a formatted message can only come from a non-finite number or a None.
_TEMPLATES = (
    '{"seq":%d,"counts":%d,"theta_rad":%s,"rig_time_us":%d}',
    '{"seq":%d,"duty":%s,"voltage_V":%s,"reference_rad":%s}',
    '{"seq":%d,"theta_rad":%s,"omega_rad_s":%s,"sigma_MPa":%s,"temp_C":%s,'
    '"var":[%s,%s,%s,%s],"innovation_rad":%s,"nis":%s}',
    '{"seq":%d,"theta_rad":%s,"omega_rad_s":%s,"sigma_MPa":%s,"temp_C":%s,"xi":%s,"strain":%s}',
    '{"cycle":%d,"latency_us":%s,"period_us":%s,"deadline_miss":%s,"arrival_us":%s,'
    '"late_arrival":%s}',
    '{"id":%d,"dlc":%d,"data_hex":"%s","dir":"%s"}',
)
_NULLS = re.compile(r"(?<=[:,\[])(?:-?nan|-?inf|None)(?=[,\]}])")


def _json(text: str) -> bytes:
    if "nan" in text or "inf" in text or "None" in text:
        text = _NULLS.sub("null", text)
    return text.encode()


def _is_number(v: Any) -> bool:
    t = type(v)
    if t is float or t is int or v is None:
        return True
    dtype = getattr(v, "dtype", None)          # numpy scalars
    return dtype is not None and dtype.kind in "iuf"


_PLAIN_NUMBERS = frozenset({float, int})


_non_plain = 0


def non_plain_count() -> int:
    """How many messages the encoders of this process have passed holding a number that is not
    a plain float or int (None, a numpy scalar). The log holds each number as its text, which
    for such a number may read back as another float than its own (numpy's float32, say): the
    writer's figures take the numbers of a batch without any straight, and the others through
    their text."""
    return _non_plain


def _check_numbers(values: tuple[Any, ...]) -> tuple[Any, ...]:
    """``values`` if each formats as a JSON number or null (a bool or a string would not)."""
    global _non_plain
    if not _PLAIN_NUMBERS.issuperset(map(type, values)):
        for v in values:
            if not _is_number(v):
                raise TypeError(f"not a number: {v!r}")
        _non_plain += 1
    return values


def _encode_encoder(it: tuple) -> bytes:
    return _json(_TEMPLATES[ENCODER] % _check_numbers(it[2:6]))


def _encode_command(it: tuple) -> bytes:
    return _json(_TEMPLATES[COMMAND] % _check_numbers(it[2:6]))


def _encode_ekf(it: tuple) -> bytes:
    snapshot = tuple(it[3])
    if len(snapshot) != 10:
        raise ValueError(f"EKF snapshot has {len(snapshot)} values, expected 10")
    return _json(_TEMPLATES[EKF] % _check_numbers((it[2], *snapshot)))


def _encode_truth(it: tuple) -> bytes:
    return _json(_TEMPLATES[TRUTH] % _check_numbers(it[2:9]))


def _encode_timing(it: tuple) -> bytes:
    _check_numbers((*it[2:5], it[6]))
    return _json(_TEMPLATES[TIMING] % (it[2], it[3], it[4], "true" if it[5] else "false",
                                       it[6], "true" if it[7] else "false"))


def _encode_frame(it: tuple) -> bytes:
    direction = it[4]
    if direction not in DIRECTIONS:
        raise ValueError(f"frame direction {direction!r} is not 'rx' or 'tx'")
    if isinstance(it[3], int):
        raise TypeError("frame data must be bytes")
    data = bytes(it[3])
    return (_TEMPLATES[FRAME] % (it[2], len(data), data.hex(), direction)).encode()


def encode_event(it: tuple) -> bytes:
    level, kind, message = it[2:5]
    if level not in LEVELS:
        raise ValueError(f"event level {level!r} is not one of {', '.join(LEVELS)}")
    if not isinstance(kind, str) or not isinstance(message, str):
        raise TypeError("event kind and message must be strings")
    return json.dumps({"level": level, "kind": kind, "message": message}).encode()


ENCODERS: tuple[Callable[[tuple], bytes], ...] = (
    _encode_encoder, _encode_command, _encode_ekf, _encode_truth, _encode_timing, _encode_frame,
    encode_event)


def encode_message(topic: str, *fields: Any) -> bytes:
    """The JSON bytes the recorder writes for one message on ``topic`` (fields in the order of
    the hand-off method, without the log time). For tools and benchmarks; raises on bad input."""
    code = TOPIC_NAMES.index(topic)
    return ENCODERS[code]((code, 0, *fields))
