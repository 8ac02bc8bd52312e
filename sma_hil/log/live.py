"""The live view: a run served over the Foxglove WebSocket protocol as it is logged, or the
emulated rig served as it runs.

The recorder's writer process (:mod:`sma_hil.log.writer`) holds a :class:`LiveView` when the
run asks for one (``sma-hil run --live [HOST:PORT]``) and passes it every batch it writes:
the same topics, schemas, JSON bytes and log times as the file, ``/events/log`` included. The
control cycle pays nothing for it (the writer is another process); a client that reads slowly
loses its oldest messages (foxglove-sdk's per-client backlog), never the file's.

``sma-hil emulate --live [HOST:PORT]`` serves the emulated rig with a :class:`RigView`, the
rig's observer (:class:`sma_hil.rig.firmware.RigObserver`, met by its methods: this package does
not import the rig): :data:`RIG_TOPICS`, each message published from the rig's thread as it
happens, at its wall-clock time, through foxglove-sdk's non-blocking channel log; a topic no
client subscribes to is not even encoded.

The server listens on 127.0.0.1 (port 8765) unless another host is named: a run is seen from
another machine only when asked for. foxglove-sdk is imported here only, when a view starts.
"""

from __future__ import annotations

import json
import logging
import math
import re
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any, TypeVar

from ..config import Config
from ..errors import InputError
from ..kernel.stepper import TrueState
from ..plant import model
from .schema import (
    APPLIED_SCHEMA_NAME,
    APPLIED_TOPIC,
    ENCODER,
    ENCODERS,
    EVENT,
    FRAME,
    LOG_SCHEMA_NAME,
    LOG_TOPIC,
    TOPIC_NAMES,
    TOPICS,
    TRUTH,
    applied_schema,
    encode_applied,
    encode_log,
    log_schema,
    schema_of,
)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
DEFAULT_ADDRESS = f"{DEFAULT_HOST}:{DEFAULT_PORT}"
#: The code of :data:`LOG_TOPIC` in a batch of (code, log time ns, data): after the contract's.
LOG_CODE = len(TOPIC_NAMES)
#: Messages held for each client before its oldest are dropped (about 1.5 s of a 1 kHz run).
BACKLOG_MESSAGES = 10000
#: A channel: its topic, schema name and JSON schema.
ChannelSpec = tuple[str, str, dict[str, Any]]
#: The emulated rig's topics (:class:`RigView`), in the order of their channels.
RIG_TOPICS = ("/rig/encoder", APPLIED_TOPIC, "/plant/truth", "/can/frames", "/events", LOG_TOPIC)


_View = TypeVar("_View", bound="LiveView")


def log_channels() -> list[ChannelSpec]:
    """The log's channels: one per topic of :data:`TOPIC_NAMES`, then :data:`LOG_TOPIC`."""
    return [*((t, TOPICS[t][0], schema_of(t)) for t in TOPIC_NAMES),
            (LOG_TOPIC, LOG_SCHEMA_NAME, log_schema())]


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
            raise InputError(f"{{live}} {text}: not HOST:PORT")
        host, port_text = addr, rest[1:]
    elif text.count(":") == 1:
        host, _, port_text = text.partition(":")
    elif ":" in text:
        raise InputError(f"{{live}} {text}: write an IPv6 address as [ADDR]:PORT")
    try:
        port = int(port_text) if port_text else DEFAULT_PORT
    except ValueError:
        raise InputError(f"{{live}} {text}: the port is not a number") from None
    if not 0 <= port <= 65535:
        raise InputError(f"{{live}} {text}: the port must be 0-65535 (0: any free port)")
    return host or DEFAULT_HOST, port


class LiveView:
    """A Foxglove WebSocket server with one channel per topic of the log (or of
    ``channels``)."""

    def __init__(self, host: str, port: int, channels: Sequence[ChannelSpec] | None = None,
                 who: str = "sma-hil run") -> None:
        """Listen on ``host``:``port`` (0: a free port; :attr:`port` says which). Raises
        OSError (or foxglove's RuntimeError) when the address cannot be listened on. ``who``
        starts the SDK's lines on stderr (:func:`sdk_log_in_one_line`)."""
        import foxglove

        sdk_log_in_one_line(who)
        self._context = foxglove.Context()
        self._channels = [      # before the server: a failure here leaves nothing listening
            foxglove.Channel(topic, message_encoding="json", context=self._context,
                             schema=foxglove.Schema(name=name, encoding="jsonschema",
                                                    data=json.dumps(schema).encode()))
            for topic, name, schema in (log_channels() if channels is None else channels)]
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


