"""What a run counts as it goes: plain ints, cheap to update on the cycle."""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class CycleStats:
    """Counts the loop, its protocol session and its truth tap keep."""

    cycles: int = 0
    deadline_misses: int = 0
    #: the misses whose larger part was the rig's frame coming late (the others: host misses)
    late_arrivals: int = 0
    frames_rx: int = 0
    frames_tx: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    missing_samples: int = 0
    gated: int = 0
    catch_ups: int = 0
    truth: int = 0


@dataclass
class Status:
    """The latest figures, for a live status line (written by the cycle, read elsewhere)."""

    t_s: float = 0.0
    theta_rad: float = math.nan
    volts: float = 0.0
    temp_C: float = math.nan
    misses: int = 0
    late_arrivals: int = 0
    cycles: int = 0
