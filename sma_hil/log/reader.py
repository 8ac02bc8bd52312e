"""Reading a run's MCAP log into numpy columns.

:func:`read_log` reads every message, validating the CRC of every chunk and of the data
section. A truncated file (a crashed or killed run: no footer) is read up to the last complete
chunk; :attr:`Log.recovery` then says how much was recovered. A file that is not an MCAP file,
not an sma-hil log (no ``sma_hil`` metadata record), or is corrupt inside a complete file,
raises :class:`~sma_hil.errors.InputError` (one line). A topic of the contract with no channel
in the file is read as empty: the recorder writes a channel with its first message, so a real
rig's log has no ``/plant/truth`` and one without CAN frames no ``/can/frames``.
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass, field
from operator import itemgetter
from pathlib import Path
from typing import Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Chunk, Message, Metadata
from mcap.stream_reader import StreamReader, breakup_chunk

from .. import outputs
from ..errors import InputError
from .schema import METADATA_NAME, TOPICS

MAGIC = b"\x89MCAP0\r\n"
_NUMERIC_TOPICS = ("/rig/encoder", "/rig/command", "/ekf/state", "/plant/truth", "/loop/timing")
_INT_FIELDS = frozenset({"seq", "counts", "rig_time_us", "cycle"})
#: Fields added after 0.1: a log without them reads them as null (``late_arrival`` as false).
OPTIONAL_FIELDS = frozenset({"reference_rad", "arrival_us", "late_arrival"})
_BOOL_FIELDS = frozenset({"deadline_miss", "late_arrival"})


@dataclass
class Series:
    """One numeric topic as columns: ``log_time_ns`` (int64) and one array per field (ints as
    int64, numbers as float64 with null as NaN, ``deadline_miss`` and ``late_arrival`` as bool,
    ``var`` as (n, 4))."""

    log_time_ns: np.ndarray
    fields: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.log_time_ns)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.fields[name]


@dataclass(frozen=True)
class Event:
    log_time_ns: int
    level: str
    kind: str
    message: str


@dataclass
class Frames:
    """The /can/frames messages, in file order: ``log_time_ns`` (int64), ``id`` (int64),
    ``dlc`` (int64), ``data`` (the payloads, bytes each) and ``rx`` (bool: received by the
    host; False: sent)."""

    log_time_ns: np.ndarray
    id: np.ndarray
    dlc: np.ndarray
    data: list[bytes]
    rx: np.ndarray

    def __len__(self) -> int:
        return len(self.log_time_ns)


@dataclass(frozen=True)
class Recovery:
    """What was read from a truncated or damaged file: for a damaged one (its index intact)
    ``lost_chunks`` chunks that did not read and ``lost_messages`` messages in them."""

    messages: int
    chunks: int
    start_ns: int
    end_ns: int
    bytes_read: int
    file_size: int
    reason: str
    damaged: bool = False
    lost_chunks: int = 0
    lost_messages: int | None = None

    @property
    def span_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9 if self.messages else 0.0

    def describe(self) -> str:
        if self.damaged:
            lost = "" if self.lost_messages is None else f"{self.lost_messages} messages in "
            return (f"damaged file ({self.reason}): {lost}{self.lost_chunks} of "
                    f"{self.chunks + self.lost_chunks} chunks lost; read the others: "
                    f"{self.messages} messages, {self.span_s:.3f} s of log time")
        return (f"truncated file ({self.reason}): recovered {self.messages} messages from "
                f"{self.chunks} complete chunks, {self.span_s:.3f} s of log time "
                f"({self.bytes_read} of {self.file_size} bytes)")


@dataclass
class Log:
    """Everything :func:`read_log` took from a file."""

    path: Path
    metadata: dict[str, str]
    attachments: list[str]
    series: dict[str, Series]
    frames: dict[str, int]
    events: list[Event]
    messages: int
    start_ns: int
    end_ns: int
    recovery: Recovery | None = None
    can: Frames | None = None
    """The CAN frames themselves, when :func:`read_log` was asked to keep them."""

    @property
    def frames_recorded(self) -> bool:
        return self.metadata.get("can_frames", "true") != "false"


@dataclass
class _Columns:
    """Per-chunk numpy blocks of one numeric topic, joined at the end."""

    names: tuple[str, ...]
    has_var: bool
    times: list[np.ndarray] = field(default_factory=list)
    blocks: list[np.ndarray] = field(default_factory=list)
    var: list[np.ndarray] = field(default_factory=list)

    def add(self, times: list[int], rows: list[dict]) -> None:
        optional = OPTIONAL_FIELDS.intersection(self.names)
        if optional:      # a log of an earlier version has no such field: nan (null)
            block = np.array([[r.get(n) if n in optional else r[n] for n in self.names]
                              for r in rows], dtype=float)
        else:
            block = np.array(list(map(itemgetter(*self.names), rows)), dtype=float)
        self.blocks.append(block.reshape(len(rows), len(self.names)))
        self.times.append(np.array(times, dtype=np.int64))
        if self.has_var:
            var = np.array([r["var"] for r in rows], dtype=float)
            if var.shape != (len(rows), 4):
                raise ValueError("var is not 4 numbers")
            self.var.append(var)

    def series(self) -> Series:
        times = np.concatenate(self.times) if self.times else np.empty(0, np.int64)
        block = np.concatenate(self.blocks) if self.blocks else np.empty((0, len(self.names)))
        out: dict[str, np.ndarray] = {}
        for i, name in enumerate(self.names):
            col = block[:, i]
            if name in _INT_FIELDS:
                col = col.astype(np.int64)
            elif name in _BOOL_FIELDS:
                col = np.nan_to_num(col, nan=0.0).astype(bool)
            out[name] = col
        if self.has_var:
            out["var"] = np.concatenate(self.var) if self.var else np.empty((0, 4))
        return Series(times, out)


def _names(topic: str) -> tuple[str, ...]:
    return tuple(k for k in TOPICS[topic][1] if k != "var")


class _Reader:
    """Accumulates the records of one file."""

    def __init__(self, path: Path, keep_frames: bool = False) -> None:
        self.path = path
        self.keep_frames = keep_frames
        self.frame_times: list[int] = []
        self.frame_rows: list[dict] = []
        self.channels: dict[int, Channel] = {}
        self.metadata: dict[str, str] | None = None
        self.attachments: list[str] = []
        self.columns = {t: _Columns(_names(t), "var" in TOPICS[t][1]) for t in _NUMERIC_TOPICS}
        self.frames = {"rx": 0, "tx": 0}
        self.events: list[Event] = []
        self.messages = 0
        self.chunks = 0
        self.start_ns: int | None = None
        self.end_ns: int | None = None

    def record(self, record: Any, inner: list[Any] | None) -> None:
        """Take one top-level record (``inner``: the records of a chunk)."""
        if inner is not None:
            self.chunks += 1
            self.messages_of(inner)
        elif isinstance(record, Channel):
            self.channels[record.id] = record
        elif isinstance(record, Metadata) and record.name == METADATA_NAME:
            self.metadata = dict(record.metadata)
        elif isinstance(record, Attachment):
            self.attachments.append(record.name)
        elif isinstance(record, Message):
            self.messages_of([record])

    def messages_of(self, records: list[Any]) -> None:
        by_channel: dict[int, tuple[list[int], list[bytes]]] = {}
        for r in records:
            if type(r) is Message:
                entry = by_channel.get(r.channel_id)
                if entry is None:
                    entry = by_channel[r.channel_id] = ([], [])
                entry[0].append(r.log_time)
                entry[1].append(r.data)
            elif isinstance(r, Channel):
                self.channels[r.id] = r
        for channel_id, (times, datas) in by_channel.items():
            channel = self.channels.get(channel_id)
            if channel is None:
                raise InputError(f"{self.path}: a message on channel {channel_id}, which the "
                                 "file never defines")
            if channel.topic not in TOPICS:
                continue
            try:
                self._decode(channel.topic, times, datas)
            except (ValueError, KeyError, TypeError) as exc:
                raise InputError(f"{self.path}: a {channel.topic} message does not fit the log "
                                 f"contract ({type(exc).__name__}: {exc})") from None
            self.messages += len(times)
            lo, hi = min(times), max(times)
            self.start_ns = lo if self.start_ns is None else min(lo, self.start_ns)
            self.end_ns = hi if self.end_ns is None else max(hi, self.end_ns)

    def _decode(self, topic: str, times: list[int], datas: list[bytes]) -> None:
        rows = json.loads(b"[" + b",".join(datas) + b"]")
        if len(rows) != len(datas):
            raise ValueError("a message is not one JSON value")
        if topic in self.columns:
            self.columns[topic].add(times, rows)
        elif topic == "/can/frames":
            n_rx = sum(1 for r in rows if r["dir"] == "rx")
            self.frames["rx"] += n_rx
            self.frames["tx"] += len(rows) - n_rx
            if self.keep_frames:
                self.frame_times.extend(times)
                self.frame_rows.extend(rows)
        else:
            self.events.extend(Event(t, r["level"], r["kind"], r["message"])
                               for t, r in zip(times, rows, strict=True))


    def can(self) -> Frames | None:
        """The frames kept (None: not asked to keep them)."""
        if not self.keep_frames:
            return None
        rows = self.frame_rows
        try:
            data = [bytes.fromhex(r["data_hex"]) for r in rows]
            dlc = np.fromiter((r["dlc"] for r in rows), np.int64, len(rows))
            ids = np.fromiter((r["id"] for r in rows), np.int64, len(rows))
        except (ValueError, KeyError, TypeError, OverflowError) as exc:
            raise InputError(f"{self.path}: a /can/frames message does not fit the log "
                             f"contract ({type(exc).__name__}: {exc})") from None
        if any(len(d) != n for d, n in zip(data, dlc.tolist(), strict=True)):
            raise InputError(f"{self.path}: a /can/frames message's dlc is not its data's length")
        return Frames(np.array(self.frame_times, dtype=np.int64), ids, dlc, data,
                      np.fromiter((r["dir"] == "rx" for r in rows), bool, len(rows)))


def _why(exc: BaseException) -> str:
    if isinstance(exc, (EndOfFile, struct.error)):
        return "the file ends inside a record"
    if isinstance(exc, RecordLengthLimitExceeded):
        return "a record is longer than the file"
    text = str(exc)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _read_by_index(path: Path, size: int, failure: Exception,
                   keep_frames: bool) -> tuple[_Reader, Recovery]:
    """Read a finished file chunk by chunk through its summary's index, past the chunks that
    do not read (a flipped bit, a zeroed block: their CRC or compression fails); the
    statistics say how many messages they held. A file whose index does not read either is
    corrupt (one line)."""
    acc = _Reader(path, keep_frames)
    lost = 0
    try:
        with path.open("rb") as fh:
            reader = SeekingReader(fh, validate_crcs=True, record_size_limit=size)
            summary = reader.get_summary()
            if summary is None or not summary.chunk_indexes:
                raise ValueError("no chunk index")
            acc.channels.update(summary.channels)
            for record in reader.iter_metadata():
                acc.record(record, None)
            acc.attachments.extend(a.name for a in summary.attachment_indexes)
            for index in summary.chunk_indexes:
                try:
                    fh.seek(index.chunk_start_offset + 1 + 8)
                    chunk = Chunk.read(ReadDataStream(fh))
                    # the index is written apart from the chunk: a chunk that no longer
                    # matches it (zeroed, its CRC field too) is damaged
                    if (chunk.compression, len(chunk.data), chunk.uncompressed_size) != (
                            index.compression, index.compressed_size, index.uncompressed_size):
                        raise ValueError("the chunk does not match its index")
                    inner = list(breakup_chunk(chunk, validate_crc=True))
                except Exception:  # this chunk is damaged; the next may not be
                    lost += 1
                    continue
                acc.record(chunk, inner)
            total = None if summary.statistics is None else sum(
                n for c, n in summary.statistics.channel_message_counts.items()
                if c in summary.channels and summary.channels[c].topic in TOPICS)
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"{path}: corrupt MCAP file ({_why(failure)}; its index does not read "
                         f"either: {_why(exc)})") from None
    return acc, Recovery(acc.messages, acc.chunks, acc.start_ns or 0, acc.end_ns or 0, size,
                         size, _why(failure), True, lost,
                         None if total is None else total - acc.messages)


def read_log(path: str | Path, progress: bool = False, keep_frames: bool = False) -> Log:
    """Read an sma-hil MCAP log; see the module docstring for what is an error.
    ``progress``: a progress bar on stderr while reading (a terminal's); ``keep_frames``: keep
    the CAN frames themselves (:attr:`Log.can`), not only their counts."""
    path = Path(path)
    try:
        fh = path.open("rb")
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc.strerror}") from None
    with fh:
        size = os.fstat(fh.fileno()).st_size
        if size == 0:
            raise InputError(f"{path}: empty file, not an MCAP log")
        if fh.read(len(MAGIC)) != MAGIC:
            raise InputError(f"{path}: not an MCAP file")
        complete = False
        if size >= 2 * len(MAGIC):
            fh.seek(size - len(MAGIC))
            complete = fh.read(len(MAGIC)) == MAGIC
        fh.seek(0)
        acc = _Reader(path, keep_frames)
        failure: Exception | None = None
        offset = 0
        records = StreamReader(fh, validate_crcs=True, emit_chunks=True,
                               record_size_limit=size).records
        with outputs.progress(size, f"reading {path.name}", show=progress) as report:
            while True:
                try:
                    record = next(records)
                    inner = breakup_chunk(record, validate_crc=True) \
                        if isinstance(record, Chunk) else None
                except StopIteration:
                    break
                except Exception as exc:  # any failure to parse: the file ends or is damaged
                    failure = exc
                    break
                acc.record(record, inner)
                offset = fh.tell()
                if inner is not None:
                    report(offset)
    recovery = None
    if failure is not None and complete:
        # a damaged chunk in a finished file: its index says where every other chunk is
        acc, recovery = _read_by_index(path, size, failure, keep_frames)
    elif failure is not None:
        reason = "no footer: the writer never finished" if offset == size else _why(failure)
        recovery = Recovery(acc.messages, acc.chunks, acc.start_ns or 0, acc.end_ns or 0,
                            offset, size, reason)
        if acc.messages == 0:
            raise InputError(f"{path}: truncated before the first complete chunk "
                             f"({recovery.reason}); nothing to review")
    if acc.metadata is None:
        raise InputError(f"{path}: not an sma-hil log (no '{METADATA_NAME}' metadata record)")
    present = {c.topic: c for c in acc.channels.values()}
    for topic in TOPICS.keys() & present.keys():
        if present[topic].message_encoding != "json":
            raise InputError(f"{path}: {topic} is encoded as "
                             f"{present[topic].message_encoding!r}, not json")
    return Log(path=path, metadata=acc.metadata, attachments=acc.attachments,
               series={t: c.series() for t, c in acc.columns.items()}, frames=acc.frames,
               events=acc.events, messages=acc.messages, start_ns=acc.start_ns or 0,
               end_ns=acc.end_ns or 0, recovery=recovery, can=acc.can())