class RigView(LiveView):
    """The emulated rig served live on :data:`RIG_TOPICS` (``sma-hil emulate --live``): the
    rig's observer (:meth:`sampled`, :meth:`applied`, :meth:`frame`) and its events' sink
    (:meth:`event`), called in the rig's thread. Each message is stamped with the wall clock
    (``time.time_ns``) as it is published; ``cfg`` is the rig's configuration (its encoder's
    counts a revolution, its plant for the truth's strain).

    - ``/rig/encoder`` each sample the rig took, as it encoded it (whether the frame then went
      out, was dropped or garbled by fault injection, ``/can/frames`` shows);
    - :data:`~sma_hil.log.schema.APPLIED_TOPIC` each valid PWM_CMD the rig applied;
    - ``/plant/truth`` the plant's exact state at each sample;
    - ``/can/frames`` every frame the rig sent (``dir`` ``rx``: towards the host) and received
      (``tx``: from the host), ``dir`` read as in the log, from the host's side;
    - ``/events`` and its ``foxglove.Log`` twin ``/events/log`` the firmware's events.
    """

    def __init__(self, host: str, port: int, cfg: Config, who: str = "sma-hil emulate") -> None:
        specs = {t: (t, n, s) for t, n, s in log_channels()}
        specs[APPLIED_TOPIC] = (APPLIED_TOPIC, APPLIED_SCHEMA_NAME, applied_schema())
        super().__init__(host, port, [specs[t] for t in RIG_TOPICS], who)
        self._p = model.Params.from_config(cfg)
        self._rad_per_count = 2 * math.pi / cfg.encoder.counts_per_rev
        (self._encoder, self._applied, self._truth, self._frames, self._events,
         self._log) = self._channels
        self._encode_encoder, self._encode_truth, self._encode_frame, self._encode_event = (
            ENCODERS[ENCODER], ENCODERS[TRUTH], ENCODERS[FRAME], ENCODERS[EVENT])

    def sampled(self, k: int, counts: int, rig_time_us: int, truth: TrueState) -> None:
        """Sample ``k``: its ENCODER values (counts, the rig's time in us) and the true state."""
        encoder, truth_channel = self._encoder, self._truth
        if encoder.has_sinks():
            t = time.time_ns()
            encoder.log(self._encode_encoder(
                (ENCODER, t, k, counts, counts * self._rad_per_count, rig_time_us)), log_time=t)
        if truth_channel.has_sinks():
            t = time.time_ns()
            s = truth
            truth_channel.log(self._encode_truth(
                (TRUTH, t, k, s.theta_rad, s.omega_rad_s, s.sigma_Pa * 1e-6, s.temp_C, s.xi,
                 model.strain(self._p, s.theta_rad))), log_time=t)

    def applied(self, k: int, duty: float, enable: bool, volts_V: float) -> None:
        """A valid PWM_CMD answering sample ``k`` applied; ``volts_V`` the PWM stage's output."""
        channel = self._applied
        if channel.has_sinks():
            t = time.time_ns()
            channel.log(encode_applied(k, duty, enable, volts_V), log_time=t)

    def frame(self, sent: bool, frame_id: int, data: bytes) -> None:
        """A frame the rig sent (``sent``: ``rx`` on the host's side) or received (``tx``)."""
        channel = self._frames
        if channel.has_sinks():
            t = time.time_ns()
            channel.log(self._encode_frame((FRAME, t, frame_id, data, "rx" if sent else "tx")),
                        log_time=t)

    def event(self, level: str, kind: str, message: str) -> None:
        """A firmware event (level ``info``, ``warning`` or ``error``), on ``/events`` and its
        ``foxglove.Log`` twin."""
        t = time.time_ns()
        if self._events.has_sinks():
            self._events.log(self._encode_event((EVENT, t, level, kind, message)), log_time=t)
        if self._log.has_sinks():
            self._log.log(encode_log(t, level, kind, message), log_time=t)


#: foxglove-sdk's lines for a client whose connection ended without a close (Foxglove quit, the
#: network dropped): "Error receiving from client ADDR: IO error: REASON (os error N)", and
#: "Error sending message to client ..." when it was being sent to.
_CLIENT_GONE = re.compile(r"Error (?:receiving from|sending message to|sending to) client "
                          r"(\S+): (?:IO error: )?(.*?)(?: \(os error \d+\))?$")


class _SdkLines(logging.Handler):
    """foxglove-sdk's log (Python logging, loggers ``foxglove.*``), warnings and errors as one
    line each on stderr in the command's words; a client that went away says so plainly."""

    def __init__(self, who: str) -> None:
        super().__init__(logging.WARNING)
        self.who = who

    def emit(self, record: logging.LogRecord) -> None:
        text = " ".join(record.getMessage().split())
        gone = _CLIENT_GONE.match(text)
        if gone:
            text = f"client {gone.group(1)} went away ({gone.group(2)})"
        sys.stderr.write(f"{self.who}: live view: {text}\n")
        sys.stderr.flush()


def sdk_log_in_one_line(who: str) -> None:
    """foxglove-sdk's log lines on stderr as ``WHO: live view: ...`` (without this Python
    printed them bare: "Error receiving from client 127.0.0.1:48432: IO error: Connection
    reset by peer (os error 104)" when a client reset its connection). Once per process."""
    logger = logging.getLogger("foxglove")
    if not any(isinstance(h, _SdkLines) for h in logger.handlers):
        logger.addHandler(_SdkLines(who))
        logger.propagate = False


def start(address: Any) -> LiveView:
    """A :class:`LiveView` on ``address`` ((host, port)); one line (:class:`InputError`) when
    it cannot listen there."""
    host, port = address
    return _listen(lambda: LiveView(host, port), host, port)


def start_rig(address: tuple[str, int], cfg: Config) -> RigView:
    """A :class:`RigView` of the rig configured by ``cfg`` on ``address`` ((host, port)); one
    line (:class:`InputError`) when it cannot listen there."""
    host, port = address
    return _listen(lambda: RigView(host, port, cfg, who="sma-hil emulate"), host, port)


def _listen(make: Callable[[], _View], host: str, port: int) -> _View:
    """``make()``, its failure to listen (or to import foxglove-sdk) as one line."""
    try:
        return make()
    except ImportError as exc:
        raise InputError(f"live view: foxglove-sdk does not import ({exc}): pip install "
                         "foxglove-sdk") from None
    except (OSError, RuntimeError) as exc:
        raise InputError(f"live view: cannot listen on {host}:{port}: {exc}") from None
