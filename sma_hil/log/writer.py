"""The recorder's writer process: batches of hand-offs in, the MCAP file out.

Started by :class:`sma_hil.log.recorder.Recorder` as ``python -P -m sma_hil.log.writer``.

- stdin: frames of :data:`~sma_hil.log.pipe.FRAME_HEADER` (payload bytes, message count) and a
  pickle. The first is the file's specification (path, configuration TOML, bus, attachments,
  chunk size, flush interval, whether CAN frames are recorded, the live view's (host, port) or
  None); each later one a batch ``(messages, dropped per topic so far, latest dropped log
  time, final)``.
- stdout: JSON lines. The answer to the specification (``{"started": true, "live_port": ...}``
  (the live view's port, or null), ``{"strerror": ...}`` when the file cannot be written or
  ``{"live_error": ...}`` when the live view cannot listen), a progress report after every flush
  (``written`` per topic, ``own`` (its own events among them), ``invalid``, ``unwritten``,
  ``error``; each under PIPE_BUF, so written whole or
  skipped while nobody reads them), and the final report (``"final": true``) once the summary
  and index are written, with the file's review figures (``figures``: what
  :func:`sma_hil.log.review.summarize` gives of the file, kept by a
  :class:`~sma_hil.log.summary.Figures` as the batches are written; null when the file failed
  or the figures could not be followed). The final report is written blocking and may be of
  any length: the recorder reads it to the end of the pipe.

The writer's jobs, one class each, composed by :class:`FileWriter` (and :func:`main`'s loop
over its input): the MCAP file (:class:`~sma_hil.log.mcap_file.McapFile`), the loss accounting
(:class:`Losses`: what was written, invalid, dropped, not written, and the events that say so),
the review figures kept as written (:class:`KeptFigures`) and the live feed
(:class:`LiveFeed`).

With a live view (:mod:`sma_hil.log.live`) every message written to the file is served too, as
each batch is written.

Every event written on ``/events`` is written again on ``/events/log`` in Foxglove's Log schema
(:data:`~sma_hil.log.schema.LOG_TOPIC`), so Foxglove's Log panel shows it.

The writer closes the current chunk and flushes and fsyncs the file at least every flush
interval. SIGINT and SIGTERM are ignored: it stops when its input ends, because the recorder
closed it or because the recording process died, and finishes the file either way; in the
second case it first logs a ``recorder_input_lost`` event (the batch the recorder still held
is lost, and a batch cut off mid-write is counted).
"""

from __future__ import annotations

import gc
import json
import operator
import os
import pickle
import select
import signal
import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from .. import __version__
from ..errors import InputError
from .live import LOG_CODE
from .mcap_file import McapFile
from .pipe import FRAME_HEADER, UNSENDABLE
from .schema import (
    ENCODERS,
    EVENT,
    TOPIC_NAMES,
    encode_event,
    encode_log,
    non_plain_count,
)

if TYPE_CHECKING:
    from .live import LiveView
    from .summary import Figures

_READ_BYTES = 1 << 20
_TIME_LIMIT = 1 << 64          # MCAP times are unsigned 64-bit
_REPORT_ERROR_CHARS = 1000     # keeps a report line under PIPE_BUF: written whole or not at all
_FIGURES_BATCH = 16384         # hand-offs given to the figures at once: numpy's calls spread thin


