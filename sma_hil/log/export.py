"""Exports of a log for the lab's other tools: ``sma-hil export LOG.mcap --to FILE``.

The output's extension picks the format:

- the CAN frames (``/can/frames``) as a candump log (``.log``), Vector ASC (``.asc``), Vector
  BLF (``.blf``), all three by python-can's writers, or ASAM MDF 4 (``.mf4``, asammdf: the
  ``mf4`` extra), in the ASAM bus-logging layout (a ``CAN_DataFrame`` channel group) that
  python-can's ``MF4Reader`` and asammdf's bus-logging tools read. Each frame keeps its id
  (extended when above 0x7FF: the log holds no IDE flag, and the rig's protocol uses standard
  ids only), data, direction (rx: received by the host, tx: sent) and log time, on channel 0
  (candump's ``can0``, ASC's and BLF's channel 1). Each writer keeps time to its own
  resolution: candump and ASC to the microsecond, BLF to the nanosecond, MF4 as a float
  offset in seconds from a start time in microseconds;
- the signals (``/rig/encoder``, ``/rig/command``, ``/ekf/state``, ``/plant/truth``,
  ``/loop/timing``) and the events (``/events``) as one table, ``.csv`` (stdlib) or
  ``.parquet`` (pyarrow: the ``parquet`` extra). One row per message in log-time order (a
  stable sort: messages of one time keep the topics' order): ``log_time_ns``, ``t_s`` (seconds
  from the log's first message), ``topic``, then one column per topic and field, named
  ``TOPIC/FIELD`` (``/ekf/state/var[0]`` to ``var[3]`` for the variances), empty (null) but
  on the rows of its topic; a number the log holds as null is empty too. CSV numbers are
  written as Python's shortest round-trip text, so they read back to the bit.

The output follows the house's rules (:mod:`sma_hil.outputs`): never overwritten without
``force``, never the input, written whole or not at all. Nothing here prints: :func:`export`
returns what it wrote (:class:`Exported`, with how an incomplete log was recovered), the
command says it.
"""

from __future__ import annotations

import csv
import datetime
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import outputs
from ..errors import InputError
from .reader import Frames, Log, read_log
from .schema import TOPICS

if TYPE_CHECKING:
    import can

CAN_FORMATS = (".log", ".asc", ".blf", ".mf4")
SIGNAL_FORMATS = (".csv", ".parquet")
FORMATS = CAN_FORMATS + SIGNAL_FORMATS
#: The numeric topics, in the table's column order.
SIGNAL_TOPICS = ("/rig/encoder", "/rig/command", "/ekf/state", "/plant/truth", "/loop/timing")
EVENT_TOPIC = "/events"
EVENT_FIELDS = ("level", "kind", "message")
_MAX_STANDARD_ID = 0x7FF
_CHANNEL = 0
_EXTRA = {".mf4": ("asammdf", "mf4"), ".parquet": ("pyarrow", "parquet")}


@dataclass(frozen=True)
class Exported:
    """What :func:`export` wrote: ``rows`` frames (CAN formats) or messages (tables)."""

    path: Path
    rows: int
    what: str
    recovery: str | None = None
    """How the log was read when it is incomplete or damaged (what was recovered), or None."""


def columns_of(topic: str) -> list[str]:
    """The table's columns of ``topic``'s fields, in order: ``TOPIC/FIELD`` each."""
    names: list[str] = []
    for name in TOPICS[topic][1]:
        if name == "var":
            names.extend(f"{topic}/var[{i}]" for i in range(4))
        else:
            names.append(f"{topic}/{name}")
    return names


def table_columns() -> list[str]:
    """Every column of the exported table, in order."""
    cols = ["log_time_ns", "t_s", "topic"]
    for topic in SIGNAL_TOPICS:
        cols.extend(columns_of(topic))
    cols.extend(f"{EVENT_TOPIC}/{f}" for f in EVENT_FIELDS)
    return cols


