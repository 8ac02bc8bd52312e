"""The MCAP file of one run as the writer process writes it: foxglove-sdk's MCAP writer over an
unbuffered file, one channel a topic (the log contract's, then the events' Log twins), the
``sma_hil`` metadata and the attachments at its head, and the first OS error of a write kept.

A message is one call into the SDK's Rust writer (:attr:`McapFile.logs`, ``log(data, log time
ns)`` per topic code): a fifth of the Python ``mcap`` library's cost. A channel is written with
its first message: a topic with no message has no channel in the file.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from typing import Any

import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions, MCAPWriter

from .. import __version__
from .schema import (
    LOG_FORMAT,
    LOG_SCHEMA_NAME,
    LOG_TOPIC,
    METADATA_NAME,
    TOPIC_NAMES,
    TOPICS,
    log_schema,
    schema_of,
)


def _media_type(name: str) -> str:
    return "text/plain" if name.lower().endswith((".dbc", ".toml", ".txt", ".md")) else \
        "application/octet-stream"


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


class McapFile:
    """One run's MCAP file (``spec``: the recorder's specification). :meth:`open` writes the
    head; :attr:`logs` write messages; :meth:`flush` closes the open chunk and fsyncs;
    :meth:`close` writes the summary and index. After :meth:`fail` (or a write that failed)
    nothing more is written and :attr:`logs` is empty."""

    def __init__(self, spec: dict[str, Any]) -> None:
        self.spec = spec
        self.logs: list[Callable[[bytes, int], None]] = []
        """Per topic code (TOPIC_NAMES', then LOG_TOPIC's): log(data, log time ns)."""
        self._sink: _Sink | None = None
        self._writer: MCAPWriter | None = None
        self._context: foxglove.Context | None = None   # kept: the channels log into it

    def open(self) -> str | None:
        """Open the file and write its head; the OS's reason (strerror) when that fails."""
        try:
            self._sink = _Sink(self.spec["path"])
            self._write_head(self._sink)
        except (OSError, RuntimeError) as exc:  # RuntimeError: the SDK's; the OS's in the sink
            error: Exception = exc
            if self._writer is not None:    # the head failed after the SDK's writer opened
                writer, self._writer = self._writer, None
                try:
                    writer.close()
                except Exception:
                    pass                    # it fails the same way: the first error is kept
            if self._sink is not None:
                error = self._sink.error or exc
                self._sink.close()
            return getattr(error, "strerror", None) or str(error)
        return None

    def _write_head(self, sink: _Sink) -> None:
        spec = self.spec
        self._context = context = foxglove.Context()
        self._writer = writer = foxglove.open_mcap(sink, context=context, writer_options=(
            MCAPWriteOptions(compression=MCAPCompression.Zstd,
                             chunk_size=spec["chunk_size_bytes"], compression_threads=0,
                             disable_seeking=True)))
        schemas = [(TOPICS[t][0], schema_of(t)) for t in TOPIC_NAMES]
        schemas.append((LOG_SCHEMA_NAME, log_schema()))
        channels = [
            foxglove.Channel(topic, message_encoding="json", context=context,
                             schema=foxglove.Schema(name=name, encoding="jsonschema",
                                                    data=json.dumps(schema).encode()))
            for topic, (name, schema) in zip((*TOPIC_NAMES, LOG_TOPIC), schemas, strict=True)]
        self.logs = [c.base.log for c in channels]
        writer.write_metadata(METADATA_NAME, {
            "version": __version__, "log_format": str(LOG_FORMAT), "config": spec["config_toml"],
            "bus": spec["bus"], "backend": spec["backend"],
            "can_frames": "true" if spec["can_frames"] else "false"})
        now = time.time_ns()
        for name, data in spec["attachments"].items():
            writer.attach(log_time=now, create_time=now, name=name,
                          media_type=_media_type(name), data=data)
        writer.flush()

    @property
    def write_error(self) -> OSError | None:
        """The first OS error of a write to the file (the SDK's channels do not raise)."""
        return None if self._sink is None else self._sink.error

    def flush(self) -> None:
        """Close the open chunk, write it and fsync (raises what the SDK or the OS raise)."""
        self._mcap.flush()
        self._sync()

    def close(self) -> None:
        """Write the summary and index, fsync (raises as :meth:`flush`)."""
        self._mcap.close()
        self._sync()

    def release(self) -> None:
        """Close the file descriptor (after :meth:`close` or :meth:`fail`)."""
        if self._sink is not None:
            self._sink.close()

    def fail(self) -> None:
        """Stop writing: the SDK's writer is closed as far as it goes (the file is already
        failing; the first error is kept), the channels dropped."""
        writer, self._writer = self._writer, None
        self.logs = []
        if writer is not None:
            try:
                writer.close()
            except Exception:
                pass

    @property
    def _mcap(self) -> MCAPWriter:
        if self._writer is None:
            raise RuntimeError("the file is not open")
        return self._writer

    def _sync(self) -> None:
        if self._sink is not None:
            self._sink.sync()
