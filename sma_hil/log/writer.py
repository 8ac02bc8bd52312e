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

import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions, MCAPWriter

from .. import __version__
from ..errors import InputError
from .live import LOG_CODE
from .pipe import FRAME_HEADER, UNSENDABLE
from .schema import (
    ENCODERS,
    EVENT,
    LOG_FORMAT,
    LOG_SCHEMA_NAME,
    LOG_TOPIC,
    METADATA_NAME,
    TOPIC_NAMES,
    TOPICS,
    encode_event,
    encode_log,
    log_schema,
    non_plain_count,
    schema_of,
)

if TYPE_CHECKING:
    from .live import LiveView
    from .summary import Figures

_READ_BYTES = 1 << 20
_TIME_LIMIT = 1 << 64          # MCAP times are unsigned 64-bit
_REPORT_ERROR_CHARS = 1000     # keeps a report line under PIPE_BUF: written whole or not at all
_FIGURES_BATCH = 16384         # hand-offs given to the figures at once: numpy's calls spread thin


def _media_type(name: str) -> str:
    return "text/plain" if name.lower().endswith((".dbc", ".toml", ".txt", ".md")) else \
        "application/octet-stream"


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


class _Sink:
    """The file under foxglove-sdk's MCAP writer: unbuffered (the writer buffers), keeping the
    first OSError of a write. The SDK's channels never raise: a write that fails while
    messages are logged shows only here, its errno and strerror intact."""

    def __init__(self, path: str) -> None:
        self.fh = open(path, "wb", buffering=0)  # noqa: SIM115 (closed in close)
        self.error: OSError | None = None

    def write(self, data: bytes | bytearray) -> int:
        try:
            return self.fh.write(data) or 0     # None only for a non-blocking file
        except OSError as exc:
            if self.error is None:
                self.error = exc
            raise

    def seek(self, offset: int, whence: int = 0) -> int:
        return self.fh.seek(offset, whence)

    def flush(self) -> None:
        """Nothing is buffered here (:meth:`sync` puts the file on the disk)."""

    def sync(self) -> None:
        os.fsync(self.fh.fileno())

    def close(self) -> None:
        self.fh.close()


