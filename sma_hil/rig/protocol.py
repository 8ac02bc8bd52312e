"""The rig's wire protocol: a fast codec built at load time from firmware_proto/sma_rig.dbc.

The DBC is the single source of truth (firmware_proto/PROTOCOL.md describes it): every frame
id, bit position, length, signedness, scale, offset and range used here is read from it, as
is each message's AUTOSAR E2E data id (the ``E2E_DataID`` message attribute) and which
signals wrap instead of saturating (the ``Wraps`` signal attribute). cantools parses the file;
encoding and decoding on the 1 kHz cycle use plain integer bit fields (``int.from_bytes`` /
``int.to_bytes``) and a 256-entry CRC table, not cantools' own codec: each message's encode and
decode are written out for its own fields when the DBC is loaded (:func:`_codec_source`, like
``collections.namedtuple``), a line a signal, with no loop over a table of fields on the cycle.

Checksum: CRC-8 SAE J1850 (polynomial 0x1D, initial value 0xFF, final xor 0xFF, no
reflection) as in AUTOSAR E2E profile 1 (data id mode "both"): over the data id's low byte,
its high byte, then every payload byte except the crc byte, in order. Counter: 4 bits, +1 mod
16 per frame of a message, classified by :class:`CounterTracker`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any, NamedTuple, cast

import cantools

from ..errors import InputError

DBC_NAME = "sma_rig.dbc"
DATA_ID_ATTRIBUTE = "E2E_DataID"
WRAPS_ATTRIBUTE = "Wraps"
CRC_SIGNAL = "crc"
COUNTER_SIGNAL = "counter"

CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOR_OUT = 0xFF

#: In lockstep the plant is frozen while either side waits, so timeouts guard liveness only:
#: the firmware's watchdog and the host's encoder timeout both take this long (PROTOCOL.md).
LOCKSTEP_TIMEOUT_S = 1.0

CHECK_OK = "ok"
CHECK_BAD_LENGTH = "bad_length"
CHECK_UNKNOWN_ID = "unknown_id"
CHECK_BAD_CRC = "bad_crc"

COUNTER_FIRST = "first"
COUNTER_IN_ORDER = "in_order"
COUNTER_REPEATED = "repeated"
COUNTER_SKIPPED = "skipped"
COUNTER_STALE = "stale"
COUNTER_ACCEPTED = frozenset({COUNTER_FIRST, COUNTER_IN_ORDER, COUNTER_SKIPPED})


class ProtocolError(InputError):
    """The DBC is missing, unreadable, or breaks a rule the codec relies on (one line)."""


def _crc8_table(poly: int) -> tuple[int, ...]:
    """The 256-entry table of a non-reflected CRC-8 with generator ``poly``."""
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


CRC8_TABLE = _crc8_table(CRC8_POLY)


def crc8_update(crc: int, data: bytes) -> int:
    """Run the CRC-8 SAE J1850 register ``crc`` over ``data`` (no initial or final xor)."""
    table = CRC8_TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc


def crc8_sae_j1850(data: bytes) -> int:
    """CRC-8 SAE J1850 of ``data`` (init 0xFF, final xor 0xFF; check value of b"123456789" 0x4B)."""
    return crc8_update(CRC8_INIT, data) ^ CRC8_XOR_OUT


def e2e_crc(data_id: int, data: bytes) -> int:
    """The E2E profile 1 crc of ``data`` (the payload without its crc byte) for ``data_id``."""
    return crc8_sae_j1850(bytes((data_id & 0xFF, data_id >> 8)) + bytes(data))


def proto_dir() -> Path:
    """The firmware_proto directory: the checkout's (beside sma_hil/), else the installed one."""
    package = Path(__file__).resolve().parents[1]
    checkout = package.parent / "firmware_proto"
    if (checkout / DBC_NAME).is_file():
        return checkout
    return package / "firmware_proto"


class Decoded(NamedTuple):
    """A received frame that passed every check, decoded: ``values`` holds the physical value
    of every signal (counter and crc included: int for integer signals, float for scaled
    ones); ``counter`` is None for a message without one."""

    message: str
    values: dict[str, float | int]
    counter: int | None

    @property
    def check(self) -> str:
        """:data:`CHECK_OK`."""
        return CHECK_OK


