"""``sma-hil review``: read a run's MCAP log and summarise it.

    sma-hil review FILE.mcap            the summary as a table
    sma-hil review FILE.mcap --json     the same figures as one JSON object (docs/LOG.md)
    sma-hil review FILE.mcap --plot FILE.png   and a multi-panel figure (:mod:`sma_hil.plot`)

:func:`read_log` reads every message into numpy columns, validating the CRC of every chunk and
of the data section. A truncated file (a crashed or killed run: no footer) is read up to the
last complete chunk; :attr:`Log.recovery` then says how much was recovered and the command
line prints a one-line warning and exits 0. A file that is not an MCAP file, not an sma-hil log
(no ``sma_hil`` metadata record), misses one of the contract's topics (the recorder registers
all seven in every file, with or without messages), or is corrupt inside a complete file, raises
:class:`~sma_hil.errors.InputError` (one line; exit code 2).

The summary's figures (:func:`summarize`):

- ``duration_s``: log time of the last message minus that of the first, s;
- ``cycles``: /loop/timing messages; for a log without a control loop (``simulate``), the
  /rig/command samples; ``deadline_misses``: timing messages with ``deadline_miss`` true;
- ``latency_us``: percentiles (linear interpolation) and maximum of the finite latencies;
- ``frames``: /can/frames messages per direction (null when the recorder had CAN frames off),
  and ``rejected``: events of kind ``frame_rejected`` (the loop logs one per rejected frame);
- ``rms_error``: root mean square of estimate minus truth over the samples present on both
  /ekf/state and /plant/truth (paired by ``seq``; non-finite values skipped);
- ``nis``: over the samples the estimator used (NIS at or below its gate; a gated sample is
  a rejected glitch, not evidence of the filter's consistency): the mean NIS and the fraction
  inside ``band``, the two-sided 95 % chi-square interval of 1 dof (a consistent filter has a
  mean of 1 and 95 % inside), and ``accepted``, the count;
- ``tracking``: the closed loop's reference minus the measured angle (RMS and largest, rad;
  null in open loop);
- ``trip``: the safety trip's cause, log time from the start (s) and detail (null without);
- ``version``, ``bus``: of the run (its metadata);
- ``events``: count per kind.

A figure that the log cannot give (no truth, no estimator, no loop) is null; the keys are
always present.
"""

from __future__ import annotations

import json
import math
import os
import struct
import tomllib
from collections import Counter
from dataclasses import dataclass, field
from operator import itemgetter
from pathlib import Path
from statistics import NormalDist
from typing import Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Chunk, Message, Metadata
from mcap.stream_reader import StreamReader, breakup_chunk

from . import outputs
from .errors import InputError
from .recorder import METADATA_NAME, TOPICS

MAGIC = b"\x89MCAP0\r\n"
REJECTED_KIND = "frame_rejected"
STATES = ("theta_rad", "omega_rad_s", "sigma_MPa", "temp_C")
# two-sided 95 % interval of chi-square with 1 dof: the squares of the normal's 51.25 % and
# 98.75 % quantiles (no scipy import on the command line's path)
NIS_BAND_95 = (NormalDist().inv_cdf(0.5125) ** 2, NormalDist().inv_cdf(0.9875) ** 2)
DEFAULT_GATE = 25.0
_NUMERIC_TOPICS = ("/rig/encoder", "/rig/command", "/ekf/state", "/plant/truth", "/loop/timing")
_INT_FIELDS = frozenset({"seq", "counts", "rig_time_us", "cycle"})
#: Fields added after 0.1: a log without them reads them as null.
OPTIONAL_FIELDS = frozenset({"reference_rad"})


@dataclass
class Series:
    """One numeric topic as columns: ``log_time_ns`` (int64) and one array per field (ints as
    int64, numbers as float64 with null as NaN, ``deadline_miss`` as bool, ``var`` as (n, 4))."""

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
            elif name == "deadline_miss":
                col = col.astype(bool)
            out[name] = col
        if self.has_var:
            out["var"] = np.concatenate(self.var) if self.var else np.empty((0, 4))
        return Series(times, out)


def _names(topic: str) -> tuple[str, ...]:
    return tuple(k for k in TOPICS[topic][1] if k != "var")


class _Reader:
    """Accumulates the records of one file."""

    def __init__(self, path: Path) -> None:
        self.path = path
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
        else:
            self.events.extend(Event(t, r["level"], r["kind"], r["message"])
                               for t, r in zip(times, rows, strict=True))


