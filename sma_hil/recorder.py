"""The MCAP recorder: every signal of a run, written off the control cycle by its own process.

One file per run, JSON messages with a ``jsonschema`` schema per channel (the topics and fields
of the log contract in docs/LOG.md, :data:`TOPICS`), a metadata record ``sma_hil`` (version, full
configuration TOML, bus, whether CAN frames are recorded) and attachments (the DBC).

The hand-off methods (:meth:`Recorder.encoder`, :meth:`~Recorder.command`, ...) run on the
control cycle: each appends one tuple to a local list (no JSON, no disk, no lock; safe from
several threads). Once ``_BATCH`` messages are held, the next data hand-off (encoder, command,
ekf, truth, timing: on the loop's cycle they all come after the command is sent) pickles the
list and writes it to a pipe read by a writer process (:mod:`sma_hil.recorder_child`), which
formats JSON and writes through the ``mcap`` library with its own interpreter on its own core:
the serialisation does not hold this process's GIL. :meth:`~Recorder.frame` and
:meth:`~Recorder.event` only append (a received frame and a rejection come before the command;
the emulator thread logs events) unless ``queue_size`` messages are held. A small flusher
thread passes on what has been held longer than ``_HOLD_S`` (hand-offs that stopped, or come
too slowly to fill a batch); it wakes every ``_HOLD_S`` and mostly finds nothing to do.

The pipe's write end is non-blocking: while it is full (the writer stalls) messages stay in
the list, and beyond ``queue_size`` of them the newest are dropped and counted; the writer logs
an event of kind ``queue_overflow`` carrying the count. A message that does not fit the
contract (a NaN log time, a snapshot of the wrong length, an unknown level, a value that cannot
be pickled) is counted and logged as ``invalid_message``. Nothing is lost silently.

Crash safety: the writer closes the current chunk and flushes and fsyncs the file at least every
``flush_interval_s``. :meth:`Recorder.close` (idempotent, also run at interpreter exit) passes
on what is held and waits for the writer to write the summary and index: every graceful stop
leaves a valid file. If this process is killed, the writer sees its input end, logs a
``recorder_input_lost`` event and still finishes a valid file, without what had not been passed
on (at most about ``_HOLD_S`` of hand-offs); if the writer is killed too, every completed chunk
stays readable and at most about ``flush_interval_s`` of the tail is lost.

Usage::

    with Recorder("run.mcap", config_toml=config.dumps(cfg), bus="virtual:sma-hil",
                  attachments={"sma_hil.dbc": dbc_bytes}) as rec:
        rec.encoder(t_ns, seq, counts, theta_rad, rig_time_us)
        ...
    print(rec.stats)

Offline and lockstep producers pass ``blocking=True``: a batch is then written to the pipe
with a blocking write (back-pressure) instead of being held and dropped. Never use that on a
real-time control cycle.
"""

from __future__ import annotations

import atexit
import fcntl
import json
import math
import os
import pickle
import re
import select
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, BinaryIO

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
    '{"seq":%d,"duty":%s,"voltage_V":%s,"reference_rad":%s}',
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
    return _json(_TEMPLATES[_CMD] % _check_numbers(it[2:6]))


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
    """Why the writer stopped early (e.g. a full disk, its process died), or None."""

    @property
    def total_written(self) -> int:
        return sum(self.written.values())


_NO_ATTACHMENTS: Mapping[str, bytes] = MappingProxyType({})
_BATCH = 256           # messages per pipe write
_MAX_FRAME = 4096      # most messages pickled into one frame (bounds one hand-off's work)
_HOLD_S = 0.05         # longest a message waits here for a batch (the flusher's period)
_PIPE_BYTES = 1 << 20  # pipe capacity asked for (Linux; the default is 64 kB)
_START_TIMEOUT_S = 60.0
_PROTOCOL = pickle.HIGHEST_PROTOCOL
_CHILD = f"{__package__}.recorder_child"
_PACKAGE_PARENT = str(Path(__file__).resolve().parent.parent)