class Rejected(NamedTuple):
    """A received frame that failed a check: ``check`` is one of the other CHECK_* constants;
    ``message`` is the DBC's name for its id, None for an unknown id."""

    check: str
    message: str | None


class _Field(NamedTuple):
    """One signal's bit field in the little-endian integer of the payload."""

    name: str
    start: int
    mask: int
    sign: int          # the sign bit's value for signed fields, else 0
    scale: float
    offset: float
    lo: float          # the physical range encode clamps to (of the raw value for integers)
    hi: float
    wraps: bool
    is_int: bool


def _field(message: cantools.database.Message, signal: cantools.database.Signal) -> _Field:
    where = f"{message.name}.{signal.name}"
    if signal.byte_order != "little_endian":
        raise ProtocolError(f"protocol: {where} is big-endian; the codec takes Intel signals only")
    if signal.multiplexer_ids or signal.is_multiplexer:
        raise ProtocolError(f"protocol: {where} is multiplexed; the codec does not handle that")
    if signal.conversion.is_float:
        raise ProtocolError(f"protocol: {where} is an IEEE float signal; use a scaled integer")
    n = signal.length
    sign = 1 << (n - 1) if signal.is_signed else 0
    raw_lo, raw_hi = (-sign, sign - 1) if sign else (0, (1 << n) - 1)
    scale, offset = signal.scale, signal.offset
    is_int = scale == 1 and offset == 0
    attrs = signal.dbc.attributes if signal.dbc is not None else {}
    wraps = WRAPS_ATTRIBUTE in attrs and bool(attrs[WRAPS_ATTRIBUTE].value)
    lo: float
    hi: float
    if is_int:
        lo, hi = raw_lo, raw_hi
        if signal.minimum is not None:
            lo = max(lo, int(signal.minimum))
        if signal.maximum is not None:
            hi = min(hi, int(signal.maximum))
    else:
        ends = sorted((raw_lo * scale + offset, raw_hi * scale + offset))
        lo = ends[0] if signal.minimum is None else max(ends[0], float(signal.minimum))
        hi = ends[1] if signal.maximum is None else min(ends[1], float(signal.maximum))
        if not raw_lo <= round((lo - offset) / scale) <= round((hi - offset) / scale) <= raw_hi:
            raise ProtocolError(f"protocol: {where} has a range [{lo}, {hi}] its bits cannot hold")
    return _Field(signal.name, signal.start, (1 << n) - 1, sign, float(scale), float(offset),
                  lo, hi, wraps, is_int)


def _codec_source(name: str, length: int, payload: list[_Field], every: Iterable[_Field],
                  crc: _Field, counter: _Field | None, seed: int) -> str:
    """The source of one message's ``encode(values, counter=0)`` and ``decode(data)``: the
    generic bit-field arithmetic written out for its fields (the constants are the DBC's, as
    exact literals: ``repr`` of a float reads back the same float)."""
    crc_pos = crc.start // 8
    crc_bytes = [i for i in range(length) if i != crc_pos]

    def crc_lines(src: str) -> list[str]:
        lines, register = [], str(seed)
        for i in crc_bytes:
            lines.append(f"    c = T[{register} ^ {src}[{i}]]")
            register = "c"
        return lines if lines else [f"    c = {seed}"]

    enc = ["def encode(values, counter=0):", "    v = 0"]
    for f in payload:
        enc.append(f"    x = values[{f.name!r}]")
        if not f.wraps:
            enc += [f"    if x < {f.lo!r}:", f"        x = {f.lo!r}", f"    elif x > {f.hi!r}:",
                    f"        x = {f.hi!r}"]
        raw = "round(x)" if f.is_int else f"round((x - {f.offset!r}) / {f.scale!r})"
        enc.append(f"    v |= ({raw} & {f.mask}) << {f.start}")
    if counter is not None:
        enc.append(f"    v |= (counter & {counter.mask}) << {counter.start}")
    enc.append(f"    data = v.to_bytes({length}, 'little')")
    enc += crc_lines("data")
    enc.append(f"    return (v | ((c ^ {CRC8_XOR_OUT}) << {crc.start})).to_bytes({length}, "
               "'little')")

    def value(f: _Field) -> str:
        raw = f"((v >> {f.start}) & {f.mask})" if f.start else f"(v & {f.mask})"
        if f.sign:
            raw = f"(({raw} ^ {f.sign}) - {f.sign})"
        return raw if f.is_int else f"{raw} * {f.scale!r} + {f.offset!r}"

    fields = [f for f in every if f.is_int] + [f for f in every if not f.is_int]
    values = ", ".join(f"{f.name!r}: {value(f)}" for f in fields)
    dec = ["def decode(data):", f"    if len(data) != {length}:",
           f"        return Rejected(CHECK_BAD_LENGTH, {name!r})", *crc_lines("data"),
           f"    if c ^ {CRC8_XOR_OUT} != data[{crc_pos}]:",
           f"        return Rejected(CHECK_BAD_CRC, {name!r})",
           "    v = int.from_bytes(data, 'little')",
           f"    return new(Decoded, ({name!r}, {{{values}}}, "
           f"{value(counter) if counter is not None else 'None'}))"]
    return "\n".join(enc + ["", ""] + dec) + "\n"