def _why(exc: BaseException) -> str:
    if isinstance(exc, (EndOfFile, struct.error)):
        return "the file ends inside a record"
    if isinstance(exc, RecordLengthLimitExceeded):
        return "a record is longer than the file"
    text = str(exc)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _read_by_index(path: Path, size: int, failure: Exception) -> tuple[_Reader, Recovery]:
    """Read a finished file chunk by chunk through its summary's index, past the chunks that
    do not read (a flipped bit, a zeroed block: their CRC or compression fails); the
    statistics say how many messages they held. A file whose index does not read either is
    corrupt (one line)."""
    acc = _Reader(path)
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
            total = summary.statistics.message_count if summary.statistics else None
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"{path}: corrupt MCAP file ({_why(failure)}; its index does not read "
                         f"either: {_why(exc)})") from None
    return acc, Recovery(acc.messages, acc.chunks, acc.start_ns or 0, acc.end_ns or 0, size,
                         size, _why(failure), True, lost,
                         None if total is None else total - acc.messages)


def read_log(path: str | Path, progress: bool = False) -> Log:
    """Read an sma-hil MCAP log; see the module docstring for what is an error.
    ``progress``: a progress bar on stderr while reading (a terminal's)."""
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
        acc = _Reader(path)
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
        acc, recovery = _read_by_index(path, size, failure)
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
    missing = [t for t in TOPICS if t not in present]
    if missing:
        raise InputError(f"{path}: missing topic{'s' if len(missing) > 1 else ''} "
                         f"{', '.join(missing)}")
    for topic in TOPICS:
        if present[topic].message_encoding != "json":
            raise InputError(f"{path}: {topic} is encoded as "
                             f"{present[topic].message_encoding!r}, not json")
    return Log(path=path, metadata=acc.metadata, attachments=acc.attachments,
               series={t: c.series() for t, c in acc.columns.items()}, frames=acc.frames,
               events=acc.events, messages=acc.messages, start_ns=acc.start_ns or 0,
               end_ns=acc.end_ns or 0, recovery=recovery)


def _finite(a: np.ndarray) -> np.ndarray:
    return a[np.isfinite(a)]


def _num(x: Any) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def paired(log: Log) -> tuple[Series, Series, np.ndarray, np.ndarray] | None:
    """(ekf, truth, i, j): indices such that ekf seq[i] == truth seq[j], or None when the log
    has no estimate or no truth."""
    ekf, truth = log.series["/ekf/state"], log.series["/plant/truth"]
    if not len(ekf) or not len(truth):
        return None
    _, i, j = np.intersect1d(ekf["seq"], truth["seq"], assume_unique=False,
                             return_indices=True)
    return (ekf, truth, i, j) if len(i) else None


def _gate(log: Log) -> float:
    """The estimator's innovation gate in the run's configuration (the default where the log
    does not say): samples above it were gated out, not used."""
    try:
        gate = tomllib.loads(log.metadata.get("config", "")).get("estimator", {}).get(
            "gate_chi2", DEFAULT_GATE)
        return float(gate)
    except (tomllib.TOMLDecodeError, TypeError, ValueError):
        return DEFAULT_GATE


def summarize(log: Log) -> dict[str, Any]:
    """The review summary (docs/LOG.md) as a JSON-ready dict (see the module docstring)."""
    timing = log.series["/loop/timing"]
    lat = _finite(timing["latency_us"]) if len(timing) else np.empty(0)
    latency: dict[str, float | None] = dict.fromkeys(("p50", "p99", "p999", "max"))
    if len(lat):
        p50, p99, p999 = np.percentile(lat, [50.0, 99.0, 99.9])
        latency = {"p50": float(p50), "p99": float(p99), "p999": float(p999),
                   "max": float(lat.max())}
    kinds = Counter(e.kind for e in log.events)
    rms: dict[str, float | None] = dict.fromkeys(STATES)
    pairs = paired(log)
    if pairs is not None:
        ekf, truth, i, j = pairs
        for name in STATES:
            err = _finite(ekf[name][i] - truth[name][j])
            rms[name] = float(np.sqrt(np.mean(err * err))) if len(err) else None
    nis_values = _finite(log.series["/ekf/state"]["nis"])
    nis_values = nis_values[nis_values <= _gate(log)]
    lo, hi = NIS_BAND_95
    nis: dict[str, Any] = {"mean": None, "within_95": None, "accepted": len(nis_values),
                           "band": [lo, hi]}
    if len(nis_values):
        nis["mean"] = float(nis_values.mean())
        nis["within_95"] = float(np.mean((nis_values >= lo) & (nis_values <= hi)))
    cycles = len(timing) if len(timing) else len(log.series["/rig/command"])
    recorded = log.frames_recorded
    trip = None
    # trip times count from the run's start (its sample 0), not from the set-up before it
    t0_ns = next((e.log_time_ns for e in log.events if e.kind == "start"), log.start_ns)
    for e in log.events:
        if e.kind == "trip":
            cause, _, detail = e.message.partition(": ")
            trip = {"cause": cause, "time_s": (e.log_time_ns - t0_ns) / 1e9, "detail": detail}
            break
    return {
        "version": log.metadata.get("version"),
        "bus": log.metadata.get("bus"),
        "duration_s": (log.end_ns - log.start_ns) / 1e9,
        "cycles": cycles,
        "deadline_misses": int(timing["deadline_miss"].sum()) if len(timing) else None,
        "latency_us": latency,
        "frames": {"rx": log.frames["rx"] if recorded else None,
                   "tx": log.frames["tx"] if recorded else None,
                   "rejected": kinds.get(REJECTED_KIND, 0)},
        "rms_error": rms,
        "nis": nis,
        "tracking": tracking(log),
        "trip": trip,
        "events": dict(sorted(kinds.items())),
    }


