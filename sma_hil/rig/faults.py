"""Fault injection for the emulated rig: seeded, specified as ``key=value,...``.

Frame faults act on the ENCODER frames the rig sends, each sample independently at its rate:

- ``drop=R``: the frame is not sent;
- ``delay=R`` (with ``delay_periods=N``, default 2): sent N sample periods late;
- ``duplicate=R``: sent twice;
- ``reorder=R``: held back and sent after the next frame;
- ``corrupt=R``: one random payload bit flipped (the checksum no longer matches);
- ``replay=R`` (with ``replay_age=N``, default 5): the frame of N samples ago is sent again
  (a replayed, stale counter) after the current one.

Signal faults act on the rig itself:

- ``spike=R`` (with ``spike_counts=N``, default 50): the encoder reads N counts off for one sample;
- ``stuck_at_s=T`` (with ``stuck_for_s=D``, default 1): the encoder reading freezes for D seconds;
- ``slip_at_s=T`` (with ``slip_counts=N``, default 50): the encoder slips by N counts at T seconds
  (a loose coupling) and reads that far off from then on;
- ``sag_at_s=T`` (with ``sag_for_s=D``, default 1, ``sag_V=V``, default 8): the supply sags to V;
- ``cmd_drop=R``: a received PWM_CMD is lost before the firmware sees it;
- ``stop_after=N``: the rig stops dead after N samples (no frame of any kind after that).

``seed=S`` seeds the random choices (default: the configuration's emulator.seed).
"""

from __future__ import annotations

import random
from dataclasses import dataclass, fields
from typing import Any

from ..errors import InputError

_RATES = ("drop", "delay", "duplicate", "reorder", "corrupt", "replay", "spike", "cmd_drop")


class FaultError(InputError):
    """A fault specification that cannot be used; one line."""


@dataclass(frozen=True)
class FaultSpec:
    """What to inject; rates are probabilities per sample in [0, 1]."""

    drop: float = 0.0
    delay: float = 0.0
    delay_periods: int = 2
    duplicate: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0
    replay: float = 0.0
    replay_age: int = 5
    spike: float = 0.0
    spike_counts: int = 50
    stuck_at_s: float = -1.0
    stuck_for_s: float = 1.0
    slip_at_s: float = -1.0
    slip_counts: int = 50
    sag_at_s: float = -1.0
    sag_for_s: float = 1.0
    sag_V: float = 8.0
    cmd_drop: float = 0.0
    stop_after: int = -1
    seed: int | None = None

    @property
    def active(self) -> bool:
        """True when anything at all is injected."""
        return self != FaultSpec(seed=self.seed)


def parse(spec: str, default_seed: int = 0) -> FaultSpec:
    """Parse ``key=value,...`` (empty: no faults)."""
    kinds = {f.name: f.type for f in fields(FaultSpec)}
    values: dict[str, Any] = {}       # each an int or a float, as its field's type says
    for item in filter(None, (part.strip() for part in spec.split(","))):
        key, eq, text = item.partition("=")
        key = key.strip()
        if not eq:
            raise FaultError(f"faults: expected key=value, got {item!r}")
        if key not in kinds:
            raise FaultError(f"faults: unknown fault {key!r} (known: {', '.join(kinds)})")
        try:
            value: float | int = (int(text) if kinds[key] in ("int", "int | None")
                                  else float(text))
        except ValueError:
            raise FaultError(f"faults: {key} must be a number (got {text.strip()!r})") from None
        if key in _RATES and not 0.0 <= value <= 1.0:
            raise FaultError(f"faults: {key} is a rate in [0, 1] (got {text.strip()})")
        if key in ("delay_periods", "replay_age", "stuck_for_s", "sag_for_s") and value < 1e-12:
            raise FaultError(f"faults: {key} must be > 0 (got {text.strip()})")
        if key == "sag_V" and value < 0:
            raise FaultError(f"faults: sag_V must be >= 0 (got {text.strip()})")
        values[key] = value
    values.setdefault("seed", default_seed)
    return FaultSpec(**values)