class MessageCodec:
    """Encoder and checker of one DBC message.

    ``signals`` are the payload signals a caller provides to :attr:`encode` (DBC order, the
    counter and crc excluded); ``counter_modulus`` is 2**bits of the counter (None without one).

    ``encode(values, counter=0) -> bytes``: the payload for ``values`` (physical units, every
    name in ``signals``). Values are clamped to the signal's range and rounded to its
    resolution; signals with the DBC attribute Wraps=1 (timestamps, sequence numbers, counts)
    wrap modulo 2**bits instead. ``counter`` is taken modulo the counter's range (ignored
    without a counter signal); the crc is computed and filled in. Raises KeyError for a
    missing signal and ValueError for a NaN.

    ``decode(data) -> Decoded | Rejected``: check ``data`` (length, crc) and decode it; never
    raises for bytes-like ``data``.

    Both are written for this message's fields when the DBC is loaded (:attr:`source`).
    """

    __slots__ = ("name", "frame_id", "length", "signals", "data_id", "counter_modulus",
                 "resolution", "ranges", "source", "encode", "decode", "_bits", "_choices")
    encode: Callable[..., bytes]
    decode: Callable[[bytes], Decoded | Rejected]

    def __init__(self, message: cantools.database.Message):
        attrs = message.dbc.attributes if message.dbc is not None else {}
        if DATA_ID_ATTRIBUTE not in attrs:
            raise ProtocolError(f"protocol: {message.name} has no {DATA_ID_ATTRIBUTE} attribute")
        self.name: str = message.name
        self.frame_id: int = message.frame_id
        self.length: int = message.length
        self.data_id: int = int(attrs[DATA_ID_ATTRIBUTE].value)
        fields = {s.name: _field(message, s) for s in message.signals}
        crc = fields.get(CRC_SIGNAL)
        if crc is None or crc.mask != 0xFF or crc.start % 8 or crc.sign:
            raise ProtocolError(f"protocol: {message.name} needs an unsigned byte-aligned 8-bit "
                                f"'{CRC_SIGNAL}' signal")
        counter = fields.get(COUNTER_SIGNAL)
        if counter is not None and (counter.sign or not counter.is_int
                                    or counter.start % 8 + counter.mask.bit_length() > 8):
            raise ProtocolError(f"protocol: {message.name}.{COUNTER_SIGNAL} must be an unsigned "
                                "integer within one byte")
        payload = [f for f in fields.values() if f.name not in (CRC_SIGNAL, COUNTER_SIGNAL)]
        self.signals: tuple[str, ...] = tuple(f.name for f in payload)
        every = fields.values()
        self.resolution: dict[str, float] = {f.name: f.scale for f in every}
        self.ranges: dict[str, tuple[float, float]] = {f.name: (f.lo, f.hi) for f in every}
        self._bits = {f.name: f.mask.bit_length() for f in every}
        self._choices = {s.name: {str(label): int(value) for value, label in s.choices.items()}
                         for s in message.signals if s.choices}
        seed = crc8_update(CRC8_INIT, bytes((self.data_id & 0xFF, self.data_id >> 8)))
        #: The source of :attr:`encode` and :attr:`decode`.
        self.source = _codec_source(self.name, self.length, payload, every, crc, counter, seed)
        # new: tuple.__new__, a Decoded built without its Python __new__ (the hot path)
        namespace: dict[str, Any] = {"T": CRC8_TABLE, "Decoded": Decoded, "Rejected": Rejected,
                                     "new": tuple.__new__,
                                     "CHECK_BAD_LENGTH": CHECK_BAD_LENGTH,
                                     "CHECK_BAD_CRC": CHECK_BAD_CRC}
        exec(compile(self.source, f"<codec {self.name}>", "exec"), namespace)  # noqa: S102
        self.encode = namespace["encode"]
        self.decode = namespace["decode"]
        self.counter_modulus: int | None = None if counter is None else counter.mask + 1

    def bit_length(self, signal: str) -> int:
        """The number of bits of ``signal`` (e.g. the wrap of a timestamp is 2**bits)."""
        return self._bits[signal]

    def choice(self, signal: str, name: str) -> int:
        """The raw value of the named entry of ``signal``'s value table (the DBC's VAL_)."""
        try:
            return self._choices[signal][name]
        except KeyError:
            raise KeyError(f"{self.name}.{signal} has no value named {name!r}") from None

    def label(self, signal: str, value: int) -> str:
        """The name of a raw value of ``signal``'s value table (the number when it has none)."""
        for name, raw in self._choices.get(signal, {}).items():
            if raw == value:
                return name
        return str(value)

    def counter_range(self) -> int:
        """2**bits of the counter, what a sender's counter wraps at (ValueError without one)."""
        if self.counter_modulus is None:
            raise ValueError(f"{self.name} has no {COUNTER_SIGNAL} signal")
        return self.counter_modulus

    def counter_tracker(self) -> CounterTracker:
        """A fresh tracker for a stream of this message (its counter must exist)."""
        return CounterTracker(self.counter_range())