class _Input:
    """Frames arriving on a file descriptor."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.buf = bytearray()
        self.ended = False

    def read(self, timeout_s: float | None) -> None:
        """Wait up to ``timeout_s`` (None: forever) for input and take what is there."""
        if select.select([self.fd], [], [], timeout_s)[0]:
            chunk = os.read(self.fd, _READ_BYTES)
            if chunk:
                self.buf += chunk
            else:
                self.ended = True

    def frames(self) -> list[tuple[bytes, int]]:
        """Take the complete frames received so far: (payload, message count) each."""
        buf, pos, size = self.buf, 0, FRAME_HEADER.size
        out = []
        while len(buf) - pos >= size:
            length, count = FRAME_HEADER.unpack_from(buf, pos)
            end = pos + size + length
            if len(buf) < end:
                break
            out.append((bytes(buf[pos + size:end]), count))
            pos = end
        del buf[:pos]
        return out

    def cut_off(self) -> int | None:
        """Messages in a frame cut off by the end of the input (None: no partial frame)."""
        if not self.buf:
            return None
        if len(self.buf) < FRAME_HEADER.size:
            return 0
        return FRAME_HEADER.unpack_from(self.buf)[1]


class Losses:
    """The loss accounting of one file: messages written per topic (the writer's own events
    among them), invalid, dropped by the recorder (as its batches say), not written once the
    file failed; what has been reported in the file's own events, and what was known to be in
    the file at the last flush."""

    def __init__(self) -> None:
        n = len(TOPIC_NAMES)
        self.written = [0] * n
        self.own = 0                    # the writer's own events among written
        self.invalid = 0
        self.invalid_last = ""
        self.unwritten = 0
        self.dropped = [0] * n
        self.drop_time_ns = 0
        self._flushed: tuple[list[int], int] = ([0] * n, 0)   # written, own at the last flush
        self._reported_drops = [0] * n
        self._invalid_reported = 0

    def flushed(self) -> None:
        """What is written so far is in the file (it was flushed)."""
        self._flushed = (list(self.written), self.own)

    def failed(self) -> None:
        """The file failed: what was written after the last flush is not known to be in it."""
        written, own = self._flushed
        self.unwritten += (sum(self.written) - self.own) - (sum(written) - own)
        self.written, self.own = list(written), own

    def news(self, last_time_ns: int) -> list[tuple[int, str, str, str]]:
        """The events (log time ns, level, kind, message) of the losses not yet reported."""
        out = []
        dropped = self.dropped
        if dropped != self._reported_drops:
            new = [d - r for d, r in zip(dropped, self._reported_drops, strict=True)]
            self._reported_drops = dropped
            parts = ", ".join(f"{TOPIC_NAMES[i]} {k}" for i, k in enumerate(new) if k)
            out.append((max(self.drop_time_ns, last_time_ns), "warning", "queue_overflow",
                        f"recorder queue full: dropped {sum(new)} messages ({parts}); "
                        f"{sum(dropped)} in total"))
        if self.invalid != self._invalid_reported:
            new_invalid = self.invalid - self._invalid_reported
            self._invalid_reported = self.invalid
            out.append((last_time_ns, "error", "invalid_message",
                        f"{new_invalid} messages did not fit the log contract and were not "
                        f"written (last: {self.invalid_last}); {self.invalid} in total"))
        return out

    def report(self, error: str | None) -> dict[str, Any]:
        """The progress report's counts, with ``error``."""
        return {"written": self.written, "own": self.own, "invalid": self.invalid,
                "unwritten": self.unwritten, "error": error}


class KeptFigures:
    """The file's review figures kept as batches are written: the hand-offs written go to a
    :class:`~sma_hil.log.summary.Figures` every ``_FIGURES_BATCH``. (numpy is imported at
    :meth:`start`, after the recorder has its answer: the start does not wait for it.) Given up
    (with a line on stderr) when they cannot follow the file; the file is written whatever
    becomes of them."""

    def __init__(self) -> None:
        self.figures: Figures | None = None
        self.keep: list[Callable[[tuple], None]] | None = None
        """Per topic code, the append of a written hand-off (None: no figures kept)."""
        self._kept: list[list[tuple]] = [[] for _ in TOPIC_NAMES]   # written, not yet figured
        self._n = 0
        self._plain = True              # no number of theirs is other than a float or an int

    def start(self, spec: dict[str, Any]) -> None:
        try:
            from .summary import PENDING, Figures, gate_of

            self.figures = Figures(version=__version__, bus=spec["bus"],
                                   gate=gate_of(spec["config_toml"]),
                                   can_frames=spec["can_frames"], pending=PENDING)
        except Exception as exc:  # the file is written whatever becomes of the figures
            self._lose(exc)
            return
        self.keep = [k.append for k in self._kept]

    def written(self, first_ns: int, last_ns: int, kept: int, plain: bool) -> None:
        """A batch was written: ``kept`` hand-offs kept, between those log times."""
        if self.figures is None:
            return
        self.figures.span(first_ns, last_ns)
        self._n += kept
        self._plain = self._plain and plain
        if self._n >= _FIGURES_BATCH:
            self._figure()

    def own_event(self, item: tuple) -> None:
        """The writer's own event ``item`` was written."""
        if self.figures is not None:
            self.figures.span(item[1], item[1])
            self._kept[EVENT].append(item)

    def _figure(self) -> None:
        if self.figures is None:
            return
        try:
            self.figures.add_hand_offs(self._kept, self._plain)
        except Exception as exc:  # e.g. an int too large for a float: the figures go
            self._lose(exc)
        for k in self._kept:
            k.clear()
        self._n = 0
        self._plain = True

    def _lose(self, exc: Exception) -> None:
        self.figures = None
        self.keep = None
        print(f"sma_hil.log.writer: review figures given up: {type(exc).__name__}: {exc}",
              file=sys.stderr)

    def final(self) -> dict[str, Any] | None:
        """The summary of what was written (None: lost)."""
        self._figure()
        if self.figures is None:
            return None
        try:
            return self.figures.summary()
        except Exception as exc:  # the file is finished whatever the figures do
            self._lose(exc)
            return None