def _format_of(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise InputError(f"--to {path}: unknown format {suffix or '(no extension)'!r}; give "
                         f"one of {', '.join(FORMATS)}")
    return suffix


def _require(suffix: str) -> None:
    """Fail with one line if the optional package ``suffix``'s writer needs is missing."""
    if suffix not in _EXTRA:
        return
    package, extra = _EXTRA[suffix]
    try:
        __import__(package)
    except ImportError:
        raise InputError(f"export to {suffix} needs {package}: pip install "
                         f"'sma-hil[{extra}]'") from None


# -- CAN frames ---------------------------------------------------------------------------------

def in_time_order(frames: Frames) -> Frames:
    """``frames`` sorted by log time (stable: frames of one time keep the log's order). A
    received frame carries the bus's receive time, so the log's order is not always time
    order; the writers want it (python-can's move a frame earlier than the last to its time)."""
    order = np.argsort(frames.log_time_ns, kind="stable")
    return Frames(frames.log_time_ns[order], frames.id[order], frames.dlc[order],
                  [frames.data[i] for i in order.tolist()], frames.rx[order])


def messages(frames: Frames) -> Iterator[Any]:
    """The frames as python-can messages (timestamp in s), in their order."""
    import can

    for t_ns, frame_id, data, rx in zip(frames.log_time_ns.tolist(), frames.id.tolist(),
                                        frames.data, frames.rx.tolist(), strict=True):
        yield can.Message(timestamp=t_ns / 1e9, arbitration_id=frame_id,
                          is_extended_id=frame_id > _MAX_STANDARD_ID, data=data, is_rx=rx,
                          channel=_CHANNEL)


def _asc_writer(path: Path, start_ns: int) -> can.io.generic.MessageWriter:
    """python-can's ASC writer with its header from the log: the date line and the Begin
    Triggerblock time are the log's start ``start_ns`` to the millisecond (the header's
    resolution), and every frame's offset is taken from that start, so absolute times read
    back to the microsecond. python-can alone writes the export's own time as the date, takes
    the offsets from the exact first frame (absolute times read back early by its
    sub-millisecond part) and writes 12:15:37.083 as "12:15:37.83", which its own reader and
    CANoe take for .830."""
    import can

    start_ms = start_ns // 1_000_000

    class Writer(can.ASCWriter):
        def __init__(self, file: Path) -> None:
            can.io.generic.TextIOMessageWriter.__init__(self, file, mode="w")
            self.channel = _CHANNEL + 1
            start = self._format_header_datetime(
                datetime.datetime.fromtimestamp(start_ms / 1e3))
            self.file.write(f"date {start}\nbase hex  timestamps absolute\n"
                            f"internal events logged\nBegin Triggerblock {start}\n")
            self.started = self.last_timestamp = start_ms / 1e3
            self.header_written = True
            self.log_event("Start of measurement", self.started)

        def _format_header_datetime(self, dt: datetime.datetime) -> str:
            return dt.strftime(self.FORMAT_DATE.format(f"{dt.microsecond // 1000:03d}"))

    return Writer(path)


def _write_python_can(path: Path, suffix: str, frames: Frames, start_ns: int) -> None:
    """The frames in a format python-can writes; ``start_ns`` is the log's start (ASC's
    header)."""
    import can

    writers: dict[str, Callable[[Path], can.io.generic.MessageWriter]] = {
        ".log": can.CanutilsLogWriter, ".blf": can.BLFWriter,
        ".asc": lambda p: _asc_writer(p, start_ns)}
    writer = writers[suffix](path)
    try:
        for msg in messages(frames):
            writer.on_message_received(msg)
    finally:
        writer.stop()


def _write_mf4(path: Path, frames: Frames) -> None:
    """The frames in ASAM MDF 4.10's bus-logging layout, written at once (python-can's
    MF4Writer appends frame by frame: minutes for an hour's log)."""
    from asammdf import MDF, Signal, Source

    n = len(frames)
    width = max([8, *map(len, frames.data)])
    samples = np.zeros(n, dtype=[
        ("CAN_DataFrame.BusChannel", "<u1"), ("CAN_DataFrame.ID", "<u4"),
        ("CAN_DataFrame.IDE", "<u1"), ("CAN_DataFrame.DLC", "<u1"),
        ("CAN_DataFrame.DataLength", "<u1"), ("CAN_DataFrame.DataBytes", f"({width},)u1"),
        ("CAN_DataFrame.Dir", "<u1"), ("CAN_DataFrame.EDL", "<u1"),
        ("CAN_DataFrame.BRS", "<u1"), ("CAN_DataFrame.ESI", "<u1")])
    samples["CAN_DataFrame.BusChannel"] = _CHANNEL
    samples["CAN_DataFrame.ID"] = frames.id
    samples["CAN_DataFrame.IDE"] = frames.id > _MAX_STANDARD_ID
    samples["CAN_DataFrame.DLC"] = frames.dlc
    samples["CAN_DataFrame.DataLength"] = frames.dlc
    samples["CAN_DataFrame.Dir"] = ~frames.rx         # ASAM: 0 Rx, 1 Tx
    data = samples["CAN_DataFrame.DataBytes"]
    for i, payload in enumerate(frames.data):
        data[i, :len(payload)] = np.frombuffer(payload, np.uint8)
    start_us = int(frames.log_time_ns[0]) // 1000 if n else 0
    mdf = MDF(version="4.10")
    try:
        mdf.header.start_time = datetime.datetime.fromtimestamp(start_us / 1e6, datetime.UTC)
        mdf.append(Signal(name="CAN_DataFrame", samples=samples,
                          timestamps=(frames.log_time_ns - start_us * 1000) / 1e9,
                          source=Source(name="sma-hil", path="sma-hil", comment="",
                                        source_type=Source.SOURCE_BUS,
                                        bus_type=Source.BUS_TYPE_CAN)))
        mdf.save(path, overwrite=True, compression=2)
    finally:
        mdf.close()


# -- signals ------------------------------------------------------------------------------------

@dataclass
class _Block:
    """One topic's rows of the table: its log times and its columns' values (numpy arrays for
    the numeric topics, NaN where the log holds null; lists of strings for the events)."""

    topic: str
    times: np.ndarray
    columns: dict[str, np.ndarray | list[str]]


def _blocks(log: Log) -> list[_Block]:
    out = []
    for topic in SIGNAL_TOPICS:
        fields = log.series[topic].fields
        parts: list[np.ndarray] = []
        for name in TOPICS[topic][1]:
            col = fields[name]
            parts.extend([col[:, i] for i in range(4)] if name == "var" else [col])
        out.append(_Block(topic, log.series[topic].log_time_ns,
                          dict(zip(columns_of(topic), parts, strict=True))))
    ev = log.events
    columns: dict[str, np.ndarray | list[str]] = {
        f"{EVENT_TOPIC}/{f}": [getattr(e, f) for e in ev] for f in EVENT_FIELDS}
    out.append(_Block(EVENT_TOPIC, np.array([e.log_time_ns for e in ev], dtype=np.int64),
                      columns))
    return out


def _order(blocks: list[_Block]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(log times in table order, each row's block, its index within the block)."""
    times = np.concatenate([b.times for b in blocks])
    block = np.concatenate([np.full(len(b.times), i) for i, b in enumerate(blocks)])
    index = np.concatenate([np.arange(len(b.times)) for b in blocks])
    order = np.argsort(times, kind="stable")
    return times[order], block[order], index[order]


def _csv_cells(column: np.ndarray | list[str]) -> list[Any]:
    """A column's CSV cells: a float as its shortest round-trip text, NaN (null) empty."""
    values = column.tolist() if isinstance(column, np.ndarray) else column
    if isinstance(column, np.ndarray) and column.dtype.kind == "f":
        return ["" if v != v else repr(v) for v in values]
    return values


def _write_csv(path: Path, log: Log) -> int:
    blocks = _blocks(log)
    cols = table_columns()
    times, block, index = _order(blocks)
    width = len(cols)
    templates = []
    for b in blocks:
        row: list[Any] = [""] * width
        row[2] = b.topic
        positions = [cols.index(c) for c in b.columns]
        cells = [_csv_cells(c) for c in b.columns.values()]
        templates.append((row, positions, cells))
    start = log.start_ns
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(cols)
        for t, bi, k in zip(times.tolist(), block.tolist(), index.tolist(), strict=True):
            row, positions, cells = templates[bi]
            row[0] = t
            row[1] = repr((t - start) / 1e9)
            for p, c in zip(positions, cells, strict=True):
                row[p] = c[k]
            writer.writerow(row)
    return len(times)


def _write_parquet(path: Path, log: Log) -> int:
    import pyarrow as pa
    import pyarrow.parquet as pq

    blocks = _blocks(log)
    times, block, index = _order(blocks)
    n = len(times)
    arrays: dict[str, Any] = {
        "log_time_ns": pa.array(times, pa.int64()),
        "t_s": pa.array((times - log.start_ns) / 1e9, pa.float64()),
        "topic": pa.array([blocks[i].topic for i in block.tolist()]).dictionary_encode()}
    for bi, b in enumerate(blocks):
        rows = np.flatnonzero(block == bi)
        picks = index[rows]
        absent = np.ones(n, dtype=bool)
        absent[rows] = False
        for name, values in b.columns.items():
            kind = _arrow_type(b.topic, name)
            if isinstance(values, np.ndarray):
                full = np.zeros(n, dtype=values.dtype)
                full[rows] = values[picks]
                mask = absent | np.isnan(full) if values.dtype.kind == "f" else absent
                arrays[name] = pa.array(full, kind, mask=mask)
            else:
                cells: list[str | None] = [None] * n
                for r, k in zip(rows.tolist(), picks.tolist(), strict=True):
                    cells[r] = values[k]
                arrays[name] = pa.array(cells, kind)
    pq.write_table(pa.table(arrays), path)
    return n


def _arrow_type(topic: str, column: str) -> Any:
    import pyarrow as pa

    field = column[len(topic) + 1:]
    spec = TOPICS[topic][1].get(field.partition("[")[0])
    kind = spec.get("type") if spec else "string"
    if kind == "integer":
        return pa.int64()
    if kind == "boolean":
        return pa.bool_()
    if kind == "string":
        return pa.string()
    return pa.float64()


# -- the command --------------------------------------------------------------------------------

def export(log_path: str | Path, out_path: str | Path, *, force: bool = False,
           progress: bool = False) -> Exported:
    """Write the log ``log_path`` as ``out_path``, in the format of its extension; bad input
    (an unknown extension, a missing or foreign log, an output that may not be written, a
    log without CAN frames for a CAN format) is an :class:`InputError`."""
    out = Path(out_path)
    suffix = _format_of(out)
    outputs.check(out, "--to", force=force, inputs=(log_path,))
    _require(suffix)
    log = read_log(log_path, progress=progress, keep_frames=suffix in CAN_FORMATS)
    try:
        result = _write(log, log_path, out, suffix)
    except OSError as exc:        # a full disk, ...: the partial file is gone
        raise InputError(f"cannot write {out}: {exc.strerror or exc}") from None
    if log.recovery is not None:
        result = replace(result, recovery=log.recovery.describe())
    return result


def _write(log: Log, log_path: str | Path, out: Path, suffix: str) -> Exported:
    with outputs.atomic(out) as tmp:
        if suffix in CAN_FORMATS:
            if log.can is None or not log.frames_recorded:
                raise InputError(f"{log_path}: {_why_no_frames(log)}: nothing to export")
            frames = in_time_order(log.can)
            if suffix == ".mf4":
                _write_mf4(tmp, frames)
            else:
                _write_python_can(tmp, suffix, frames, min(log.start_ns,
                                                           int(frames.log_time_ns[0])))
            result = Exported(out, len(frames), "CAN frames")
        elif suffix == ".csv":
            result = Exported(out, _write_csv(tmp, log), "messages")
        else:
            result = Exported(out, _write_parquet(tmp, log), "messages")
    return result


def _why_no_frames(log: Log) -> str:
    """Why a log holds no CAN frames, in words."""
    if log.metadata.get("bus", "").startswith("none"):
        return "an offline simulation (sma-hil simulate) has no bus, so no CAN frames"
    if not log.frames_recorded:
        return "the run did not record its CAN frames (log.can_frames = false)"
    return "the log holds no CAN frames"
