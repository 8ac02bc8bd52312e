"""The MCAP recorder: every signal of a run, written off the control cycle.

One file per run, JSON messages with a ``jsonschema`` schema per channel (the topics and fields
of DESIGN.md's log contract, :data:`TOPICS`), a metadata record ``sma_hil`` (version, full
configuration TOML, bus, whether CAN frames are recorded) and attachments (the DBC).

The hand-off methods (:meth:`Recorder.encoder`, :meth:`~Recorder.command`, ...) run on the
control cycle: each builds one tuple and appends it to a bounded queue (under a microsecond; no
JSON, no disk, no lock; safe from several threads). A writer thread drains the queue in
batches, formats JSON, and writes through the ``mcap`` library. When the queue is full a
message is dropped and counted, and the writer logs an event of kind ``queue_overflow``
carrying the count; a message that does not fit the contract (a NaN log time, a snapshot of the
wrong length, an unknown level) is counted and logged as ``invalid_message``. Nothing is
lost silently.

Crash safety: the writer closes the current chunk and flushes and fsyncs the file at least every
``flush_interval_s``, so a killed process leaves every completed chunk readable and loses at most
about that much of the tail. :meth:`Recorder.close` (idempotent, also run at interpreter exit)
drains the queue and writes the summary and index: every graceful stop leaves a valid file.

Usage::

    with Recorder("run.mcap", config_toml=config.dumps(cfg), bus="virtual:sma-hil",
                  attachments={"sma_hil.dbc": dbc_bytes}) as rec:
        rec.encoder(t_ns, seq, counts, theta_rad, rig_time_us)
        ...
    print(rec.stats)

Offline producers (``simulate``, a replay) pass ``blocking=True``: a hand-off to a full queue
then waits for room instead of dropping. Never use that on the control cycle.
"""

from __future__ import annotations

import atexit
import json
import operator
import os
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, BinaryIO

from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from . import __version__
from .errors import InputError

METADATA_NAME = "sma_hil"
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

_TOPIC_NAMES = tuple(TOPICS)
_ENC, _CMD, _EKF, _TRUTH, _TIMING, _FRAME, _EVENT = range(len(_TOPIC_NAMES))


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
    '{"seq":%d,"duty":%s,"voltage_V":%s}',
    '{"seq":%d,"theta_rad":%s,"omega_rad_s":%s,"sigma_MPa":%s,"temp_C":%s,'
    '"var":[%s,%s,%s,%s],"innovation_rad":%s,"nis":%s}',
    '{"seq":%d,"theta_rad":%s,"omega_rad_s":%s,"sigma_MPa":%s,"temp_C":%s,"xi":%s,"strain":%s}',
    '{"cycle":%d,"latency_us":%s,"period_us":%s,"deadline_miss":%s}',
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


def _check_numbers(values: tuple[Any, ...]) -> tuple[Any, ...]:
    """``values`` if each formats as a JSON number or null (a bool or a string would not)."""
    if not _PLAIN_NUMBERS.issuperset(map(type, values)):
        for v in values:
            if not _is_number(v):
                raise TypeError(f"not a number: {v!r}")
    return values


def _encode_encoder(it: tuple) -> bytes:
    return _json(_TEMPLATES[_ENC] % _check_numbers(it[2:6]))


def _encode_command(it: tuple) -> bytes:
    return _json(_TEMPLATES[_CMD] % _check_numbers(it[2:5]))


def _encode_ekf(it: tuple) -> bytes:
    snapshot = tuple(it[3])
    if len(snapshot) != 10:
        raise ValueError(f"EKF snapshot has {len(snapshot)} values, expected 10")
    return _json(_TEMPLATES[_EKF] % _check_numbers((it[2], *snapshot)))


def _encode_truth(it: tuple) -> bytes:
    return _json(_TEMPLATES[_TRUTH] % _check_numbers(it[2:9]))


def _encode_timing(it: tuple) -> bytes:
    _check_numbers(it[2:5])
    return _json(_TEMPLATES[_TIMING] % (it[2], it[3], it[4], "true" if it[5] else "false"))


def _encode_frame(it: tuple) -> bytes:
    direction = it[4]
    if direction not in DIRECTIONS:
        raise ValueError(f"frame direction {direction!r} is not 'rx' or 'tx'")
    if isinstance(it[3], int):
        raise TypeError("frame data must be bytes")
    data = bytes(it[3])
    return (_TEMPLATES[_FRAME] % (it[2], len(data), data.hex(), direction)).encode()