def tracking(log: Log) -> dict[str, float] | None:
    """The closed loop's tracking error, reference minus the measured angle, over the cycles
    with a reference (None in open loop): RMS and largest magnitude, rad."""
    cmd, enc = log.series["/rig/command"], log.series["/rig/encoder"]
    if not len(cmd) or not len(enc):
        return None
    ref = cmd["reference_rad"]
    has = np.isfinite(ref)
    if not has.any():
        return None
    angle = dict(zip(enc["seq"].tolist(), enc["theta_rad"].tolist(), strict=True))
    err = np.array([r - angle[q] for q, r in zip(cmd["seq"][has].tolist(), ref[has].tolist(),
                                                  strict=True) if q in angle])
    err = err[np.isfinite(err)]
    if not len(err):
        return None
    return {"rms_rad": float(np.sqrt(np.mean(err * err))),
            "max_abs_rad": float(np.max(np.abs(err)))}


def summary(path: str | Path) -> dict[str, Any]:
    """:func:`summarize` of :func:`read_log` (``path``)."""
    return summarize(read_log(path))


def _fmt(x: float | int | None, unit: str = "", spec: str = ".4g") -> str:
    if x is None:
        return "-"
    text = str(x) if isinstance(x, int) else format(x, spec)
    return f"{text} {unit}".rstrip()


def render(log: Log, figures: dict[str, Any]) -> Any:
    """The summary as a rich Table (the same figures as the JSON)."""
    from rich.table import Table

    table = Table(title=f"sma-hil review: {log.path.name}", show_header=False,
                  title_justify="left")
    table.add_column("figure", style="bold")
    table.add_column("value")
    table.add_row("version / bus", f"{log.metadata.get('version', '?')} / "
                                   f"{log.metadata.get('bus', '?')}")
    table.add_row("duration", _fmt(figures["duration_s"], "s", ".3f"))
    table.add_row("cycles", _fmt(figures["cycles"]))
    table.add_row("deadline misses", _fmt(figures["deadline_misses"]))
    lat = figures["latency_us"]
    table.add_row("latency p50 / p99 / p99.9 / max",
                  " / ".join(_fmt(lat[k], spec=".1f") for k in ("p50", "p99", "p999", "max"))
                  + (" us" if lat["max"] is not None else "  (no /loop/timing)"))
    fr = figures["frames"]
    table.add_row("frames rx / tx / rejected",
                  " / ".join(_fmt(fr[k]) for k in ("rx", "tx", "rejected")))
    rms = figures["rms_error"]
    if all(v is None for v in rms.values()):
        table.add_row("RMS error", "- (needs /ekf/state and /plant/truth)")
    else:
        units = {"theta_rad": "rad", "omega_rad_s": "rad/s", "sigma_MPa": "MPa",
                 "temp_C": "degC"}
        for name in STATES:
            table.add_row(f"RMS error {name.split('_')[0]}", _fmt(rms[name], units[name]))
    nis = figures["nis"]
    lo, hi = nis["band"]
    table.add_row(f"NIS of used samples: mean / inside [{lo:.3g}, {hi:.3g}]",
                  f"{_fmt(nis['mean'], spec='.3f')} / "
                  + ("-" if nis["within_95"] is None else f"{100 * nis['within_95']:.1f} %")
                  + " (consistent: 1 / 95 %)")
    track = figures["tracking"]
    if track is not None:
        table.add_row("tracking error RMS / max", f"{track['rms_rad']:.4g} / "
                                                  f"{track['max_abs_rad']:.4g} rad")
    trip = figures["trip"]
    table.add_row("trip", "none" if trip is None else
                  f"{trip['cause']} at {trip['time_s']:.3f} s: {trip['detail']}")
    events = figures["events"]
    table.add_row("events", ", ".join(f"{k} {n}" for k, n in events.items()) or "none")
    return table
