"""The MCAP recorder: every signal of a run, written off the control cycle by its own process.

One file per run, JSON messages with a ``jsonschema`` schema per channel (the topics and fields
of the log contract in docs/LOG.md, :data:`TOPICS`), a metadata record ``sma_hil`` (version, full
configuration TOML, bus, whether CAN frames are recorded) and attachments (the DBC).

The hand-off methods (:meth:`Recorder.encoder`, :meth:`~Recorder.command`, ...) run on the
control cycle: each appends one tuple to a local list (no JSON, no disk, no lock; safe from
several threads). Once ``_BATCH`` messages are held, the next data hand-off (encoder, command,
ekf, truth, timing: on the loop's cycle they all come after the command is sent) pickles the
list and writes it to a pipe read by a writer process (:mod:`sma_hil.log.writer`), which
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
import select
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import BinaryIO

from ..errors import InputError
from . import pipe
from .schema import COMMAND, EKF, ENCODER, EVENT, FRAME, TIMING, TOPIC_NAMES, TRUTH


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
_CHILD = f"{__package__}.writer"
_PACKAGE_PARENT = str(Path(__file__).resolve().parents[2])

_monotonic = time.monotonic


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
        n = len(TOPIC_NAMES)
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
        buf.append((ENCODER, log_time_ns, seq, counts, theta_rad, rig_time_us))
        if len(buf) >= self._send_at:
            self._send()

    def command(self, log_time_ns: int, seq: int, duty: float, voltage_V: float,
                reference_rad: float = math.nan) -> None:
        """The command sent for sample ``seq``: PWM duty in [0, 1], its voltage in V and the
        controller's angle reference in rad (nan, logged as null: open loop)."""
        buf = self._buf
        buf.append((COMMAND, log_time_ns, seq, duty, voltage_V, reference_rad))
        if len(buf) >= self._send_at:
            self._send()

    def ekf(self, log_time_ns: int, seq: int, snapshot: tuple[float, ...]) -> None:
        """The estimate after sample ``seq``: (theta_rad, omega_rad_s, sigma_MPa, temp_C,
        var0..var3, innovation_rad, nis); NaN is recorded as null."""
        buf = self._buf
        buf.append((EKF, log_time_ns, seq, snapshot))
        if len(buf) >= self._send_at:
            self._send()

    def truth(self, log_time_ns: int, seq: int, theta_rad: float, omega_rad_s: float,
              sigma_MPa: float, temp_C: float, xi: float, strain: float) -> None:
        """The emulated plant's true state at sample ``seq``."""
        buf = self._buf
        buf.append((TRUTH, log_time_ns, seq, theta_rad, omega_rad_s, sigma_MPa, temp_C, xi,
                    strain))
        if len(buf) >= self._send_at:
            self._send()

    def timing(self, log_time_ns: int, cycle: int, latency_us: float, period_us: float,
               deadline_miss: bool) -> None:
        """One control cycle's latency (frame received to command sent) and period, in us."""
        buf = self._buf
        buf.append((TIMING, log_time_ns, cycle, latency_us, period_us, deadline_miss))
        if len(buf) >= self._send_at:
            self._send()

    def frame(self, log_time_ns: int, frame_id: int, data: bytes, direction: str) -> None:
        """A CAN frame, ``direction`` "rx" or "tx"; ``data`` must not be mutated afterwards.
        Ignored when the recorder was built with ``can_frames=False``."""
        if not self._can_frames:
            return
        buf = self._buf
        buf.append((FRAME, log_time_ns, frame_id, data, direction))
        if len(buf) >= self._cap:
            self._send()

    def event(self, log_time_ns: int, level: str, kind: str, message: str) -> None:
        """An event: ``level`` "info", "warning" or "error"; ``kind`` e.g. "trip", "fault"."""
        buf = self._buf
        buf.append((EVENT, log_time_ns, level, kind, message))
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
            payload = pickle.dumps(body, pipe.PICKLE_PROTOCOL)
        except Exception:  # some message cannot be pickled: send the rest, flag that one
            payload = pickle.dumps((pipe.sendable(items), *body[1:]), pipe.PICKLE_PROTOCOL)
        self._pending = memoryview(pipe.FRAME_HEADER.pack(len(payload), n) + payload)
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
            spec = pickle.dumps(self._spec, pipe.PICKLE_PROTOCOL)
            self._pending = memoryview(pipe.FRAME_HEADER.pack(len(spec), 0) + spec)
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
        return RecorderStats(written=dict(zip(TOPIC_NAMES, self._written, strict=True)),
                             dropped=sum(self._dropped), invalid=self._invalid, error=error)
