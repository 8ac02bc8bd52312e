"""What the host must make of a faulty ENCODER stream, worked out from PROTOCOL.md alone.

The emulator's frame faults are seeded and drawn once per sample in sample order, so the
frames a run puts on the bus are known in advance: :func:`expected` replays the same fault
stream (:class:`sma_hil.rig.faults.FrameFaults`, with 8-byte tokens standing for the payloads)
and applies the receiver rules of PROTOCOL.md to it, independently of ``sma_hil.runtime.loop``:

1. a mangled frame fails the crc (CRC-8 catches every single-bit error): ``bad_crc``;
2. before the first frame is taken, a frame outside the new sequence's first 100 ms:
   ``before_start``;
3. the rolling counter (the emulator's counter of sample k is (k + 1) mod 16) against the last
   accepted one: delta 0 ``counter_repeated``, 8..15 ``counter_stale``, else accepted;
4. a sample index not above the last one taken: ``stale_seq``.

A rejected frame leaves every reference where it was. Each taken frame after a gap counts the
samples in between as missing (one ``sample_missing`` event per gap); the run ends with the
first frame taken at or beyond the last sample.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from sma_hil.rig.faults import FrameFaults, parse

#: PROTOCOL.md: the host takes as its first frame one from the first 100 ms of the sequence.
START_WINDOW_S = 0.1


def _token(k: int) -> bytes:
    """An 8-byte stand-in for sample k's payload; no single bit flip turns one into another."""
    return k.to_bytes(4, "little") + ((k * 2654435761) & 0xFFFFFFFF).to_bytes(4, "little")


@dataclass
class Reception:
    """The host's view of a faulty stream."""

    taken: list[int] = field(default_factory=list)
    rejected: Counter = field(default_factory=Counter)
    missing: int = 0
    gaps: int = 0
    injected: Counter = field(default_factory=Counter)
    last_sample: int = 0


def expected(spec: str, end_seq: int, rate_Hz: float = 1000.0) -> Reception:
    """The reception of a run of ``end_seq`` samples with frame faults ``spec`` (with its seed)."""
    faults = FrameFaults(parse(spec))
    owner: dict[bytes, int] = {}
    out = Reception()
    counter_ref: int | None = None
    last = -1
    window = START_WINDOW_S * rate_Hz
    k = 0
    while last < end_seq:
        token = _token(k)
        owner[token] = k
        for payload in faults.outgoing(k, token):
            j = owner.get(payload)
            if j is None:
                out.rejected["bad_crc"] += 1
                continue
            if last < 0 and j > window:
                out.rejected["before_start"] += 1
                continue
            counter = (j + 1) & 0xF
            if counter_ref is not None:
                delta = (counter - counter_ref) % 16
                if delta == 0:
                    out.rejected["counter_repeated"] += 1
                    continue
                if delta >= 8:
                    out.rejected["counter_stale"] += 1
                    continue
            if j <= last:
                out.rejected["stale_seq"] += 1
                continue
            counter_ref = counter
            if j - last > 1:
                out.missing += j - last - 1
                out.gaps += 1
            out.taken.append(j)
            last = j
            if last >= end_seq:
                break
        out.last_sample = k
        k += 1
    out.injected = Counter({kind: n for kind, n in faults.counts.items() if n})
    return out
