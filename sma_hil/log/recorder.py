"""The MCAP recorder: every signal of a run, written off the control cycle by its own process.

One file per run, JSON messages with a ``jsonschema`` schema per channel (the topics and fields
of the log contract in docs/LOG.md, :data:`TOPICS`), a metadata record ``sma_hil`` (version, full
configuration TOML, bus, whether CAN frames are recorded) and attachments (the DBC).

Three parts, one class each, under :class:`Recorder`:

- the hand-off (:class:`_HandOff`, the recorder's own methods :meth:`~Recorder.encoder`,
  :meth:`~Recorder.command`, ...) runs on the control cycle: each call appends one tuple to
  a local list (no JSON, no disk, no lock; safe from several threads). Once ``_BATCH``
  messages are held, the next data hand-off (encoder, command, ekf, truth, timing: on the
  loop's cycle they all come after the command is sent) passes the list on.
  :meth:`~Recorder.frame` and :meth:`~Recorder.event` only append (a received frame and a
  rejection come before the command; the emulator thread logs events) unless ``queue_size``
  messages are held. A small flusher thread passes on what has been held longer than
  ``_HOLD_S`` (or a quarter of ``flush_interval_s``, if shorter: hand-offs that stopped, or
  come too slowly to fill a batch); it wakes that often and mostly finds nothing to do;
- the transport (:class:`_Pipe`) pickles batches into frames (:mod:`sma_hil.log.pipe`) and
  writes them to a pipe read by the writer process (:mod:`sma_hil.log.writer`), which formats
  JSON and writes through foxglove-sdk's MCAP writer with its own interpreter on its own
  core: the serialisation does not hold this process's GIL;
- the supervision (:class:`_WriterProcess`) starts the writer, reads its reports (progress,
  and the final one with the file's review figures), waits for it and kills it when it does
  not finish in time.

The recorder's life is one :class:`RecorderState`: NEW, RUNNING, FAILED (the writer ended
before close), CLOSING, CLOSED.

The pipe's write end is non-blocking: while it is full (the writer stalls) messages stay in
the list, and beyond ``queue_size`` of them the newest are dropped and counted; the writer logs
an event of kind ``queue_overflow`` carrying the count. A message that does not fit the
contract (a NaN log time, a snapshot of the wrong length, an unknown level, a value that cannot
be pickled) is counted and logged as ``invalid_message``. Nothing is lost silently: at close,
however the writer ended, every message handed over is written, dropped, invalid or counted
not written (:class:`RecorderStats`).

Crash safety: the writer closes the current chunk and flushes and fsyncs the file at least every
``flush_interval_s``. :meth:`Recorder.close` (idempotent, also run at interpreter exit) passes
on what is held and waits (at most ``timeout_s``, then the writer is killed) for the writer to
write the summary and index: every graceful stop leaves a valid file. If this process is
killed, the writer sees its input end, logs a ``recorder_input_lost`` event and still finishes
a valid file, without what had not been passed on (at most about ``_HOLD_S`` of hand-offs); if
the writer is killed too, every completed chunk stays readable and at most about
``flush_interval_s`` of the tail is lost.

The run's summary: the writer keeps the review figures of what it writes
(:class:`sma_hil.log.summary.Figures`) and passes them back when it finishes the file;
:attr:`Recorder.figures` then equals :func:`sma_hil.log.review.summarize` of the file, without
reading it back.

Usage::

    with Recorder("run.mcap", config_toml=config.dumps(cfg), bus="virtual:sma-hil",
                  attachments={"sma_hil.dbc": dbc_bytes}) as rec:
        rec.encoder(t_ns, seq, counts, theta_rad, rig_time_us)
        ...
    print(rec.stats, rec.figures)

Offline and lockstep producers pass ``blocking=True``: a batch is then written to the pipe
with a blocking write (back-pressure) instead of being held and dropped. Never use that on a
real-time control cycle.
"""

from __future__ import annotations