class FrameFaults:
    """Applies the frame faults to the stream of outgoing ENCODER payloads.

    :meth:`outgoing` takes sample k's payload and returns the payloads to put on the bus now,
    in order; :attr:`counts` counts each injected fault (only the methods here write it).
    """

    def __init__(self, spec: FaultSpec) -> None:
        self.spec = spec
        self.rng = random.Random(spec.seed)
        self.counts = dict.fromkeys(("drop", "delay", "duplicate", "reorder", "corrupt",
                                     "replay", "spike", "stuck", "slip", "sag", "cmd_drop"),
                                    0)
        self._delayed: list[tuple[int, bytes]] = []
        self._held: bytes | None = None
        self._history: list[bytes] = []

    def injected(self) -> dict[str, int]:
        """The faults injected so far, by kind, without the kinds never injected."""
        return {kind: n for kind, n in self.counts.items() if n}

    def outgoing(self, k: int, payload: bytes) -> list[bytes]:
        """Payloads to send at sample k, given sample k's own payload."""
        s, rng, out = self.spec, self.rng, []
        if self._delayed:
            due = [p for when, p in self._delayed if when <= k]
            if due:
                self._delayed = [(w, p) for w, p in self._delayed if w > k]
                out.extend(due)
        if s.replay:
            self._history.append(payload)
            del self._history[:-s.replay_age - 1]
        if s.corrupt and rng.random() < s.corrupt:
            self.counts["corrupt"] += 1
            bit = rng.randrange(len(payload) * 8)
            flipped = bytearray(payload)
            flipped[bit // 8] ^= 1 << (bit % 8)
            payload = bytes(flipped)
        if s.drop and rng.random() < s.drop:
            self.counts["drop"] += 1
        elif s.delay and rng.random() < s.delay:
            self.counts["delay"] += 1
            self._delayed.append((k + s.delay_periods, payload))
        elif s.reorder and self._held is None and rng.random() < s.reorder:
            self.counts["reorder"] += 1
            self._held = payload
            return out
        else:
            out.append(payload)
            if s.duplicate and rng.random() < s.duplicate:
                self.counts["duplicate"] += 1
                out.append(payload)
        if self._held is not None:
            out.append(self._held)
            self._held = None
        if s.replay and len(self._history) > s.replay_age and rng.random() < s.replay:
            self.counts["replay"] += 1
            out.append(self._history[0])
        return out

    def spike_counts(self) -> int:
        """Encoder offset in counts for this sample (0 unless a spike is injected)."""
        if self.spec.spike and self.rng.random() < self.spec.spike:
            self.counts["spike"] += 1
            return self.spec.spike_counts
        return 0

    def slip(self, t_s: float) -> int:
        """The encoder's slip in counts at rig time t_s (0 before the slip); counted once."""
        s = self.spec
        if s.slip_at_s < 0 or t_s < s.slip_at_s:
            return 0
        self.counts["slip"] = 1
        return s.slip_counts

    def drop_command(self) -> bool:
        """True when a received PWM_CMD is to be lost."""
        if self.spec.cmd_drop and self.rng.random() < self.spec.cmd_drop:
            self.counts["cmd_drop"] += 1
            return True
        return False

    def stuck(self, t_s: float) -> bool:
        """True while the encoder is stuck at rig time t_s (s)."""
        s = self.spec
        return s.stuck_at_s >= 0 and s.stuck_at_s <= t_s < s.stuck_at_s + s.stuck_for_s

    def sagging(self, t_s: float) -> bool:
        """True while the supply sags at rig time t_s (s)."""
        s = self.spec
        return s.sag_at_s >= 0 and s.sag_at_s <= t_s < s.sag_at_s + s.sag_for_s

    def encoder_stuck(self, t_s: float, t_prev_s: float) -> bool:
        """True while the encoder is stuck at the sample taken at rig time t_s (s), whose
        previous sample was taken at t_prev_s; the window is counted once, at its first sample.

        ``t_prev_s`` is the previous sample's own time, (k - 1) * dt, not t_s - dt: that can
        round below a window's start where (k - 1) * dt does not, counting the window twice.
        """
        if not self.stuck(t_s):
            return False
        if not self.stuck(t_prev_s):
            self.counts["stuck"] += 1
        return True

    def count_sag(self, t_s: float, t_prev_s: float) -> None:
        """Count a supply sag window once, at its first sample (taken at rig time t_s, s; the
        previous sample at t_prev_s, as in :meth:`encoder_stuck`)."""
        if self.sagging(t_s) and not self.sagging(t_prev_s):
            self.counts["sag"] += 1

    def supply_V(self, t_s: float, nominal_V: float) -> float:
        """The supply voltage at rig time t_s."""
        return self.spec.sag_V if self.sagging(t_s) else nominal_V


class NoFaults(FrameFaults):
    """:class:`FrameFaults` of a spec that injects nothing (the rig of every run without
    ``--faults``): each answer at once, without looking at the spec (a lockstep sample asked
    nine times, about 2 us)."""

    def outgoing(self, k: int, payload: bytes) -> list[bytes]:
        return [payload]

    def spike_counts(self) -> int:
        return 0

    def slip(self, t_s: float) -> int:
        return 0

    def drop_command(self) -> bool:
        return False

    def encoder_stuck(self, t_s: float, t_prev_s: float) -> bool:
        return False

    def count_sag(self, t_s: float, t_prev_s: float) -> None:
        return None

    def supply_V(self, t_s: float, nominal_V: float) -> float:
        return nominal_V


def frame_faults(spec: FaultSpec) -> FrameFaults:
    """The faults of ``spec``: a :class:`NoFaults` when it injects nothing."""
    return FrameFaults(spec) if spec.active else NoFaults(spec)