class Codec:
    """Every message of the DBC: ``codec["ENCODER"]``, ``codec.by_id(0x11)``, ``codec.decode``."""

    def __init__(self, db: cantools.database.Database):
        extended = ", ".join(m.name for m in db.messages if m.is_extended_frame)
        if extended:
            raise ProtocolError(f"protocol: the protocol uses standard ids only ({extended})")
        self.db = db
        self._by_name = {m.name: MessageCodec(m) for m in db.messages}
        self._by_id = {m.frame_id: m for m in self._by_name.values()}

    def __getitem__(self, name: str) -> MessageCodec:
        return self._by_name[name]

    def __iter__(self) -> Iterator[MessageCodec]:
        """Every message codec, in DBC order."""
        return iter(self._by_name.values())

    def by_id(self, frame_id: int) -> MessageCodec | None:
        """The codec of standard id ``frame_id``, None when the DBC has no such message."""
        return self._by_id.get(frame_id)

    def sent_by(self, *nodes: str) -> tuple[int, ...]:
        """The frame ids of the messages any of ``nodes`` sends (the DBC's BO_ senders): what a
        receiver's acceptance filter lets through."""
        wanted = set(nodes)
        return tuple(m.frame_id for m in self.db.messages if wanted & set(m.senders))

    def decode(self, frame_id: int, data: bytes,
               is_extended_id: bool = False) -> Decoded | Rejected:
        """Check and decode any frame; an id the DBC lacks (or any extended id) is unknown."""
        m = None if is_extended_id else self._by_id.get(frame_id)
        if m is None:
            return Rejected(CHECK_UNKNOWN_ID, None)
        return m.decode(data)


def load(path: str | Path | None = None) -> Codec:
    """Load the DBC (default: proto_dir()/sma_rig.dbc) and build the codec.

    Raises ProtocolError (an InputError: one line, exit code 2 at the CLI) for a missing or
    malformed file or one that breaks the codec's rules.
    """
    p = Path(path) if path is not None else proto_dir() / DBC_NAME
    try:
        db = cantools.database.load_file(str(p), database_format="dbc")
    except FileNotFoundError:
        raise ProtocolError(f"protocol: no such DBC file: {p}") from None
    except Exception as exc:  # cantools raises parse errors of several types
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ProtocolError(f"protocol: cannot read DBC {p}: {first}") from None
    if not isinstance(db, cantools.database.can.Database):     # a DBC is a CAN database
        raise ProtocolError(f"protocol: {p} is not a CAN database")
    return Codec(db)


