"""The live view: a run served over the Foxglove WebSocket protocol as it is logged.

The recorder's writer process (:mod:`sma_hil.log.writer`) holds a :class:`LiveView` when the
run asks for one (``sma-hil run --live [HOST:PORT]``) and passes it every batch it writes:
the same topics, schemas, JSON bytes and log times as the file, ``/events/log`` included. The
control cycle pays nothing for it (the writer is another process); a client that reads slowly
loses its oldest messages (foxglove-sdk's per-client backlog), never the file's.

The server listens on 127.0.0.1 (port 8765) unless another host is named: a run is seen from
another machine only when asked for. foxglove-sdk is imported here only, when a view starts.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from typing import Any

from ..errors import InputError
from .schema import LOG_SCHEMA_NAME, LOG_TOPIC, TOPIC_NAMES, TOPICS, log_schema, schema_of

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
DEFAULT_ADDRESS = f"{DEFAULT_HOST}:{DEFAULT_PORT}"
#: The code of :data:`LOG_TOPIC` in a batch of (code, log time ns, data): after the contract's.
LOG_CODE = len(TOPIC_NAMES)
#: Messages held for each client before its oldest are dropped (about 1.5 s of a 1 kHz run).
BACKLOG_MESSAGES = 10000


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT``, ``HOST``, ``:PORT`` or ``PORT`` (digits alone) (``[ADDR]:PORT`` for IPv6)
    as (host, port), the default host and port standing in for what is not given;
    :class:`InputError` if bad."""
    host, port_text = text, ""
    if text.isdigit():
        host, port_text = "", text
    elif text.startswith("["):
        addr, bracket, rest = text[1:].partition("]")
        if not bracket or (rest and not rest.startswith(":")):
            raise InputError(f"--live {text}: not HOST:PORT")
        host, port_text = addr, rest[1:]
    elif text.count(":") == 1:
        host, _, port_text = text.partition(":")
    elif ":" in text:
        raise InputError(f"--live {text}: write an IPv6 address as [ADDR]:PORT")
    try:
        port = int(port_text) if port_text else DEFAULT_PORT
    except ValueError:
        raise InputError(f"--live {text}: the port is not a number") from None
    if not 0 <= port <= 65535:
        raise InputError(f"--live {text}: the port must be 0-65535 (0: any free port)")
    return host or DEFAULT_HOST, port


class LiveView:
    """A Foxglove WebSocket server with one channel per topic of the log."""

    def __init__(self, host: str, port: int) -> None:
        """Listen on ``host``:``port`` (0: a free port; :attr:`port` says which). Raises
        OSError (or foxglove's RuntimeError) when the address cannot be listened on."""
        import foxglove

        self._context = foxglove.Context()
        schemas = [(TOPICS[t][0], schema_of(t)) for t in TOPIC_NAMES]
        schemas.append((LOG_SCHEMA_NAME, log_schema()))
        self._channels = [      # before the server: a failure here leaves nothing listening
            foxglove.Channel(topic, message_encoding="json", context=self._context,
                             schema=foxglove.Schema(name=name, encoding="jsonschema",
                                                    data=json.dumps(schema).encode()))
            for topic, (name, schema) in zip((*TOPIC_NAMES, LOG_TOPIC), schemas, strict=True)]
        self._server = foxglove.start_server(
            name="sma-hil", host=host, port=port, context=self._context,
            message_backlog_size=BACKLOG_MESSAGES)
        self.host = host
        self.port = self._server.port

    def publish(self, messages: Iterable[tuple[int, int, bytes]]) -> None:
        """Send ``messages`` ((topic code, log time ns, JSON bytes); :data:`LOG_CODE` for the
        events' Foxglove twins) to the clients subscribed to their topics."""
        logs = [c.log for c in self._channels]
        for code, t, data in messages:
            logs[code](data, log_time=t)

    def close(self) -> None:
        """Stop serving (clients are disconnected)."""
        for channel in self._channels:
            channel.close()
        self._server.stop()


def start(address: Any) -> LiveView:
    """A :class:`LiveView` on ``address`` ((host, port)); one line (:class:`InputError`) when
    it cannot listen there."""
    host, port = address
    try:
        return LiveView(host, port)
    except ImportError as exc:
        raise InputError(f"live view: foxglove-sdk does not import ({exc}): pip install "
                         "foxglove-sdk") from None
    except (OSError, RuntimeError) as exc:
        raise InputError(f"live view: cannot listen on {host}:{port}: {exc}") from None