class LiveFeed:
    """What is written, served by the live view (:mod:`sma_hil.log.live`) batch by batch;
    given up (with a line on stderr) when it fails: the file is written whatever becomes of
    the view."""

    def __init__(self) -> None:
        self.view: LiveView | None = None
        self.out: list[tuple[int, int, bytes]] = []    # written, not yet served

    def start(self, address: tuple[str, int] | None) -> str | None:
        """Listen at ``address`` (None: no view); the reason when it cannot listen there."""
        if address is None:
            return None
        from . import live

        try:
            self.view = live.start(address)
        except InputError as exc:
            return str(exc)
        return None

    def serve(self) -> None:
        """Send what was written since the last call to the view's clients."""
        if self.view is None or not self.out:
            return
        try:
            self.view.publish(self.out)
        except Exception as exc:  # the file is written whatever becomes of the view
            print(f"sma_hil.log.writer: live view given up: {type(exc).__name__}: {exc}",
                  file=sys.stderr)
            self.stop()
        self.out.clear()

    def stop(self) -> None:
        """Stop the view, if one runs (one that fails to stop is left)."""
        if self.view is not None:
            view, self.view = self.view, None
            try:
                view.close()
            except Exception as exc:
                print(f"sma_hil.log.writer: live view did not stop cleanly: "
                      f"{type(exc).__name__}: {exc}", file=sys.stderr)


class FileWriter:
    """The MCAP file of one run written from batches of hand-offs: the file
    (:class:`~sma_hil.log.mcap_file.McapFile`), its loss accounting (:class:`Losses`), the
    review figures kept (:class:`KeptFigures`) and the live feed (:class:`LiveFeed`)."""

    def __init__(self, spec: dict[str, Any]) -> None:
        self.spec = spec
        self.file = McapFile(spec)
        self.losses = Losses()
        self.kept = KeptFigures()
        self.feed = LiveFeed()
        self.last_time_ns = 0
        self.final = False
        self.error: str | None = None

    @property
    def live(self) -> LiveView | None:
        """The live view, while one runs."""
        return self.feed.view

    def keep_figures(self) -> None:
        """From now on, keep the file's review figures as batches are written."""
        self.kept.start(self.spec)

    def start_live(self) -> str | None:
        """Start the live view the specification asks for (``live``: (host, port), or None);
        the reason when it cannot listen there."""
        return self.feed.start(self.spec.get("live"))

    def stop_live(self) -> None:
        self.feed.stop()

    def open(self) -> str | None:
        """Open the file and write its head; the OS's reason (strerror) when that fails."""
        return self.file.open()

    def batch(self, payload: bytes, count: int) -> None:
        """Write one batch of ``count`` messages (or count them, once the file has failed)."""
        losses = self.losses
        if self.error is not None:
            losses.unwritten += count
            return
        try:
            items, dropped, drop_time_ns, final = pickle.loads(payload)
        except Exception as exc:  # e.g. a value of a class this process cannot import
            losses.invalid += count
            losses.invalid_last = f"a batch of {count} messages could not be read: {exc}"
            items = ()
        else:
            losses.dropped, losses.drop_time_ns = list(dropped), drop_time_ns
            self.final = self.final or final
        try:
            self._write(items)
            for event in losses.news(self.last_time_ns):
                self._own_event(*event)
        except Exception as exc:  # reported through the stats' error
            self._fail(exc)
        self._check_sink()
        self.feed.serve()

    def _write(self, items: Any) -> None:
        encoders, logs, losses = ENCODERS, self.file.logs, self.losses
        written = losses.written
        keep = self.kept.keep
        serve = None if self.feed.view is None else self.feed.out.append
        non_plain = non_plain_count()
        first = last = -1               # no message written yet (log times are >= 0)
        kept = 0
        for item in items:
            code = item[0]
            try:
                if code == UNSENDABLE:
                    code = item[1]
                    raise ValueError(item[2])
                t = operator.index(item[1])
                if not 0 <= t < _TIME_LIMIT:
                    raise ValueError(f"log time {t} ns out of range")
                data = encoders[code](item)
            except (TypeError, ValueError, OverflowError) as exc:
                losses.invalid += 1
                losses.invalid_last = f"{TOPIC_NAMES[code]}: {exc}"
                continue
            logs[code](data, t)
            written[code] += 1
            if serve is not None:
                serve((code, t, data))
            if code == EVENT:
                self._log_twin(t, item)
            if keep is not None:
                keep[code](item)
                kept += 1
            if last < 0:
                first = last = t
            elif t > last:
                last = t
            elif t < first:
                first = t
        if last < 0:
            return
        if last > self.last_time_ns:
            self.last_time_ns = last
        self.kept.written(first, last, kept, non_plain_count() == non_plain)

    def _log_twin(self, log_time_ns: int, event: tuple) -> None:
        """Write ``event``'s twin on :data:`LOG_TOPIC` (Foxglove's Log panel)."""
        data = encode_log(log_time_ns, *event[2:5])
        self.file.logs[LOG_CODE](data, log_time_ns)
        if self.feed.view is not None:
            self.feed.out.append((LOG_CODE, log_time_ns, data))

    def _own_event(self, log_time_ns: int, level: str, kind: str, message: str) -> None:
        item = (EVENT, log_time_ns, level, kind, message)
        data = encode_event(item)
        self.file.logs[EVENT](data, log_time_ns)
        self.losses.written[EVENT] += 1
        self.losses.own += 1
        if self.feed.view is not None:
            self.feed.out.append((EVENT, log_time_ns, data))
        self._log_twin(log_time_ns, item)
        self.kept.own_event(item)

    def flush(self) -> None:
        """Close the open chunk, write it and fsync."""
        if self.error is None:
            try:
                self.file.flush()
            except Exception as exc:
                self._fail(exc)
            self._check_sink()
            if self.error is None:
                self.losses.flushed()

    def finish(self, cut_off: int | None) -> None:
        """Write the summary and index and close the file. Without the recorder's final batch
        (its process died), first log what was lost."""
        if self.error is None:
            try:
                if not self.final:
                    partial = "" if cut_off is None else \
                        f"; a batch of {cut_off} messages was cut off mid-write"
                    self._own_event(
                        self.last_time_ns, "warning", "recorder_input_lost",
                        "the recording process ended without closing the recorder: the "
                        f"messages it had not yet passed on are lost{partial}")
                self.file.close()
            except Exception as exc:
                self._fail(exc)
            self._check_sink()
        self.feed.serve()
        self.feed.stop()
        self.file.release()

    def _check_sink(self) -> None:
        """Fail on a write the SDK's writer could not make (its channels do not raise)."""
        if self.error is None and self.file.write_error is not None:
            self._fail(self.file.write_error)

    def _fail(self, exc: Exception) -> None:
        exc = self.file.write_error or exc   # the OS's error, not the SDK's wrapping of it
        self.error = f"{type(exc).__name__}: {exc}"
        self.losses.failed()
        self.file.fail()

    def final_figures(self) -> dict[str, Any] | None:
        """The review figures of the finished file (None: it failed, or they were lost)."""
        if self.error is not None:
            return None
        return self.kept.final()

    def report(self) -> dict[str, Any]:
        """Messages written per topic (those known to be in the file: up to the last flush, or
        all once finished), the own events among them, invalid and not written counts, error."""
        return self.losses.report(None if self.error is None else
                                  self.error[:_REPORT_ERROR_CHARS])