#: Wire format to the writer process: each frame is this header (payload bytes, message
#: count) and a pickle: first the file's specification (a dict), then batches
#: ``(messages, dropped per topic so far, latest dropped log time, final)``.
FRAME_HEADER = struct.Struct("<II")
#: Code of a message that could not be pickled, sent as ``(UNSENDABLE, topic code, reason)``.
UNSENDABLE = len(_TOPIC_NAMES)

_monotonic = time.monotonic


def _sendable(items: list[tuple]) -> list[tuple]:
    """``items`` with each message that cannot be pickled replaced by an UNSENDABLE record."""
    out = []
    for item in items:
        try:
            pickle.dumps(item, _PROTOCOL)
        except Exception as exc:  # any pickling failure: the writer counts it as invalid
            item = (UNSENDABLE, item[0], f"cannot be passed on: {type(exc).__name__}: {exc}")
        out.append(item)
    return out


class Recorder:
    """Records one run into an MCAP file; see the module docstring.

    ``queue_size`` bounds the messages held in this process while the writer's pipe is full;
    ``chunk_size_bytes`` is the uncompressed size at which a chunk is closed;
    ``flush_interval_s`` the longest time a chunk stays open (the most a crash of the writer
    process can lose); ``can_frames`` False ignores :meth:`frame`; ``blocking`` True waits for
    the writer instead of dropping (offline and lockstep producers).
    """

    def __init__(self, path: str | Path, *, config_toml: str, bus: str,
                 attachments: Mapping[str, bytes] = _NO_ATTACHMENTS, queue_size: int = 65536,
                 chunk_size_bytes: int = 262144, flush_interval_s: float = 1.0,
                 can_frames: bool = True, blocking: bool = False) -> None:
        if queue_size < 1 or chunk_size_bytes < 1 or not flush_interval_s > 0:
            raise ValueError("queue_size, chunk_size_bytes and flush_interval_s must be > 0")
        self.path = Path(path)
        self._spec = {"path": os.path.abspath(self.path), "config_toml": config_toml,
                      "bus": bus, "attachments": {k: bytes(v) for k, v in attachments.items()},
                      "chunk_size_bytes": chunk_size_bytes, "flush_interval_s": flush_interval_s,
                      "can_frames": can_frames}
        self._cap = queue_size
        self._batch = min(_BATCH, queue_size)
        self._hold_s = min(_HOLD_S, flush_interval_s / 4)
        self._can_frames = can_frames
        self._blocking = blocking
        self._buf: list[tuple] = []
        self._send_at = self._batch        # a hand-off sends when the list is this long
        self._send_by = float("inf")       # the flusher sends what is held at this time
        self._flusher: threading.Thread | None = None
        self._stop_flusher = threading.Event()
        self._lock = threading.Lock()      # one sender at a time (hand-offs never wait)
        n = len(_TOPIC_NAMES)
        self._dropped = [0] * n
        self._drop_time_ns = 0
        self._pending: memoryview | None = None   # a frame not yet fully written
        self._pending_n = 0
        self._lost = 0                     # messages not passed on: the writer had ended
        self._proc: subprocess.Popen | None = None
        self._wfd: int | None = None       # the writer's input
        self._rfd: int | None = None       # the writer's reports
        self._report_lock = threading.Lock()
        self._reports = bytearray()
        self._stderr: BinaryIO | None = None
        self._written = [0] * n
        self._invalid = 0
        self._writer_error: str | None = None   # as the writer last reported it
        self._gone: str | None = None            # why writing to the writer failed
        self._error: str | None = None           # the final word, at close
        self._finished = False             # the writer's final report arrived
        self._closed = False
        self._done = False

    # -- hand-off (control cycle) -------------------------------------------------------------

    def encoder(self, log_time_ns: int, seq: int, counts: int, theta_rad: float,
                rig_time_us: int) -> None:
        """An encoder sample as decoded (theta in rad, the rig's timestamp in us)."""
        buf = self._buf
        buf.append((_ENC, log_time_ns, seq, counts, theta_rad, rig_time_us))
        if len(buf) >= self._send_at:
            self._send()

    def command(self, log_time_ns: int, seq: int, duty: float, voltage_V: float,
                reference_rad: float = math.nan) -> None:
        """The command sent for sample ``seq``: PWM duty in [0, 1], its voltage in V and the
        controller's angle reference in rad (nan, logged as null: open loop)."""
        buf = self._buf
        buf.append((_CMD, log_time_ns, seq, duty, voltage_V, reference_rad))
        if len(buf) >= self._send_at:
            self._send()

    def ekf(self, log_time_ns: int, seq: int, snapshot: tuple[float, ...]) -> None:
        """The estimate after sample ``seq``: (theta_rad, omega_rad_s, sigma_MPa, temp_C,
        var0..var3, innovation_rad, nis); NaN is recorded as null."""
        buf = self._buf
        buf.append((_EKF, log_time_ns, seq, snapshot))
        if len(buf) >= self._send_at:
            self._send()

    def truth(self, log_time_ns: int, seq: int, theta_rad: float, omega_rad_s: float,
              sigma_MPa: float, temp_C: float, xi: float, strain: float) -> None:
        """The emulated plant's true state at sample ``seq``."""
        buf = self._buf
        buf.append((_TRUTH, log_time_ns, seq, theta_rad, omega_rad_s, sigma_MPa, temp_C, xi,
                    strain))
        if len(buf) >= self._send_at:
            self._send()

    def timing(self, log_time_ns: int, cycle: int, latency_us: float, period_us: float,
               deadline_miss: bool) -> None:
        """One control cycle's latency (frame received to command sent) and period, in us."""
        buf = self._buf
        buf.append((_TIMING, log_time_ns, cycle, latency_us, period_us, deadline_miss))
        if len(buf) >= self._send_at:
            self._send()

    def frame(self, log_time_ns: int, frame_id: int, data: bytes, direction: str) -> None:
        """A CAN frame, ``direction`` "rx" or "tx"; ``data`` must not be mutated afterwards.
        Ignored when the recorder was built with ``can_frames=False``."""
        if not self._can_frames:
            return
        buf = self._buf
        buf.append((_FRAME, log_time_ns, frame_id, data, direction))
        if len(buf) >= self._cap:
            self._send()

    def event(self, log_time_ns: int, level: str, kind: str, message: str) -> None:
        """An event: ``level`` "info", "warning" or "error"; ``kind`` e.g. "trip", "fault"."""
        buf = self._buf
        buf.append((_EVENT, log_time_ns, level, kind, message))
        if len(buf) >= self._cap:
            self._send()

    # -- passing batches on (a hand-off that finds a batch due, or the flusher) ---------------

    def _send(self) -> None:
        if not self._lock.acquire(self._blocking):
            return              # another thread is sending; it or a later hand-off takes these
        try:
            if self._wfd is None:
                self._hold()
            elif self._blocking:
                self._write_all()
            else:
                self._write_some()
        finally:
            self._lock.release()

    def _hold(self) -> None:
        """No writer to send to: before start hold (and drop beyond the queue size), after
        close ignore, after the writer died count as lost."""
        buf = self._buf
        if self._closed:
            del buf[:]
        elif self._proc is not None:
            n = len(buf)
            del buf[:n]
            self._lost += n
        else:
            self._drop_beyond_queue()
        self._send_at = min(len(buf) + self._batch, self._cap + 1)
        self._send_by = float("inf")

    def _drop_beyond_queue(self) -> None:
        buf, cap, dropped = self._buf, self._cap, self._dropped
        while len(buf) > cap:
            item = buf.pop()            # the newest go, as from a full queue
            dropped[item[0]] += 1
            t = item[1]
            if type(t) is int and t > self._drop_time_ns:
                self._drop_time_ns = t

    def _next_frame(self, final: bool = False) -> None:
        """Pickle the oldest messages (at most ``_MAX_FRAME``) into the pending frame."""
        buf = self._buf
        n = min(len(buf), _MAX_FRAME)
        items = buf[:n]
        body = (items, tuple(self._dropped), self._drop_time_ns, final)
        try:
            payload = pickle.dumps(body, _PROTOCOL)
        except Exception:  # some message cannot be pickled: send the rest, flag that one
            payload = pickle.dumps((_sendable(items), *body[1:]), _PROTOCOL)
        self._pending = memoryview(FRAME_HEADER.pack(len(payload), n) + payload)
        self._pending_n = n
        del buf[:n]

    def _write_some(self) -> None:
        """Non-blocking: write what the pipe takes, hold the rest, drop beyond the queue."""
        buf = self._buf
        try:
            while True:
                pending = self._pending
                if pending is not None:
                    n = os.write(self._wfd, pending)
                    if n < len(pending):
                        self._pending = pending[n:]
                        break
                    self._pending = None
                if not buf:
                    break
                self._next_frame()
        except BlockingIOError:
            pass                        # the pipe is full: hold and retry at a later hand-off
        except OSError as exc:
            self._writer_gone(exc)
            return
        self._drop_beyond_queue()
        self._send_at = self._batch if self._pending is None and not buf else \
            min(len(buf) + self._batch, self._cap + 1)
        self._send_by = _monotonic() + self._hold_s

    def _write_all(self, final: bool = False) -> None:
        """Blocking: write every message held (and with ``final`` the closing frame)."""
        buf = self._buf
        fd = self._wfd
        try:
            while True:
                pending = self._pending
                while pending is not None:
                    n = os.write(fd, pending)
                    pending = self._pending = pending[n:] if n < len(pending) else None
                if buf:
                    self._next_frame()
                elif final:
                    self._next_frame(final=True)
                    final = False
                else:
                    break
        except OSError as exc:
            self._writer_gone(exc)
            return
        self._send_at = self._batch
        self._send_by = _monotonic() + self._hold_s

    def _writer_gone(self, exc: OSError) -> None:
        """The pipe broke: the writer died. What is held or half-sent is lost (counted)."""
        os.close(self._wfd)
        self._wfd = None
        buf = self._buf
        n = len(buf)
        del buf[:n]
        self._lost += n + (self._pending_n if self._pending is not None else 0)
        self._pending = None
        self._send_at = self._batch
        self._send_by = float("inf")
        self._gone = f"the writer process ended early ({exc.strerror or exc})"

    # -- life cycle ---------------------------------------------------------------------------

    def start(self) -> None:
        """Start the writer process, which opens the file and writes header, schemas, channels,
        metadata and attachments. An unwritable path raises :class:`InputError` (one line)."""
        if self._proc is not None or self._closed:
            raise RuntimeError("Recorder.start() called after start or close")
        self._spawn()
        try:
            spec = pickle.dumps(self._spec, _PROTOCOL)
            self._pending = memoryview(FRAME_HEADER.pack(len(spec), 0) + spec)
            self._write_all()
            reply = self._wfd is not None and self._read_line(_START_TIMEOUT_S)
        except BaseException:
            self._abandon()
            raise
        if not reply or "strerror" in reply:
            why = self._start_failure(reply)
            self._abandon()
            if reply:
                raise InputError(f"cannot write {self.path}: {reply['strerror']}")
            raise RuntimeError(f"the recorder's writer process did not start: {why}")
        os.set_blocking(self._wfd, self._blocking)
        self._send_by = _monotonic() + self._hold_s
        atexit.register(self.close)
        if self._buf:
            self._send()            # hand-offs made before start
        self._flusher = threading.Thread(target=self._flush_held, daemon=True,
                                         name=f"recorder-flusher:{self.path.name}")
        self._flusher.start()

    def _flush_held(self) -> None:
        """Every ``_HOLD_S``: pass on what hand-offs left held longer than that (when they
        stop, or come too slowly to fill a batch). Mostly it wakes, finds nothing, sleeps."""
        while not self._stop_flusher.wait(self._hold_s):
            if (self._buf or self._pending is not None) and _monotonic() >= self._send_by:
                self._send()

    def _spawn(self) -> None:
        child_in, self._wfd = os.pipe()
        self._rfd, child_out = os.pipe()
        set_size = getattr(fcntl, "F_SETPIPE_SZ", None)
        if set_size is not None:
            try:
                fcntl.fcntl(self._wfd, set_size, _PIPE_BYTES)
            except OSError:
                pass                # keep the default capacity
        self._stderr = tempfile.TemporaryFile()
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(
            p for p in (_PACKAGE_PARENT, env.get("PYTHONPATH")) if p)
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-P", "-m", _CHILD], stdin=child_in, stdout=child_out,
                stderr=self._stderr, env=env, start_new_session=True)
        except BaseException:
            self._abandon()
            raise
        finally:
            os.close(child_in)
            os.close(child_out)

    def _start_failure(self, reply: dict | bool | None) -> str:
        if self._proc is not None and self._proc.poll() is None and not reply:
            return f"no answer within {_START_TIMEOUT_S:g} s"
        return self._stderr_tail() or self._gone or "it exited"

    def _stderr_tail(self) -> str:
        if self._stderr is None:
            return ""
        self._stderr.seek(0)
        lines = self._stderr.read().decode(errors="replace").strip().splitlines()
        return lines[-1] if lines else ""

    def _abandon(self) -> None:
        """After a failed start: stop the writer process and release everything."""
        for fd in (self._wfd, self._rfd):
            if fd is not None:
                os.close(fd)
        self._wfd = self._rfd = None
        self._pending = None
        if self._proc is not None:
            if self._proc.poll() is None:
                self._proc.kill()
            self._proc.wait()
            self._proc = None
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None

    def _read_line(self, timeout_s: float) -> dict | None:
        """The writer's next report line (blocking up to ``timeout_s``), or None at its end."""
        deadline = _monotonic() + timeout_s
        while b"\n" not in self._reports:
            left = deadline - _monotonic()
            if left <= 0 or not select.select([self._rfd], [], [], left)[0]:
                return None
            chunk = os.read(self._rfd, 65536)
            if not chunk:
                return None
            self._reports += chunk
        line, _, rest = bytes(self._reports).partition(b"\n")
        self._reports[:] = rest
        return json.loads(line)

    def _poll_reports(self, until_end: bool) -> None:
        """Apply the writer's reports available now (``until_end``: up to its last)."""
        with self._report_lock:
            fd = self._rfd
            if fd is None:
                return
            while until_end or select.select([fd], [], [], 0)[0]:
                chunk = os.read(fd, 65536)
                if not chunk:
                    os.close(fd)
                    self._rfd = None
                    break
                self._reports += chunk
            *lines, rest = bytes(self._reports).split(b"\n")
            self._reports[:] = rest
            for line in lines:
                report = json.loads(line)
                self._written = report["written"]
                self._invalid = report["invalid"]
                self._writer_error = report["error"]
                self._finished = self._finished or report.get("final", False)

    def close(self) -> RecorderStats:
        """Pass on what is held, wait for the writer to write the summary and index and close
        the file; idempotent. Returns the final statistics (check ``error``). Hand-offs after
        close are ignored."""
        self._closed = True
        if self._proc is None or self._done:
            return self.stats
        self._stop_flusher.set()
        if self._flusher is not None and self._flusher is not threading.current_thread():
            self._flusher.join()
        with self._lock:
            if self._wfd is not None:
                os.set_blocking(self._wfd, True)
                self._write_all(final=True)
            if self._wfd is not None:
                os.close(self._wfd)
                self._wfd = None
            else:                   # the writer is gone: what is held is lost
                self._lost += len(self._buf)
            del self._buf[:]
        self._poll_reports(until_end=True)
        code = self._proc.wait()
        error = self._writer_error
        if not self._finished:
            tail = self._stderr_tail()
            error = f"the writer process ended without finishing the file (exit code {code})" \
                f"{': ' + tail if tail else ''}"
        if self._lost:
            error = f"{error}; {self._lost} messages not written"
        self._error = error
        self._stderr.close()
        self._done = True
        atexit.unregister(self.close)
        return self.stats

    def __enter__(self) -> Recorder:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def writer_pid(self) -> int | None:
        """The writer process's id (None before start)."""
        return None if self._proc is None else self._proc.pid

    @property
    def stats(self) -> RecorderStats:
        """Messages written per topic (as last reported by the writer: after each flush, and
        finally at close), dropped and invalid counts, writer error."""
        if not self._done:
            self._poll_reports(until_end=False)
        error = self._error if self._done else self._writer_error or self._gone
        return RecorderStats(written=dict(zip(_TOPIC_NAMES, self._written, strict=True)),
                             dropped=sum(self._dropped), invalid=self._invalid, error=error)