import atexit
import enum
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
from typing import Any, BinaryIO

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
    handed: int = 0
    """Messages handed over (the hand-offs taken; frames ignored with ``can_frames=False`` and
    hand-offs after close are not)."""
    not_written: int = 0
    """Messages handed over that are neither written, dropped nor invalid: once closed, all of
    them (held or in the pipe when the writer ended, written after its last flush by a writer
    that was killed or failed); before, those known lost so far. Once closed,
    ``handed == hand_offs_written + dropped + invalid + not_written``."""
    own_events: int = 0
    """The recorder's own events among ``written["/events"]`` (``queue_overflow``,
    ``invalid_message``, ``recorder_input_lost``): written, not handed over."""

    @property
    def total_written(self) -> int:
        return sum(self.written.values())

    @property
    def hand_offs_written(self) -> int:
        """Messages handed over that are in the file (``total_written`` less the own events)."""
        return self.total_written - self.own_events


class RecorderState(enum.Enum):
    """Where a :class:`Recorder` is in its life."""

    NEW = "new"
    """Built, not started: hand-offs are held (the newest dropped beyond ``queue_size``)."""
    RUNNING = "running"
    """The writer process is writing the file."""
    FAILED = "failed"
    """The writer process ended before close: hand-offs are counted as not written."""
    CLOSING = "closing"
    """:meth:`Recorder.close` is finishing the file."""
    CLOSED = "closed"
    """Closed (``stats.error`` says how it ended), or its start failed: hand-offs are ignored."""


_NO_ATTACHMENTS: Mapping[str, bytes] = MappingProxyType({})
_BATCH = 256           # messages per pipe write
_MAX_FRAME = 4096      # most messages pickled into one frame (bounds one hand-off's work)
_HOLD_S = 0.05         # longest a message waits here for a batch (the flusher's period)
_PIPE_BYTES = 1 << 20  # pipe capacity asked for (Linux; the default is 64 kB)
_READ_BYTES = 65536
_START_TIMEOUT_S = 60.0
#: How long :meth:`Recorder.close` waits for the writer by default, s. The writer takes about
#: 10 us a message, so the most that can be waiting for it (the queue and a full pipe, about
#: 80000 messages) takes about a second; the rest is room for a loaded machine and a slow disk.
CLOSE_TIMEOUT_S = 60.0
_CHILD = f"{__package__}.writer"
_PACKAGE_PARENT = str(Path(__file__).resolve().parents[2])

_monotonic = time.monotonic


def _ended_early(exc: OSError) -> str:
    """Why the recorder stopped: writing to the writer process failed with ``exc``."""
    return f"the writer process ended early ({exc.strerror or exc})"


class _HandOff:
    """The control cycle's side: hand-off tuples ``(topic code, log time ns, *fields)`` held in
    a list, and the counts of those dropped beyond ``queue_size``. When a batch is due a
    hand-off calls :meth:`_send`, the recorder's: it passes on what is held."""

    def __init__(self, queue_size: int, can_frames: bool) -> None:
        self._buf: list[tuple] = []
        self._cap = queue_size
        self._batch = min(_BATCH, queue_size)
        self._send_at = self._batch        # a hand-off sends when the list is this long
        self._send_by = math.inf           # the flusher sends what is held at this time
        self._can_frames = can_frames
        self._dropped = [0] * len(TOPIC_NAMES)
        self._drop_time_ns = 0             # the latest log time of a dropped message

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

    def cycle(self, log_time_ns: int, seq: int, counts: int, theta_rad: float,
              rig_time_us: int, duty: float, voltage_V: float, reference_rad: float,
              frame_id: int, data: bytes, snapshot: tuple[float, ...], cycle: int,
              latency_us: float, period_us: float, deadline_miss: bool) -> None:
        """A control cycle's signals in one hand-off, all at ``log_time_ns``: as
        :meth:`encoder`, :meth:`command`, :meth:`frame` (the command's, "tx"), :meth:`ekf` and
        :meth:`timing`, in that order."""
        buf = self._buf
        buf.append((ENCODER, log_time_ns, seq, counts, theta_rad, rig_time_us))
        buf.append((COMMAND, log_time_ns, seq, duty, voltage_V, reference_rad))
        if self._can_frames:
            buf.append((FRAME, log_time_ns, frame_id, data, "tx"))
        buf.append((EKF, log_time_ns, seq, snapshot))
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

    def _send(self) -> None:
        """Pass on what is held (the recorder's)."""
        raise NotImplementedError

    def _hold(self) -> None:
        """Keep what is held, dropping beyond the queue size; the next batch is due a batch
        later."""
        self._drop_beyond_queue()
        self._send_at = min(len(self._buf) + self._batch, self._cap + 1)

    def _drop_beyond_queue(self) -> None:
        buf, cap, dropped = self._buf, self._cap, self._dropped
        while len(buf) > cap:
            item = buf.pop()            # the newest go, as from a full queue
            dropped[item[0]] += 1
            t = item[1]
            if type(t) is int and t > self._drop_time_ns:
                self._drop_time_ns = t

    def _discard(self) -> int:
        """Let go of everything held; returns how many messages that was."""
        buf = self._buf
        n = len(buf)
        del buf[:n]
        self._send_at = self._batch
        self._send_by = math.inf
        return n