def decode_logged(frames: Iterable[Mapping[str, Any]], message: str, direction: str = "tx",
                  db: cantools.database.Database | None = None) -> list[dict[str, Any]]:
    """Every ``message`` frame of ``direction`` (``tx`` sent by the host, ``rx`` received)
    among ``frames``, a log's /can/frames records (docs/LOG.md: ``id``, ``data_hex``,
    ``dir``), in their order, decoded by cantools from the DBC ``db`` (default: the one
    :func:`load` reads): signal name to physical value (in the DBC's units), choices by name.

    cantools' own decoder, not this module's codec: what the host put on the wire is read
    independently of the code that encoded it, and no crc or counter is checked. Raises
    KeyError for a message the DBC lacks, cantools' DecodeError for a frame too short.
    """
    m = (load().db if db is None else db).get_message_by_name(message)
    frame_id = m.frame_id
    return [cast(dict[str, Any], m.decode(bytes.fromhex(f["data_hex"]))) for f in frames
            if f["dir"] == direction and f["id"] == frame_id]


class CounterTracker:
    """Classifies the rolling counters of one message stream (see PROTOCOL.md).

    With delta = (counter - last accepted) mod modulus: 1 in order, 0 repeated (rejected),
    2 .. modulus/2 - 1 skipped (accepted; delta - 1 frames counted in ``lost``), the rest
    stale (rejected). The first frame after construction or :meth:`reset` is accepted.
    """

    __slots__ = ("modulus", "last", "lost")

    def __init__(self, modulus: int = 16):
        self.modulus = modulus
        self.last: int | None = None
        self.lost = 0

    def reset(self) -> None:
        """Forget the reference (power-up, RIG_CONTROL start); ``lost`` is kept."""
        self.last = None

    def classify(self, counter: int) -> str:
        """Classify ``counter``; an accepted one becomes the new reference."""
        last = self.last
        if last is None:
            self.last = counter
            return COUNTER_FIRST
        delta = (counter - last) % self.modulus
        if delta == 1:
            self.last = counter
            return COUNTER_IN_ORDER
        if delta == 0:
            return COUNTER_REPEATED
        if delta < self.modulus >> 1:
            self.last = counter
            self.lost += delta - 1
            return COUNTER_SKIPPED
        return COUNTER_STALE


def seq_is_stale(answers_seq: int, last_applied: int | None, bits: int) -> bool:
    """Whether a command answering ``answers_seq`` is older than the last applied one.

    Both are the low ``bits`` bits of sample indices; a difference of half the range or more
    backwards is stale. The same sample again is not stale (the counter catches repeats).
    """
    if last_applied is None:
        return False
    half = 1 << (bits - 1)
    return (answers_seq - last_applied) % (half << 1) >= half


class Unwrapper:
    """Unwraps a counter that wraps at 2**bits (e.g. rig_time_us) into an unbounded integer.

    Each value is placed within half a wrap of the latest one; the latest (largest) value
    is kept as the reference, so in-order input gives a monotonically increasing result and
    a late frame gets its true earlier value without moving the reference. The first value
    is taken as it is (in [0, 2**bits)).
    """

    __slots__ = ("modulus", "_half", "latest")

    def __init__(self, bits: int):
        self.modulus = 1 << bits
        self._half = 1 << (bits - 1)
        self.latest: int | None = None

    def reset(self) -> None:
        """Forget the reference (the rig clock restarted at 0)."""
        self.latest = None

    def unwrap(self, raw: int) -> int:
        """The unwrapped value of ``raw`` (0 <= raw < 2**bits)."""
        latest = self.latest
        if latest is None:
            self.latest = raw
            return raw
        delta = (raw - latest) % self.modulus
        if delta >= self._half:
            return latest + delta - self.modulus
        latest += delta
        self.latest = latest
        return latest


def period_us(rate_Hz: float) -> int:
    """The sample period a rig at ``rate_Hz`` reports in RIG_STATUS ``sample_period_us``:
    1e6 / rate_Hz rounded to the microsecond."""
    return round(1e6 / rate_Hz)


def sample_index(rig_time_us: int, period_us: float) -> int:
    """The sample index of an unwrapped rig timestamp: round(rig_time_us / period_us)."""
    return round(rig_time_us / period_us)