def _encode_event(it: tuple) -> bytes:
    level, kind, message = it[2:5]
    if level not in LEVELS:
        raise ValueError(f"event level {level!r} is not one of {', '.join(LEVELS)}")
    if not isinstance(kind, str) or not isinstance(message, str):
        raise TypeError("event kind and message must be strings")
    return json.dumps({"level": level, "kind": kind, "message": message}).encode()


_ENCODERS: tuple[Callable[[tuple], bytes], ...] = (
    _encode_encoder, _encode_command, _encode_ekf, _encode_truth, _encode_timing, _encode_frame,
    _encode_event)


def encode_message(topic: str, *fields: Any) -> bytes:
    """The JSON bytes the recorder writes for one message on ``topic`` (fields in the order of
    the hand-off method, without the log time). For tools and benchmarks; raises on bad input."""
    code = _TOPIC_NAMES.index(topic)
    return _ENCODERS[code]((code, 0, *fields))


@dataclass(frozen=True)
class RecorderStats:
    """What the recorder has done so far."""

    written: Mapping[str, int]
    """Messages written to the file per topic (the recorder's own events included)."""
    dropped: int
    """Messages lost because the queue was full (each reported in a ``queue_overflow`` event)."""
    invalid: int
    """Messages not written because they did not fit the contract (``invalid_message`` events)."""
    error: str | None
    """Why the writer thread stopped early (e.g. a full disk), or None."""

    @property
    def total_written(self) -> int:
        return sum(self.written.values())


_NO_ATTACHMENTS: Mapping[str, bytes] = MappingProxyType({})
_BATCH = 32            # messages serialised between voluntary GIL releases
_POLL_S = 0.01         # writer sleep when the queue is empty
_TIME_LIMIT = 1 << 64  # MCAP times are unsigned 64-bit


def _media_type(name: str) -> str:
    return "text/plain" if name.lower().endswith((".dbc", ".toml", ".txt", ".md")) else \
        "application/octet-stream"