class _Pipe:
    """The writer's input: frames (:data:`~sma_hil.log.pipe.FRAME_HEADER` and a pickle) written
    whole and in order. A frame the pipe took only in part is pending until the rest is
    written. An :class:`OSError` other than a full pipe (the writer has gone) reaches the
    caller."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self._pending: memoryview | None = None
        self._pending_n = 0                 # messages in the pending frame
        self.sent = 0
        """Messages put into frames (written to the pipe, or pending)."""

    @property
    def open(self) -> bool:
        """Not closed (here, or by a broken pipe)."""
        return self.fd >= 0

    @property
    def idle(self) -> bool:
        """No frame is partly written."""
        return self._pending is None

    def _frame(self, payload: bytes, n: int) -> None:
        self._pending = memoryview(pipe.FRAME_HEADER.pack(len(payload), n) + payload)
        self._pending_n = n
        self.sent += n

    def spec(self, spec: dict[str, Any]) -> None:
        """Make the file's specification the pending frame (the first the writer reads)."""
        self._frame(pickle.dumps(spec, pipe.PICKLE_PROTOCOL), 0)

    def _next(self, buf: list[tuple], dropped: list[int], drop_time_ns: int,
              final: bool = False) -> None:
        """Pickle the oldest messages of ``buf`` (at most ``_MAX_FRAME``) into the pending
        frame, with the drop counts so far; take them out of ``buf``."""
        n = min(len(buf), _MAX_FRAME)
        items = buf[:n]
        body = (items, tuple(dropped), drop_time_ns, final)
        try:
            payload = pickle.dumps(body, pipe.PICKLE_PROTOCOL)
        except Exception:  # some message cannot be pickled: send the rest, flag that one
            payload = pickle.dumps((pipe.sendable(items), *body[1:]), pipe.PICKLE_PROTOCOL)
        self._frame(payload, n)
        del buf[:n]

    def _write_pending(self) -> bool:
        """Write what the pipe takes of the pending frame; True when it is all written."""
        pending = self._pending
        if pending is None:
            return True
        n = os.write(self.fd, pending)
        if n < len(pending):
            self._pending = pending[n:]
            return False
        self._pending = None
        return True

    def write_some(self, buf: list[tuple], dropped: list[int], drop_time_ns: int) -> None:
        """Non-blocking: write frames of ``buf`` while the pipe takes them."""
        try:
            while self._pending is None or self._write_pending():
                if not buf:
                    return
                self._next(buf, dropped, drop_time_ns)
        except BlockingIOError:
            pass                        # the pipe is full: the rest waits for a later hand-off

    def write_all(self, buf: list[tuple], dropped: list[int], drop_time_ns: int) -> None:
        """Blocking (the descriptor is): write every message of ``buf``."""
        while True:
            while self._pending is not None:
                self._write_pending()
            if not buf:
                return
            self._next(buf, dropped, drop_time_ns)

    def write_final(self, buf: list[tuple], dropped: list[int], drop_time_ns: int,
                    deadline: float) -> bool:
        """Write every message of ``buf`` and then the final frame, waiting for the pipe at
        most until the monotonic time ``deadline``; True if it was all written."""
        os.set_blocking(self.fd, False)
        final = True
        while True:
            try:
                while self._pending is not None:
                    self._write_pending()
            except BlockingIOError:
                left = deadline - _monotonic()
                if left <= 0 or not select.select([], [self.fd], [], left)[1]:
                    return False
                continue
            if buf:
                self._next(buf, dropped, drop_time_ns)
            elif final:
                self._next(buf, dropped, drop_time_ns, final=True)
                final = False
            else:
                return True

    def close(self) -> None:
        """Close the write end (the writer then sees its input end); forget a partial frame."""
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1
        self._pending = None