def _report(fd: int, report: dict[str, Any], wait: bool) -> None:
    """Write one report line; without ``wait``, skip it if the pipe is full."""
    line = memoryview(json.dumps(report).encode() + b"\n")
    try:
        while line:
            line = line[os.write(fd, line):]
    except BlockingIOError:
        if wait:
            raise
    except BrokenPipeError:
        pass                        # the recorder's process is gone: nobody to tell


def main() -> int:
    """Serve one recorder: open the file, write batches until the input ends, finish."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    inp, out = _Input(sys.stdin.fileno()), sys.stdout.fileno()
    frames: list[tuple[bytes, int]] = []
    while not frames:
        if inp.ended:
            return 1
        inp.read(None)
        frames = inp.frames()
    spec = pickle.loads(frames.pop(0)[0])
    writer = FileWriter(spec)
    live_error = writer.start_live()        # before the file: a view that fails writes none
    if live_error:
        _report(out, {"live_error": live_error}, wait=True)
        return 0
    strerror = writer.open()
    if strerror:
        writer.stop_live()
        _report(out, {"strerror": strerror}, wait=True)
        return 0
    _report(out, {"started": True,
                  "live_port": None if writer.live is None else writer.live.port}, wait=True)
    writer.keep_figures()
    gc.freeze()             # what setup made (the imports) is never scanned by the collector
    os.set_blocking(out, False)
    interval = spec["flush_interval_s"]
    next_flush = time.monotonic() + interval

    def flush_if_due() -> None:
        nonlocal next_flush
        if time.monotonic() >= next_flush:
            writer.flush()
            _report(out, writer.report(), wait=False)
            next_flush = time.monotonic() + interval

    while True:
        for payload, count in frames:
            writer.batch(payload, count)
            flush_if_due()                  # on time even while a backlog is written
        if inp.ended:
            break
        inp.read(max(0.0, next_flush - time.monotonic()))
        frames = inp.frames()
        flush_if_due()
    writer.finish(inp.cut_off())
    os.set_blocking(out, True)
    _report(out, {**writer.report(), "final": True, "figures": writer.final_figures()},
            wait=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