class Recorder:
    """Records one run into an MCAP file; see the module docstring.

    ``queue_size`` bounds the hand-off queue (messages); ``chunk_size_bytes`` is the uncompressed
    size at which a chunk is closed; ``flush_interval_s`` the longest time a chunk stays open
    (the most a killed process can lose); ``can_frames`` False ignores :meth:`frame`.
    """

    def __init__(self, path: str | Path, *, config_toml: str, bus: str,
                 attachments: Mapping[str, bytes] = _NO_ATTACHMENTS, queue_size: int = 65536,
                 chunk_size_bytes: int = 262144, flush_interval_s: float = 1.0,
                 can_frames: bool = True, blocking: bool = False) -> None:
        if queue_size < 1 or chunk_size_bytes < 1 or not flush_interval_s > 0:
            raise ValueError("queue_size, chunk_size_bytes and flush_interval_s must be > 0")
        self.path = Path(path)
        self._config_toml = config_toml
        self._bus = bus
        self._attachments = dict(attachments)
        self._cap = queue_size
        self._chunk_size = chunk_size_bytes
        self._flush_interval_s = flush_interval_s
        self._can_frames = can_frames
        self._blocking = blocking
        self._q: deque[tuple] = deque()
        n = len(_TOPIC_NAMES)
        self._written = [0] * n
        self._drop_lock = threading.Lock()
        self._dropped = [0] * n          # producers increment (under the lock), writer reads
        self._drop_time_ns = 0
        self._reported_drops = [0] * n
        self._invalid = 0
        self._invalid_reported = 0
        self._invalid_last = ""
        self._error: str | None = None
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._fh: BinaryIO | None = None
        self._writer: Writer | None = None
        self._channel_ids = [0] * n
        self._last_time_ns = 0

    # -- hand-off (control cycle) -------------------------------------------------------------

    def encoder(self, log_time_ns: int, seq: int, counts: int, theta_rad: float,
                rig_time_us: int) -> None:
        """An encoder sample as decoded (theta in rad, the rig's timestamp in us)."""
        item = (_ENC, log_time_ns, seq, counts, theta_rad, rig_time_us)
        if len(self._q) < self._cap:
            self._q.append(item)
        else:
            self._full(item)

    def command(self, log_time_ns: int, seq: int, duty: float, voltage_V: float) -> None:
        """The command sent for sample ``seq``: PWM duty in [0, 1] and its voltage in V."""
        item = (_CMD, log_time_ns, seq, duty, voltage_V)
        if len(self._q) < self._cap:
            self._q.append(item)
        else:
            self._full(item)

    def ekf(self, log_time_ns: int, seq: int, snapshot: tuple[float, ...]) -> None:
        """The estimate after sample ``seq``: (theta_rad, omega_rad_s, sigma_MPa, temp_C,
        var0..var3, innovation_rad, nis); NaN is recorded as null."""
        item = (_EKF, log_time_ns, seq, snapshot)
        if len(self._q) < self._cap:
            self._q.append(item)
        else:
            self._full(item)

    def truth(self, log_time_ns: int, seq: int, theta_rad: float, omega_rad_s: float,
              sigma_MPa: float, temp_C: float, xi: float, strain: float) -> None:
        """The emulated plant's true state at sample ``seq``."""
        item = (_TRUTH, log_time_ns, seq, theta_rad, omega_rad_s, sigma_MPa, temp_C, xi, strain)
        if len(self._q) < self._cap:
            self._q.append(item)
        else:
            self._full(item)

    def timing(self, log_time_ns: int, cycle: int, latency_us: float, period_us: float,
               deadline_miss: bool) -> None:
        """One control cycle's latency (frame received to command sent) and period, in us."""
        item = (_TIMING, log_time_ns, cycle, latency_us, period_us, deadline_miss)
        if len(self._q) < self._cap:
            self._q.append(item)
        else:
            self._full(item)

    def frame(self, log_time_ns: int, frame_id: int, data: bytes, direction: str) -> None:
        """A CAN frame, ``direction`` "rx" or "tx"; ``data`` must not be mutated afterwards.
        Ignored when the recorder was built with ``can_frames=False``."""
        if not self._can_frames:
            return
        item = (_FRAME, log_time_ns, frame_id, data, direction)
        if len(self._q) < self._cap:
            self._q.append(item)
        else:
            self._full(item)

    def event(self, log_time_ns: int, level: str, kind: str, message: str) -> None:
        """An event: ``level`` "info", "warning" or "error"; ``kind`` e.g. "trip", "fault"."""
        item = (_EVENT, log_time_ns, level, kind, message)
        if len(self._q) < self._cap:
            self._q.append(item)
        else:
            self._full(item)

    def _full(self, item: tuple) -> None:
        if self._closed:
            return
        if self._blocking:
            while len(self._q) >= self._cap and self._thread is not None \
                    and self._thread.is_alive():
                self._wake.set()
                time.sleep(0.0005)
            if len(self._q) < self._cap:
                self._q.append(item)
                return
        with self._drop_lock:
            self._dropped[item[0]] += 1
            if isinstance(item[1], int) and item[1] > self._drop_time_ns:
                self._drop_time_ns = item[1]

    # -- life cycle ---------------------------------------------------------------------------

    def start(self) -> None:
        """Open the file, write header, schemas, channels, metadata and attachments, and start
        the writer thread. An unwritable path raises :class:`InputError` (one line)."""
        if self._writer is not None:
            raise RuntimeError("Recorder.start() called twice")
        try:
            self._fh = self.path.open("wb")
        except OSError as exc:
            raise InputError(f"cannot write {self.path}: {exc.strerror}") from None
        try:
            self._write_head()
        except OSError as exc:
            try:
                self._fh.close()            # flushes the buffered head: fails the same way
            except OSError:
                pass
            raise InputError(f"cannot write {self.path}: {exc.strerror}") from None
        except BaseException:
            self._fh.close()
            raise
        self._thread = threading.Thread(target=self._run, name=f"recorder:{self.path.name}",
                                        daemon=True)
        self._thread.start()
        atexit.register(self.close)

    def _write_head(self) -> None:
        w = Writer(self._fh, chunk_size=self._chunk_size, compression=CompressionType.ZSTD,
                   enable_data_crcs=True)
        w.start(profile="", library=f"sma-hil/{__version__}; {LIBRARY_IDENTIFIER}")
        for code, topic in enumerate(_TOPIC_NAMES):
            schema_id = w.register_schema(TOPICS[topic][0], "jsonschema",
                                          json.dumps(schema_of(topic)).encode())
            self._channel_ids[code] = w.register_channel(topic, "json", schema_id)
        w.add_metadata(METADATA_NAME, {
            "version": __version__, "config": self._config_toml, "bus": self._bus,
            "can_frames": "true" if self._can_frames else "false"})
        now = time.time_ns()
        for name, data in self._attachments.items():
            w.add_attachment(now, now, name, _media_type(name), bytes(data))
        self._fh.flush()
        self._writer = w

    def close(self) -> RecorderStats:
        """Drain the queue, write the summary and index, close the file; idempotent. Returns
        the final statistics (check ``error``). Hand-offs after close are ignored."""
        self._closed = True
        thread = self._thread
        if thread is not None:
            self._stop.set()
            self._wake.set()
            while thread.is_alive():
                thread.join(0.1)
            atexit.unregister(self.close)
        return self.stats

    def __enter__(self) -> Recorder:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def stats(self) -> RecorderStats:
        """Messages written per topic so far, dropped and invalid counts, writer error."""
        return RecorderStats(written=dict(zip(_TOPIC_NAMES, self._written, strict=True)),
                             dropped=sum(self._dropped), invalid=self._invalid,
                             error=self._error)

    # -- writer thread ------------------------------------------------------------------------

    def _run(self) -> None:
        try:
            last_flush = time.monotonic()
            while True:
                stopping = self._stop.is_set()
                n = self._write_batch()
                self._report_losses()
                now = time.monotonic()
                if now - last_flush >= self._flush_interval_s:
                    self._flush()
                    last_flush = now
                if n == _BATCH:
                    time.sleep(0)
                elif n == 0:
                    if stopping:
                        break
                    self._wake.wait(_POLL_S)
                    self._wake.clear()
            self._writer.finish()
            self._sync()
        except Exception as exc:  # reported through stats.error
            self._error = f"{type(exc).__name__}: {exc}"
        finally:
            self._fh.close()

    def _write_batch(self) -> int:
        q = self._q
        add = self._writer.add_message
        encoders = _ENCODERS
        channels = self._channel_ids
        written = self._written
        n = 0
        while n < _BATCH and q:
            item = q.popleft()
            n += 1
            code = item[0]
            try:
                t = operator.index(item[1])
                if not 0 <= t < _TIME_LIMIT:
                    raise ValueError(f"log time {t} ns out of range")
                data = encoders[code](item)
            except (TypeError, ValueError, OverflowError) as exc:
                self._invalid += 1
                self._invalid_last = f"{_TOPIC_NAMES[code]}: {exc}"
                continue
            add(channels[code], t, data, t, written[code] & 0xFFFFFFFF)
            written[code] += 1
            if t > self._last_time_ns:
                self._last_time_ns = t
        return n

    def _report_losses(self) -> None:
        dropped = list(self._dropped)
        if dropped != self._reported_drops:
            new = [d - r for d, r in zip(dropped, self._reported_drops, strict=True)]
            self._reported_drops = dropped
            parts = ", ".join(f"{_TOPIC_NAMES[i]} {k}" for i, k in enumerate(new) if k)
            self._write_own_event(
                max(self._drop_time_ns, self._last_time_ns), "warning", "queue_overflow",
                f"recorder queue full: dropped {sum(new)} messages ({parts}); "
                f"{sum(dropped)} in total")
        if self._invalid != self._invalid_reported:
            new_invalid = self._invalid - self._invalid_reported
            self._invalid_reported = self._invalid
            self._write_own_event(
                self._last_time_ns, "error", "invalid_message",
                f"{new_invalid} messages did not fit the log contract and were not written "
                f"(last: {self._invalid_last}); {self._invalid} in total")

    def _write_own_event(self, log_time_ns: int, level: str, kind: str, message: str) -> None:
        data = _encode_event((_EVENT, log_time_ns, level, kind, message))
        self._writer.add_message(self._channel_ids[_EVENT], log_time_ns, data, log_time_ns,
                                 self._written[_EVENT] & 0xFFFFFFFF)
        self._written[_EVENT] += 1

    def _flush(self) -> None:
        self._writer.flush()
        self._sync()

    def _sync(self) -> None:
        self._fh.flush()
        os.fsync(self._fh.fileno())