class _WriterProcess:
    """The writer process of one file: started, its reports read (progress, and the final one
    with the file's figures), waited for, or killed."""

    def __init__(self) -> None:
        self._proc: subprocess.Popen | None = None
        self._reports_fd: int | None = None
        self._lines = bytearray()
        self._lock = threading.Lock()       # one reader of the reports at a time
        self._stderr: BinaryIO | None = None
        self.written = [0] * len(TOPIC_NAMES)
        self.own = 0                        # its own events among written
        self.invalid = 0
        self.error: str | None = None       # as the writer last reported it
        self.final: dict[str, Any] | None = None   # its final report, once it came

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def spawn(self) -> int:
        """Start the process; returns the write end of its input (a pipe)."""
        child_in, input_fd = os.pipe()
        self._reports_fd, child_out = os.pipe()
        set_size = getattr(fcntl, "F_SETPIPE_SZ", None)
        if set_size is not None:
            try:
                fcntl.fcntl(input_fd, set_size, _PIPE_BYTES)
            except OSError:
                pass                # keep the default capacity
        self._stderr = tempfile.TemporaryFile()
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(
            p for p in (_PACKAGE_PARENT, env.get("PYTHONPATH")) if p)
        # one thread: numpy's BLAS pool would only compete for the CPUs (and a process with
        # threads left dies in parts: its pipes close after its main thread has gone)
        env["OPENBLAS_NUM_THREADS"] = env["OMP_NUM_THREADS"] = "1"
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-P", "-m", _CHILD], stdin=child_in, stdout=child_out,
                stderr=self._stderr, env=env, start_new_session=True)
        except BaseException:
            os.close(input_fd)
            self.release()
            raise
        finally:
            os.close(child_in)
            os.close(child_out)
        return input_fd

    def answer(self, timeout_s: float) -> dict[str, Any] | None:
        """The writer's first report line (its answer to the specification), waiting up to
        ``timeout_s``; None if it ended or did not answer in time."""
        deadline = _monotonic() + timeout_s
        with self._lock:
            while b"\n" not in self._lines:
                if not self._read(deadline):
                    return None
            line, _, rest = bytes(self._lines).partition(b"\n")
            self._lines[:] = rest
        return json.loads(line)

    def _read(self, deadline: float) -> bool:
        """Read one chunk of reports, waiting until ``deadline`` at most; False if none came
        (the time is up, or the output ended)."""
        fd = self._reports_fd
        if fd is None:
            return False
        left = max(0.0, deadline - _monotonic())
        if not select.select([fd], [], [], left)[0]:
            return False
        chunk = os.read(fd, _READ_BYTES)
        if not chunk:
            os.close(fd)
            self._reports_fd = None
            return False
        self._lines += chunk
        return True

    def poll(self) -> None:
        """Apply the reports that have come."""
        with self._lock:
            while self._read(0.0):
                pass
            self._apply()

    def hear_out(self, deadline: float) -> bool:
        """Apply its reports up to the end of its output (the final report may be of any
        length), waiting until the monotonic time ``deadline`` at most; True if it ended."""
        with self._lock:
            while self._read(deadline):
                pass
            self._apply()
            return self._reports_fd is None

    def _apply(self) -> None:
        *lines, rest = bytes(self._lines).split(b"\n")
        self._lines[:] = rest
        for line in lines:
            report = json.loads(line)
            self.written = report["written"]
            self.own = report["own"]
            self.invalid = report["invalid"]
            self.error = report["error"]
            if report.get("final"):
                self.final = report

    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def kill(self) -> None:
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.kill()

    def wait(self, deadline: float) -> int:
        """Its exit code, killing it if it has not exited by the monotonic time ``deadline``."""
        proc = self._proc
        if proc is None:
            raise RuntimeError("the writer process was never started")
        try:
            return proc.wait(max(0.0, deadline - _monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait()

    def stderr_tail(self) -> str:
        """The last line it wrote to its stderr."""
        if self._stderr is None:
            return ""
        self._stderr.seek(0)
        lines = self._stderr.read().decode(errors="replace").strip().splitlines()
        return lines[-1] if lines else ""

    def release(self) -> None:
        """Close its report pipe and stderr file (after it has been waited for)."""
        with self._lock:
            if self._reports_fd is not None:
                os.close(self._reports_fd)
                self._reports_fd = None
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None


class Recorder(_HandOff):
    """Records one run into an MCAP file; see the module docstring.

    ``queue_size`` bounds the messages held in this process while the writer's pipe is full;
    ``chunk_size_bytes`` is the uncompressed size at which a chunk is closed;
    ``flush_interval_s`` the longest time a chunk stays open (the most a crash of the writer
    process can lose); ``can_frames`` False ignores :meth:`frame`; ``blocking`` True waits for
    the writer instead of dropping (offline and lockstep producers); ``live`` (host, port)
    serves the run over the Foxglove WebSocket protocol from the writer process as it writes
    (:mod:`sma_hil.log.live`; port 0: a free one, :attr:`live_address` says which).
    """

    def __init__(self, path: str | Path, *, config_toml: str, bus: str,
                 attachments: Mapping[str, bytes] = _NO_ATTACHMENTS, queue_size: int = 65536,
                 chunk_size_bytes: int = 262144, flush_interval_s: float = 1.0,
                 can_frames: bool = True, blocking: bool = False,
                 live: tuple[str, int] | None = None) -> None:
        if queue_size < 1 or chunk_size_bytes < 1 or not flush_interval_s > 0:
            raise ValueError("queue_size, chunk_size_bytes and flush_interval_s must be > 0")
        super().__init__(queue_size, can_frames)
        self.path = Path(path)
        self._spec = {"path": os.path.abspath(self.path), "config_toml": config_toml,
                      "bus": bus, "attachments": {k: bytes(v) for k, v in attachments.items()},
                      "chunk_size_bytes": chunk_size_bytes, "flush_interval_s": flush_interval_s,
                      "can_frames": can_frames, "live": live}
        self._live = live
        self.live_address: tuple[str, int] | None = None
        """Where the live view listens (host, port), once started; None without one."""
        self._hold_s = min(_HOLD_S, flush_interval_s / 4)
        self._blocking = blocking
        self._state = RecorderState.NEW
        self._lock = threading.Lock()        # one sender at a time (hand-offs never wait)
        self._close_lock = threading.Lock()  # one close at a time
        self._flusher: threading.Thread | None = None
        self._stop_flusher = threading.Event()
        self._writer = _WriterProcess()
        self._pipe = _Pipe(-1)                # closed until start
        self._lost = 0                       # messages let go unsent: the writer had ended
        self._gone: str | None = None        # why writing to the writer failed
        self._error: str | None = None       # the final word, at close
        self._not_written = 0                # at close: handed over, not in the file

    # -- passing batches on (a hand-off that finds a batch due, or the flusher) ---------------

    def _send(self) -> None:
        if not self._lock.acquire(self._blocking):
            return              # another thread is sending; it or a later hand-off takes these
        try:
            state = self._state
            if state is RecorderState.RUNNING:
                self._write()
            elif state is RecorderState.NEW:
                self._hold()
            elif state is RecorderState.FAILED:
                self._lost += self._discard()
            elif state is RecorderState.CLOSED:
                self._discard()
            # CLOSING: close() passes on what is held
        finally:
            self._lock.release()

    def _write(self) -> None:
        """Pass what is held to the pipe (with the lock): blocking, all of it; else what the
        pipe takes, holding the rest and dropping beyond the queue size."""
        buf, pipe_ = self._buf, self._pipe
        try:
            if self._blocking:
                pipe_.write_all(buf, self._dropped, self._drop_time_ns)
            else:
                pipe_.write_some(buf, self._dropped, self._drop_time_ns)
        except OSError as exc:
            self._writer_gone(exc)
            return
        if buf or not pipe_.idle:
            self._hold()
        else:
            self._send_at = self._batch
        self._send_by = _monotonic() + self._hold_s

    def _writer_gone(self, exc: OSError) -> None:
        """The pipe broke: the writer died. What is held is lost (counted; what was sent and
        not written is counted at close)."""
        self._lost += self._discard()
        self._pipe.close()
        self._gone = _ended_early(exc)
        if self._state is RecorderState.RUNNING:
            self._state = RecorderState.FAILED

    def _flush_held(self) -> None:
        """Every ``_HOLD_S``: pass on what hand-offs left held longer than that (when they
        stop, or come too slowly to fill a batch). Mostly it wakes, finds nothing, sleeps."""
        while not self._stop_flusher.wait(self._hold_s):
            if (self._buf or not self._pipe.idle) and _monotonic() >= self._send_by:
                self._send()
            self._writer.poll()     # its reports do not fill their pipe and go stale

    # -- life cycle ---------------------------------------------------------------------------

    def start(self) -> None:
        """Start the writer process, which opens the file and writes header, schemas, channels,
        metadata and attachments. An unwritable path raises :class:`InputError` (one line);
        a start that fails leaves the recorder closed."""
        if self._state is not RecorderState.NEW:
            raise RuntimeError("Recorder.start() called after start or close")
        writer = self._writer
        try:
            self._pipe = _Pipe(writer.spawn())
            self._pipe.spec(self._spec)
            try:
                self._pipe.write_all([], self._dropped, 0)
            except OSError as exc:
                self._gone = _ended_early(exc)
            reply = writer.answer(_START_TIMEOUT_S) if self._gone is None else None
        except BaseException:
            self._abandon()
            raise
        if reply is None or "strerror" in reply or "live_error" in reply:
            why = self._start_failure(reply)
            self._abandon()
            if reply is not None and "live_error" in reply:
                raise InputError(reply["live_error"])
            if reply is not None:
                raise InputError(f"cannot write {self.path}: {reply['strerror']}")
            raise RuntimeError(f"the recorder's writer process did not start: {why}")
        if self._live is not None and reply.get("live_port") is not None:
            self.live_address = (self._live[0], reply["live_port"])
        os.set_blocking(self._pipe.fd, self._blocking)
        self._send_by = _monotonic() + self._hold_s
        self._state = RecorderState.RUNNING
        atexit.register(self.close)
        if self._buf:
            self._send()            # hand-offs made before start
        self._flusher = threading.Thread(target=self._flush_held, daemon=True,
                                         name=f"recorder-flusher:{self.path.name}")
        self._flusher.start()

    def _start_failure(self, reply: dict | None) -> str:
        if self._writer.running() and reply is None:
            return f"no answer within {_START_TIMEOUT_S:g} s"
        return self._writer.stderr_tail() or self._gone or "it exited"

    def _abandon(self) -> None:
        """After a failed start: stop the writer process and release everything."""
        self._pipe.close()
        writer = self._writer
        if writer.pid is not None:
            writer.kill()
            writer.wait(_monotonic())
        writer.release()
        self._discard()
        self._state = RecorderState.CLOSED

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> RecorderStats:
        """Pass on what is held, wait for the writer to write the summary and index and close
        the file; idempotent. Returns the final statistics (check ``error``). A writer that has
        not finished within ``timeout_s`` (s) is killed, and ``error`` says so: the file then
        keeps its completed chunks. Hand-offs after close are ignored."""
        with self._close_lock:
            state = self._state
            if state is RecorderState.NEW:
                self._state = RecorderState.CLOSED
                self._lost += self._discard()
                self._not_written = self._lost
            if state in (RecorderState.NEW, RecorderState.CLOSED):
                return self.stats
            deadline = _monotonic() + timeout_s
            self._state = RecorderState.CLOSING
            self._stop_flusher.set()
            if self._flusher is not None and self._flusher is not threading.current_thread():
                self._flusher.join(max(0.0, deadline - _monotonic()))
            on_time = self._pass_on_last(deadline)
            writer = self._writer
            if on_time:
                on_time = writer.hear_out(deadline)
            if not on_time:
                writer.kill()
            code = writer.wait(deadline)
            writer.hear_out(_monotonic())
            if writer.final is not None:
                error = writer.final["error"]
            elif not on_time:
                error = (f"the writer process did not finish the file within {timeout_s:g} s "
                         "and was killed")
            else:
                tail = writer.stderr_tail()
                error = f"the writer process ended without finishing the file (exit code " \
                    f"{code}){': ' + tail if tail else ''}"
            self._not_written = self._unaccounted()
            if self._not_written:
                error = f"{error}; {self._not_written} messages not written"
            self._error = error
            writer.release()
            self._state = RecorderState.CLOSED
            atexit.unregister(self.close)
        return self.stats

    def _pass_on_last(self, deadline: float) -> bool:
        """Close's pass-on: what is held and the final frame (unless the writer has gone), then
        the end of its input; False if that did not happen by the monotonic ``deadline``."""
        on_time = self._lock.acquire(timeout=max(0.0, deadline - _monotonic()))
        if not on_time:                 # a sender stuck in a blocking write: free it
            self._writer.kill()
            self._lock.acquire()
        try:
            if on_time and self._pipe.open:
                try:
                    on_time = self._pipe.write_final(self._buf, self._dropped,
                                                     self._drop_time_ns, deadline)
                except OSError as exc:
                    self._writer_gone(exc)
            self._lost += self._discard()
            self._pipe.close()
        finally:
            self._lock.release()
        return on_time

    def __enter__(self) -> Recorder:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def state(self) -> RecorderState:
        """Where the recorder is in its life."""
        return self._state

    @property
    def writer_pid(self) -> int | None:
        """The writer process's id (None before start)."""
        return self._writer.pid

    @property
    def stats(self) -> RecorderStats:
        """Messages written per topic (as last reported by the writer: after each flush, and
        finally at close), dropped and invalid counts, writer error."""
        writer = self._writer
        closed = self._state is RecorderState.CLOSED
        if not closed:
            writer.poll()
        error = self._error if closed else writer.error or self._gone
        return RecorderStats(written=dict(zip(TOPIC_NAMES, writer.written, strict=True)),
                             dropped=sum(self._dropped), invalid=writer.invalid, error=error,
                             handed=self._handed(), own_events=writer.own,
                             not_written=self._not_written if closed else self._lost)

    def _handed(self) -> int:
        """Messages handed over: sent to the writer, dropped, or let go unsent."""
        return self._pipe.sent + sum(self._dropped) + self._lost

    def _unaccounted(self) -> int:
        """At close, the writer's last report heard: the messages handed over that it did not
        report written (its own events aside) nor invalid, and that were not dropped."""
        writer = self._writer
        return (self._handed() - sum(self._dropped) - (sum(writer.written) - writer.own)
                - writer.invalid)

    @property
    def figures(self) -> dict[str, Any] | None:
        """The file's review figures, once it is closed: what
        :func:`sma_hil.log.review.summarize` gives of it (the same keys and values; docs/LOG.md,
        "The review summary"), kept by the writer as it wrote. None before close, when the
        file is incomplete (``stats.error`` is set: the writer failed, died or was killed),
        or when the writer could not follow the log's pairs (a topic's ``seq`` going back
        across batches, which the loop never writes): then review the file itself."""
        writer = self._writer
        if self._state is not RecorderState.CLOSED or self._error is not None or \
                writer.final is None:
            return None
        return writer.final.get("figures")
