"""The MCAP recorder: every signal of a run, written off the control cycle by its own process.

One file per run, JSON messages with a ``jsonschema`` schema per channel (the topics and fields
of the log contract in docs/LOG.md, :data:`TOPICS`), a metadata record ``sma_hil`` (version, full
configuration TOML, bus, whether CAN frames are recorded) and attachments (the DBC).

Three collaborators, each in its module, composed by :class:`Recorder`:

- the hand-off (:class:`~sma_hil.log.handoff.HandOff`) runs on the control cycle: the
  recorder's :meth:`~Recorder.encoder`, :meth:`~Recorder.command`, ... are its methods (bound
  at construction: no call in between), each appending one tuple to a list (no JSON, no
  disk, no lock; safe from several threads). Once ``_BATCH`` messages are held, the next data
  hand-off passes the list on (the recorder's sender, with a lock: one sender at a time);
  :meth:`~Recorder.frame` and :meth:`~Recorder.event` only append unless ``queue_size``
  messages are held. A small flusher thread passes on what has been held longer than
  ``_HOLD_S`` (or a quarter of ``flush_interval_s``, if shorter: hand-offs that stopped, or
  come too slowly to fill a batch), and reads the writer's reports as they come; it wakes
  that often and mostly finds nothing to do;
- the transport (:class:`~sma_hil.log.pipe.PipeSender`) pickles batches into frames and
  writes them to a pipe read by the writer process (:mod:`sma_hil.log.writer`), which formats
  JSON and writes through foxglove-sdk's MCAP writer with its own interpreter on its own
  core: the serialisation does not hold this process's GIL;
- the supervision (:class:`~sma_hil.log.process.WriterProcess`) starts the writer, reads its
  reports (progress, and the final one with the file's review figures), waits for it and
  kills it when it does not finish in time.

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
import os
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from .. import kernel
from ..errors import InputError
from .handoff import HandOff
from .pipe import PipeSender
from .process import WriterProcess
from .schema import TOPIC_NAMES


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
_HOLD_S = 0.05         # longest a message waits here for a batch (the flusher's period)
_START_TIMEOUT_S = 60.0
#: How long :meth:`Recorder.close` waits for the writer by default, s. The writer takes about
#: 10 us a message, so the most that can be waiting for it (the queue and a full pipe, about
#: 80000 messages) takes about a second; the rest is room for a loaded machine and a slow disk.
CLOSE_TIMEOUT_S = 60.0

_monotonic = time.monotonic


def _ended_early(exc: OSError) -> str:
    """Why the recorder stopped: writing to the writer process failed with ``exc``."""
    return f"the writer process ended early ({exc.strerror or exc})"


class Recorder:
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
        self._hand_off = hand_off = HandOff(queue_size, _BATCH, can_frames, self._send)
        # the signals' methods are the hand-off's own: no call in between on the cycle
        self.encoder = hand_off.encoder
        self.command = hand_off.command
        self.ekf = hand_off.ekf
        self.truth = hand_off.truth
        self.timing = hand_off.timing
        self.cycle = hand_off.cycle
        self.frame = hand_off.frame
        self.event = hand_off.event
        self.path = Path(path)
        self._spec = {"path": os.path.abspath(self.path), "config_toml": config_toml,
                      "bus": bus, "attachments": {k: bytes(v) for k, v in attachments.items()},
                      "chunk_size_bytes": chunk_size_bytes, "flush_interval_s": flush_interval_s,
                      "can_frames": can_frames, "live": live, "backend": kernel.backend()}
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
        self._writer = WriterProcess()
        self._pipe = PipeSender(-1)          # closed until start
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
                self._hand_off.hold()
            elif state is RecorderState.FAILED:
                self._lost += self._hand_off.discard()
            elif state is RecorderState.CLOSED:
                self._hand_off.discard()
            # CLOSING: close() passes on what is held
        finally:
            self._lock.release()

    def _write(self) -> None:
        """Pass what is held to the pipe (with the lock): blocking, all of it; else what the
        pipe takes, holding the rest and dropping beyond the queue size."""
        hand_off, pipe_ = self._hand_off, self._pipe
        held = hand_off.held
        try:
            if self._blocking:
                pipe_.write_all(held, hand_off.dropped, hand_off.drop_time_ns)
            else:
                pipe_.write_some(held, hand_off.dropped, hand_off.drop_time_ns)
        except OSError as exc:
            self._writer_gone(exc)
            return
        if held or not pipe_.idle:
            hand_off.hold()
        else:
            hand_off.passed_on()
        hand_off.send_by = _monotonic() + self._hold_s

    def _writer_gone(self, exc: OSError) -> None:
        """The pipe broke: the writer died. What is held is lost (counted; what was sent and
        not written is counted at close)."""
        self._lost += self._hand_off.discard()
        self._pipe.close()
        self._gone = _ended_early(exc)
        if self._state is RecorderState.RUNNING:
            self._state = RecorderState.FAILED

    def _flush_held(self) -> None:
        """Every ``_HOLD_S``: pass on what hand-offs left held longer than that (when they
        stop, or come too slowly to fill a batch). Mostly it wakes, finds nothing, sleeps."""
        hand_off = self._hand_off
        while not self._stop_flusher.wait(self._hold_s):
            if (hand_off.held or not self._pipe.idle) and _monotonic() >= hand_off.send_by:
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
            self._pipe = PipeSender(writer.spawn())
            self._pipe.spec(self._spec)
            try:
                self._pipe.write_all([], self._hand_off.dropped, 0)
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
        self._pipe.set_blocking(self._blocking)
        self._hand_off.send_by = _monotonic() + self._hold_s
        self._state = RecorderState.RUNNING
        atexit.register(self.close)
        if self._hand_off.held:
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
        self._hand_off.discard()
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
                self._lost += self._hand_off.discard()
                self._not_written = self._lost
            if state in (RecorderState.NEW, RecorderState.CLOSED):
                return self.stats
            deadline = _monotonic() + timeout_s
            self._state = RecorderState.CLOSING
            self._stop_flusher.set()
            flusher = self._flusher
            # not started when a signal ended start() between making it and starting it
            if flusher is not None and flusher.ident is not None and \
                    flusher is not threading.current_thread():
                flusher.join(max(0.0, deadline - _monotonic()))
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
                    hand_off = self._hand_off
                    on_time = self._pipe.write_final(hand_off.held, hand_off.dropped,
                                                     hand_off.drop_time_ns, deadline)
                except OSError as exc:
                    self._writer_gone(exc)
            self._lost += self._hand_off.discard()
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
                             dropped=self._hand_off.dropped_total, invalid=writer.invalid,
                             error=error,
                             handed=self._handed(), own_events=writer.own,
                             not_written=self._not_written if closed else self._lost)

    def _handed(self) -> int:
        """Messages handed over: sent to the writer, dropped, or let go unsent."""
        return self._pipe.sent + self._hand_off.dropped_total + self._lost

    def _unaccounted(self) -> int:
        """At close, the writer's last report heard: the messages handed over that it did not
        report written (its own events aside) nor invalid, and that were not dropped."""
        writer = self._writer
        return (self._handed() - self._hand_off.dropped_total - (sum(writer.written) - writer.own)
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