class FileWriter:
    """The MCAP file of one run, written from batches of hand-offs through foxglove-sdk's MCAP
    writer (a message is one call into its Rust writer: a fifth of the Python ``mcap``
    library's cost). A channel is written with its first message: a topic with no message
    (the truth of a real rig, the frames when they are not recorded) has no channel in the
    file."""

    def __init__(self, spec: dict[str, Any]) -> None:
        self.spec = spec
        n = len(TOPIC_NAMES)
        self.written = [0] * n
        self.own = 0                    # the writer's own events among written
        self.flushed: tuple[list[int], int] = ([0] * n, 0)   # written, own at the last flush
        self.invalid = 0
        self.invalid_reported = 0
        self.invalid_last = ""
        self.dropped = [0] * n
        self.reported_drops = [0] * n
        self.drop_time_ns = 0
        self.last_time_ns = 0
        self.final = False
        self.error: str | None = None
        self.unwritten = 0
        self.sink: _Sink | None = None
        self.writer: MCAPWriter | None = None
        self.context: foxglove.Context | None = None
        self.channels: list[foxglove.Channel] = []     # TOPIC_NAMES', then LOG_TOPIC's
        self.logs: list[Callable[[bytes, int], None]] = []     # their log(data, log time ns)
        self.figures: Figures | None = None
        self.kept: list[list[tuple]] = [[] for _ in TOPIC_NAMES]   # written, not yet figured
        self.kept_n = 0
        self.kept_plain = True          # no number of theirs is other than a float or an int
        self._keep: list[Any] | None = None
        self.live: LiveView | None = None
        self.live_out: list[tuple[int, int, bytes]] = []   # written, not yet served live

    def keep_figures(self) -> None:
        """From now on, keep the file's review figures as batches are written: the hand-offs
        written go to a :class:`~sma_hil.log.summary.Figures` every ``_FIGURES_BATCH``. (numpy
        is imported here, after the recorder has its answer: the start does not wait for it.)"""
        spec = self.spec
        try:
            from .summary import PENDING, Figures, gate_of

            self.figures = Figures(version=__version__, bus=spec["bus"],
                                   gate=gate_of(spec["config_toml"]),
                                   can_frames=spec["can_frames"], pending=PENDING)
        except Exception as exc:  # the file is written whatever becomes of the figures
            self._lose_figures(exc)
            return
        self._keep = [k.append for k in self.kept]

    def open(self) -> str | None:
        """Open the file and write its head; the OS's reason (strerror) when that fails."""
        try:
            self.sink = _Sink(self.spec["path"])
            self._write_head(self.sink)
        except (OSError, RuntimeError) as exc:  # RuntimeError: the SDK's; the OS's in the sink
            error: Exception = exc
            if self.writer is not None:     # the head failed after the SDK's writer opened
                writer, self.writer = self.writer, None
                try:
                    writer.close()
                except Exception:
                    pass                    # it fails the same way: the first error is kept
            if self.sink is not None:
                error = self.sink.error or exc
                self.sink.close()
            return getattr(error, "strerror", None) or str(error)
        return None

    def _write_head(self, sink: _Sink) -> None:
        spec = self.spec
        self.context = context = foxglove.Context()   # kept: the channels log into it
        self.writer = foxglove.open_mcap(sink, context=context, writer_options=(
            MCAPWriteOptions(compression=MCAPCompression.Zstd,
                             chunk_size=spec["chunk_size_bytes"], compression_threads=0,
                             disable_seeking=True)))
        schemas = [(TOPICS[t][0], schema_of(t)) for t in TOPIC_NAMES]
        schemas.append((LOG_SCHEMA_NAME, log_schema()))
        self.channels = [
            foxglove.Channel(topic, message_encoding="json", context=context,
                             schema=foxglove.Schema(name=name, encoding="jsonschema",
                                                    data=json.dumps(schema).encode()))
            for topic, (name, schema) in zip((*TOPIC_NAMES, LOG_TOPIC), schemas, strict=True)]
        self.logs = [c.base.log for c in self.channels]
        self.writer.write_metadata(METADATA_NAME, {
            "version": __version__, "log_format": str(LOG_FORMAT), "config": spec["config_toml"],
            "bus": spec["bus"],
            "can_frames": "true" if spec["can_frames"] else "false"})
        now = time.time_ns()
        for name, data in spec["attachments"].items():
            self.writer.attach(log_time=now, create_time=now, name=name,
                               media_type=_media_type(name), data=data)
        self.writer.flush()

    def batch(self, payload: bytes, count: int) -> None:
        """Write one batch of ``count`` messages (or count them, once the file has failed)."""
        if self.error is not None:
            self.unwritten += count
            return
        try:
            items, dropped, drop_time_ns, final = pickle.loads(payload)
        except Exception as exc:  # e.g. a value of a class this process cannot import
            self.invalid += count
            self.invalid_last = f"a batch of {count} messages could not be read: {exc}"
            items = ()
        else:
            self.dropped, self.drop_time_ns = list(dropped), drop_time_ns
            self.final = self.final or final
        try:
            self._write(items)
            self._report_losses()
        except Exception as exc:  # reported through the stats' error
            self._fail(exc)
        self._check_sink()
        self._serve()

    def _write(self, items: Any) -> None:
        encoders, logs, written = ENCODERS, self.logs, self.written
        keep = self._keep
        serve = None if self.live is None else self.live_out.append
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
                self.invalid += 1
                self.invalid_last = f"{TOPIC_NAMES[code]}: {exc}"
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
        if self.figures is not None:
            self.figures.span(first, last)
            self.kept_n += kept
            self.kept_plain = self.kept_plain and non_plain_count() == non_plain
            if self.kept_n >= _FIGURES_BATCH:
                self._figure()

    def _figure(self) -> None:
        """Give the figures the hand-offs kept so far."""
        if self.figures is None:
            return
        try:
            self.figures.add_hand_offs(self.kept, self.kept_plain)
        except Exception as exc:  # e.g. an int too large for a float: the figures go
            self._lose_figures(exc)
        for k in self.kept:
            k.clear()
        self.kept_n = 0
        self.kept_plain = True

    def start_live(self) -> str | None:
        """Start the live view the specification asks for (``live``: (host, port), or None);
        the reason when it cannot listen there."""
        address = self.spec.get("live")
        if address is None:
            return None
        from . import live

        try:
            self.live = live.start(address)
        except InputError as exc:
            return str(exc)
        return None

    def _serve(self) -> None:
        """Send what was written since the last call to the live view's clients."""
        if self.live is None or not self.live_out:
            return
        try:
            self.live.publish(self.live_out)
        except Exception as exc:  # the file is written whatever becomes of the view
            print(f"sma_hil.log.writer: live view given up: {type(exc).__name__}: {exc}",
                  file=sys.stderr)
            self.stop_live()
        self.live_out.clear()

    def stop_live(self) -> None:
        """Stop the live view, if one runs (a view that fails to stop is left: the file is
        written whatever becomes of it)."""
        if self.live is not None:
            view, self.live = self.live, None
            try:
                view.close()
            except Exception as exc:
                print(f"sma_hil.log.writer: live view did not stop cleanly: "
                      f"{type(exc).__name__}: {exc}", file=sys.stderr)

    def _lose_figures(self, exc: Exception) -> None:
        """The figures cannot follow the file (the file itself is unaffected)."""
        self.figures = None
        self._keep = None
        print(f"sma_hil.log.writer: review figures given up: {type(exc).__name__}: {exc}",
              file=sys.stderr)

    def _report_losses(self) -> None:
        dropped = self.dropped
        if dropped != self.reported_drops:
            new = [d - r for d, r in zip(dropped, self.reported_drops, strict=True)]
            self.reported_drops = dropped
            parts = ", ".join(f"{TOPIC_NAMES[i]} {k}" for i, k in enumerate(new) if k)
            self._own_event(
                max(self.drop_time_ns, self.last_time_ns), "warning", "queue_overflow",
                f"recorder queue full: dropped {sum(new)} messages ({parts}); "
                f"{sum(dropped)} in total")
        if self.invalid != self.invalid_reported:
            new_invalid = self.invalid - self.invalid_reported
            self.invalid_reported = self.invalid
            self._own_event(
                self.last_time_ns, "error", "invalid_message",
                f"{new_invalid} messages did not fit the log contract and were not written "
                f"(last: {self.invalid_last}); {self.invalid} in total")

    def _log_twin(self, log_time_ns: int, event: tuple) -> None:
        """Write ``event``'s twin on :data:`LOG_TOPIC` (Foxglove's Log panel)."""
        data = encode_log(log_time_ns, *event[2:5])
        self.logs[LOG_CODE](data, log_time_ns)
        if self.live is not None:
            self.live_out.append((LOG_CODE, log_time_ns, data))

    def _own_event(self, log_time_ns: int, level: str, kind: str, message: str) -> None:
        item = (EVENT, log_time_ns, level, kind, message)
        data = encode_event(item)
        self.logs[EVENT](data, log_time_ns)
        self.written[EVENT] += 1
        self.own += 1
        if self.live is not None:
            self.live_out.append((EVENT, log_time_ns, data))
        self._log_twin(log_time_ns, item)
        if self.figures is not None:
            self.figures.span(log_time_ns, log_time_ns)
            self.kept[EVENT].append(item)

    def flush(self) -> None:
        """Close the open chunk, write it and fsync."""
        if self.error is None:
            try:
                self._mcap.flush()
                self._sync()
            except Exception as exc:
                self._fail(exc)
            self._check_sink()
            if self.error is None:
                self.flushed = (list(self.written), self.own)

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
                self._mcap.close()
                self._sync()
            except Exception as exc:
                self._fail(exc)
            self._check_sink()
        self._serve()
        self.stop_live()
        if self.sink is not None:
            self.sink.close()

    @property
    def _mcap(self) -> MCAPWriter:
        if self.writer is None:
            raise RuntimeError("the file is not open")
        return self.writer

    def _sync(self) -> None:
        if self.sink is not None:
            self.sink.sync()

    def _check_sink(self) -> None:
        """Fail on a write the SDK's writer could not make (its channels do not raise)."""
        if self.error is None and self.sink is not None and self.sink.error is not None:
            self._fail(self.sink.error)

    def _fail(self, exc: Exception) -> None:
        if self.sink is not None and self.sink.error is not None:
            exc = self.sink.error       # the OS's error, not the SDK's wrapping of it
        self.error = f"{type(exc).__name__}: {exc}"
        # what was written after the last flush is not known to be in the file: not written
        written, own = self.flushed
        self.unwritten += (sum(self.written) - self.own) - (sum(written) - own)
        self.written, self.own = list(written), own
        writer, self.writer = self.writer, None
        self.channels, self.logs = [], []
        if writer is not None:
            try:
                writer.close()
            except Exception:
                pass                # the file is already failing; the first error is kept

    def final_figures(self) -> dict[str, Any] | None:
        """The review figures of the finished file (None: it failed, or they were lost)."""
        if self.error is not None or self.figures is None:
            return None
        self._figure()
        if self.figures is None:
            return None
        try:
            return self.figures.summary()
        except Exception as exc:  # the file is finished whatever the figures do
            self._lose_figures(exc)
            return None

    def report(self) -> dict[str, Any]:
        """Messages written per topic (those known to be in the file: up to the last flush, or
        all once finished), the own events among them, invalid and not written counts, error."""
        error = self.error
        if error is not None:
            error = error[:_REPORT_ERROR_CHARS]
        return {"written": self.written, "own": self.own, "invalid": self.invalid,
                "unwritten": self.unwritten, "error": error}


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
