"""The review's figures of a log (docs/LOG.md, "The review summary"), from one accumulator.

:class:`Figures` takes a log's messages as columns, topic by topic, in one go or batch by
batch, and gives the summary at the end (:meth:`Figures.summary`). Two producers feed it:
:func:`sma_hil.log.review.summarize` with a whole file's columns at once, and the recorder's
writer process with what it has written, every 16384 messages and at the end
(:meth:`Figures.add_hand_offs`), so that a run's
summary is ready when its file is closed, without reading the file back. Both give the same
figures to the bit, however the messages were batched:

- sums (the RMS errors, the mean NIS, the tracking RMS) are exact (:class:`ExactSum`), so
  they do not depend on the order or grouping in which the values come;
- percentiles are numpy's (linear interpolation) over every finite latency, kept;
- pairs by ``seq`` (estimate with truth, reference with the encoder angle) are joined as the
  batches come (:class:`_Join`), keeping only the messages that can still find a partner.

A hand-off's values are taken as the file holds them: each number as the JSON text the
writer formats and the reader parses back (:func:`numbers`, :func:`field`, :func:`seqs`), so
nothing is counted that the file does not hold or holds differently.

Memory of the run-long accumulator: 8 bytes a cycle for the latencies (1 h at 1 kHz: 29 MB,
the price of exact percentiles), and at most ``pending`` messages per topic waiting for a
partner (:data:`PENDING` in the writer: 2.6 MB for the estimates of a rig without truth);
the rest is counters. (The writer also holds the hand-offs of its last 16384 messages until
it gives them to the figures, a few MB.)
"""

from __future__ import annotations

import math
import tomllib
from array import array
from collections import Counter
from collections.abc import Callable, Sequence
from operator import index, itemgetter, truth
from statistics import NormalDist
from typing import Any

import numpy as np

from .schema import COMMAND, EKF, ENCODER, EVENT, FRAME, STATES, TIMING, TRUTH

REJECTED_KIND = "frame_rejected"
# two-sided 95 % interval of chi-square with 1 dof: the squares of the normal's 51.25 % and
# 98.75 % quantiles (no scipy import on the command line's path)
NIS_BAND_95 = (NormalDist().inv_cdf(0.5125) ** 2, NormalDist().inv_cdf(0.9875) ** 2)
DEFAULT_GATE = 25.0


def chi2_quantile(p: float, dof: int) -> float:
    """The ``p`` quantile of chi-square with ``dof`` degrees of freedom, without scipy (whose
    import would cost every run's summary a second): below 100 dof by bisection on the CDF
    (the regularised lower incomplete gamma by its series), from there by Wilson and
    Hilferty's cube-root normal approximation (relative error below 1e-3)."""
    z = NormalDist().inv_cdf(p)
    if dof >= 100:
        c = 2.0 / (9.0 * dof)
        return dof * (1.0 - c + z * math.sqrt(c)) ** 3
    lo, hi = 0.0, dof + 20.0 * math.sqrt(2.0 * dof) + 20.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if _chi2_cdf(mid, dof) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _chi2_cdf(x: float, dof: int) -> float:
    """P(chi-square(dof) <= x): P(a, y) = y^a e^-y / Gamma(a) sum_n y^n / (a (a+1)...(a+n)),
    a = dof / 2, y = x / 2."""
    a, y = 0.5 * dof, 0.5 * x
    if y <= 0.0:
        return 0.0
    term = total = 1.0 / a
    n = 0
    while term > total * 1e-16:
        n += 1
        term *= y / (a + n)
        total += term
    return min(1.0, total * math.exp(a * math.log(y) - y - math.lgamma(a)))
#: The writer's bound on the messages of one topic waiting for their partner.
PENDING = 1 << 16


def gate_of(config_toml: str) -> float:
    """The estimator's innovation gate in a run's configuration TOML (the default where it
    does not say): samples above it were gated out, not used."""
    try:
        return float(tomllib.loads(config_toml).get("estimator", {}).get("gate_chi2",
                                                                           DEFAULT_GATE))
    except (tomllib.TOMLDecodeError, AttributeError, TypeError, ValueError):
        return DEFAULT_GATE


# -- a hand-off's values as the file holds them ----------------------------------------------

_READ_AS_IS = frozenset({float, int, type(None), np.float64})


def _as_read(v: Any) -> float | None:
    """One number as the reader gets it back: the text "%s" formats (its ``str``), parsed."""
    return None if v is None else float(str(v))


def numbers(values: Sequence[Any]) -> np.ndarray:
    """A numeric hand-off field of several messages as the log reads it back, float64 with NaN
    for null: the writer formats each number with "%s" and writes null for None and for a
    non-finite value. Floats, ints and None convert straight; any other type (numpy's
    float32, say) through its text, as in the file."""
    if not _READ_AS_IS.issuperset(map(type, values)):
        values = [_as_read(v) for v in values]
    out = np.array(values, dtype=float)
    out[np.isinf(out)] = np.nan
    return out


def field(rows: Sequence[Sequence[Any]], k: int, plain: bool = False) -> np.ndarray:
    """Numeric field ``k`` of each row (hand-off tuples, snapshots) as the log reads it back
    (:func:`numbers`); ``plain``: every value is a float or an int, so none is looked at."""
    if not plain:
        return numbers(list(map(itemgetter(k), rows)))
    out = np.fromiter(map(itemgetter(k), rows), float, len(rows))
    out[np.isinf(out)] = np.nan
    return out


def seqs(rows: Sequence[Sequence[Any]], k: int = 2) -> np.ndarray:
    """The ``seq`` field ``k`` of each hand-off tuple as the log reads it back: the integer
    "%d" writes (its ``int``: a float is truncated), read as a JSON number (float64), then as
    int64."""
    out = np.fromiter(map(itemgetter(k), rows), float, len(rows))
    if not np.array_equal(out, np.trunc(out)):
        out = np.array([int(it[k]) for it in rows], dtype=float)
    return out.astype(np.int64)


# -- exact sums and joins ----------------------------------------------------------------------

_BINS = 2098            # np.frexp's exponents of finite doubles, -1073 ... 1024
_SLICE = 1 << 24        # values per bincount: its float64 bin sums stay exact integers
_LOW = (1 << 26) - 1


class ExactSum:
    """The exact sum of float64 values, rounded once when read: the same whatever the order
    and grouping of :meth:`add`. Each finite value is m 2^(e-53) with an integer m of at most
    53 bits (``np.frexp``); the m of one exponent are summed as integers, in two 26-bit
    halves so that float64 bin sums stay exact, and the bins are combined into one Python
    integer at the end. Non-finite values make the sum what floating point makes it (inf,
    or nan for nan or both infinities), whatever the order."""

    def __init__(self) -> None:
        self._high = np.zeros(_BINS, np.int64)
        self._low = np.zeros(_BINS, np.int64)
        self._special = 0.0

    def add(self, values: np.ndarray) -> None:
        values = np.asarray(values, dtype=float)
        finite = np.isfinite(values)
        if not finite.all():
            for v in values[~finite].tolist():
                self._special += v
            values = values[finite]
        for start in range(0, len(values), _SLICE):
            mantissa, exponent = np.frexp(values[start:start + _SLICE])
            m = np.ldexp(mantissa, 53).astype(np.int64)
            bins = exponent + 1073
            self._high += np.bincount(bins, weights=m >> 26, minlength=_BINS).astype(np.int64)
            self._low += np.bincount(bins, weights=m & _LOW, minlength=_BINS).astype(np.int64)

    def value(self) -> float:
        """The sum, correctly rounded to float64."""
        if self._special != 0.0:
            return self._special
        total = 0
        for b in np.flatnonzero(self._high | self._low).tolist():
            total += ((int(self._high[b]) << 26) + int(self._low[b])) << b
        try:
            return total / (1 << 1126)      # the bins' unit is 2^-1126; int division rounds
        except OverflowError:
            return math.inf if total > 0 else -math.inf


def _lookup(unique: np.ndarray, other: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(i, j) with ``unique[i] == other[j]`` for every element of ``other`` that ``unique``
    (sorted, no repeats) holds."""
    if not len(unique) or not len(other):
        return np.empty(0, np.intp), np.empty(0, np.intp)
    i = np.searchsorted(unique, other)
    i[i == len(unique)] = 0
    j = np.flatnonzero(unique[i] == other)
    return i[j], j


class _Join:
    """Two topics' messages paired by ``seq`` as batches come: side 0 by the first message of
    each seq, side 1 too (``repeats`` False) or by every message (True). ``on_pairs`` gets
    the two sides' values of each pair, row by row.

    Only messages that can still find a partner are kept: a seq on one side that the other
    has passed can no longer come there, so long as each side's seqs in a batch come after
    those of its earlier batches (as the loop writes them). At most ``pending`` (None: no
    bound) are kept per side, the oldest given up beyond that. When a batch breaks that order,
    or could pair with a message given up, the join stops: :attr:`followed` becomes False."""

    def __init__(self, repeats: bool, pending: int | None,
                 on_pairs: Callable[[np.ndarray, np.ndarray], None]) -> None:
        self._repeats = (False, repeats)
        self._pending = pending
        self._on_pairs = on_pairs
        self._seq: list[np.ndarray | None] = [None, None]
        self._val: list[np.ndarray | None] = [None, None]
        self._top: list[int | None] = [None, None]      # the largest seq seen per side
        self._cut: list[int | None] = [None, None]      # the largest seq given up per side
        self.followed = True

    def add(self, side: int, seq: np.ndarray, val: np.ndarray) -> None:
        """One batch of side ``side``: its seqs and their values (rows)."""
        if not self.followed or not len(seq):
            return
        other = 1 - side
        low, top, cut = int(seq.min()), self._top[side], self._cut[other]
        if (top is not None and low <= top) or (cut is not None and low <= cut):
            self.followed = False
            self._seq = [None, None]
            self._val = [None, None]
            return
        if self._repeats[side]:
            order = np.argsort(seq, kind="stable")
            seq = seq[order]
        else:
            seq, order = np.unique(seq, return_index=True)
        val = val[order]
        self._top[side] = top = int(seq[-1])
        keep = np.ones(len(seq), bool)
        held_seq, held_val = self._seq[other], self._val[other]
        if held_seq is not None and held_val is not None:
            if self._repeats[side]:
                i, j = _lookup(held_seq, seq)
                new, old = j, i
            else:
                new, old = _lookup(seq, held_seq)
            if len(new):
                pair = (val[new], held_val[old])
                self._on_pairs(*(pair if side == 0 else pair[::-1]))
                keep[new] = False
            later = held_seq > top          # the others can still come on this side
            self._seq[other], self._val[other] = held_seq[later], held_val[later]
        if self._top[other] is not None:
            keep &= seq > self._top[other]
        held_seq, held_val = self._seq[side], self._val[side]
        if held_seq is None:
            held_seq, held_val = seq[keep], val[keep]
        else:
            held_seq = np.concatenate([held_seq, seq[keep]])
            held_val = np.concatenate([held_val, val[keep]])
        if self._pending is not None and len(held_seq) > self._pending:
            drop = len(held_seq) - self._pending // 2
            self._cut[side] = int(held_seq[drop - 1])
            held_seq, held_val = held_seq[drop:], held_val[drop:]
        self._seq[side], self._val[side] = held_seq, held_val


# -- the figures -------------------------------------------------------------------------------

class Figures:
    """The review's figures of one log, fed column by column (see the module docstring).

    ``version`` and ``bus`` are the run's (its metadata); ``gate`` the estimator's innovation
    gate (:func:`gate_of`); ``can_frames`` whether the log records CAN frames (False: the
    frame counts are null); ``pending`` bounds the messages kept per topic for pairing (None:
    no bound, for a whole file fed at once).
    """

    def __init__(self, *, version: str | None, bus: str | None, gate: float,
                 can_frames: bool, pending: int | None = None) -> None:
        self.version, self.bus, self.gate, self.can_frames = version, bus, gate, can_frames
        self._start_ns: int | None = None
        self._end_ns: int | None = None
        self._timing = 0
        self._misses = 0
        self._late: int | None = 0
        self._commands = 0
        self._latency = array("d")
        self._rx = 0
        self._tx = 0
        self._kinds: Counter[str] = Counter()
        self._run_start_ns: int | None = None
        self._trip: tuple[int, str] | None = None
        self._stop: str | None = None
        self._nis = ExactSum()
        self._nis_n = 0
        self._nis_within = 0
        self._rms = [ExactSum() for _ in STATES]
        self._rms_n = [0] * len(STATES)
        self._track = ExactSum()
        self._track_n = 0
        self._track_max = 0.0
        self._pairs = _Join(False, pending, self._pair_states)
        self._tracks = _Join(True, pending, self._pair_reference)

    # -- columns ---------------------------------------------------------------------------

    def span(self, first_ns: int, last_ns: int) -> None:
        """Log times of messages (ns): the earliest and the latest of a batch."""
        if self._start_ns is None or first_ns < self._start_ns:
            self._start_ns = first_ns
        if self._end_ns is None or last_ns > self._end_ns:
            self._end_ns = last_ns

    def timing(self, latency_us: np.ndarray, deadline_misses: int,
               late_arrivals: int | None) -> None:
        """/loop/timing: each message's latency (us, NaN for null), how many missed and how
        many of those were late arrivals (None: a log of a format before 4 cannot tell)."""
        self._timing += len(latency_us)
        self._misses += deadline_misses
        if self._late is not None:
            self._late = None if late_arrivals is None else self._late + late_arrivals
        self._latency.frombytes(latency_us[np.isfinite(latency_us)].tobytes())

    def command(self, seq: np.ndarray, reference_rad: np.ndarray) -> None:
        """/rig/command: each message's seq and reference (rad, NaN for null)."""
        self._commands += len(seq)
        has = np.isfinite(reference_rad)
        self._tracks.add(1, seq[has], reference_rad[has].reshape(-1, 1))

    def encoder(self, seq: np.ndarray, theta_rad: np.ndarray) -> None:
        """/rig/encoder: each message's seq and angle (rad)."""
        self._tracks.add(0, seq, theta_rad.reshape(-1, 1))

    def ekf(self, seq: np.ndarray, states: np.ndarray, nis: np.ndarray) -> None:
        """/ekf/state: each message's seq, estimated states (rows in :data:`STATES` order) and
        NIS."""
        used = nis[np.isfinite(nis)]
        used = used[used <= self.gate]
        lo, hi = NIS_BAND_95
        self._nis.add(used)
        self._nis_n += len(used)
        self._nis_within += int(np.count_nonzero((used >= lo) & (used <= hi)))
        self._pairs.add(0, seq, states)

    def truth(self, seq: np.ndarray, states: np.ndarray) -> None:
        """/plant/truth: each message's seq and true states (rows in :data:`STATES` order)."""
        self._pairs.add(1, seq, states)

    def frames(self, rx: int, tx: int) -> None:
        """/can/frames: how many were received (rx) and sent (tx)."""
        self._rx += rx
        self._tx += tx

    def event(self, log_time_ns: int, kind: str, message: str) -> None:
        """One /events message, in the log's order."""
        self._kinds[kind] += 1
        if kind == "start" and self._run_start_ns is None:
            self._run_start_ns = log_time_ns
        elif kind == "trip" and self._trip is None:
            self._trip = (log_time_ns, message)
        elif kind == "stop" and self._stop is None:
            self._stop = message

    def _pair_states(self, estimate: np.ndarray, truth: np.ndarray) -> None:
        err = estimate - truth
        for k in range(len(STATES)):
            e = err[:, k]
            e = e[np.isfinite(e)]
            self._rms[k].add(e * e)
            self._rms_n[k] += len(e)

    def _pair_reference(self, angle: np.ndarray, reference: np.ndarray) -> None:
        err = reference[:, 0] - angle[:, 0]
        err = err[np.isfinite(err)]
        if len(err):
            self._track.add(err * err)
            self._track_n += len(err)
            self._track_max = max(self._track_max, float(np.max(np.abs(err))))

    # -- hand-offs ---------------------------------------------------------------------------

    def add_hand_offs(self, by_topic: Sequence[Sequence[tuple]], plain: bool = False) -> None:
        """Hand-off tuples ``(topic code, log time ns, *fields)`` as written to the file, by
        topic code (:mod:`sma_hil.log.schema`), each topic's in the file's order; ``plain``:
        their numbers are all floats and ints (:func:`~sma_hil.log.schema.non_plain_count`
        counted none). Their log times go to :meth:`span` apart."""
        items = by_topic[ENCODER]
        if items:
            self.encoder(seqs(items), field(items, 4, plain))
        items = by_topic[COMMAND]
        if items:
            self.command(seqs(items), field(items, 5, plain))
        items = by_topic[EKF]
        if items:
            snap = list(map(itemgetter(3), items))
            self.ekf(seqs(items), np.column_stack([field(snap, k, plain) for k in range(4)]),
                     field(snap, 9, plain))
        items = by_topic[TRUTH]
        if items:
            self.truth(seqs(items),
                       np.column_stack([field(items, 3 + k, plain) for k in range(4)]))
        items = by_topic[TIMING]
        if items:
            self.timing(field(items, 3, plain), sum(map(truth, map(itemgetter(5), items))),
                        sum(map(truth, map(itemgetter(7), items))))
        items = by_topic[FRAME]
        if items:
            rx = list(map(itemgetter(4), items)).count("rx")
            self.frames(rx, len(items) - rx)
        for it in by_topic[EVENT]:
            self.event(index(it[1]), it[3], it[4])

    # -- the summary -------------------------------------------------------------------------

    @property
    def followed(self) -> bool:
        """Whether the pairs could be followed to the end (see :class:`_Join`)."""
        return self._pairs.followed and self._tracks.followed

    def summary(self) -> dict[str, Any] | None:
        """The review summary (docs/LOG.md) as a JSON-ready dict, or None when the pairs could
        not be followed (:attr:`followed`)."""
        if not self.followed:
            return None
        latency: dict[str, float | None] = dict.fromkeys(("p50", "p99", "p999", "max"))
        if self._latency:
            lat = np.frombuffer(self._latency, dtype=float)
            p50, p99, p999 = np.percentile(lat, [50.0, 99.0, 99.9])
            latency = {"p50": float(p50), "p99": float(p99), "p999": float(p999),
                       "max": float(lat.max())}
        rms = {name: math.sqrt(s.value() / n) if n else None
               for name, s, n in zip(STATES, self._rms, self._rms_n, strict=True)}
        lo, hi = NIS_BAND_95
        nis: dict[str, Any] = {"mean": None, "within_95": None, "accepted": self._nis_n,
                               "band": [lo, hi]}
        if self._nis_n:
            nis["mean"] = self._nis.value() / self._nis_n
            nis["within_95"] = self._nis_within / self._nis_n
        tracking = None
        if self._track_n:
            tracking = {"rms_rad": math.sqrt(self._track.value() / self._track_n),
                        "max_abs_rad": self._track_max}
        start_ns = self._start_ns or 0
        trip = None
        if self._trip is not None:
            # trip times count from the run's start (its sample 0), not the set-up before it
            t0_ns = start_ns if self._run_start_ns is None else self._run_start_ns
            t_ns, message = self._trip
            cause, _, detail = message.partition(": ")
            trip = {"cause": cause, "time_s": (t_ns - t0_ns) / 1e9, "detail": detail}
        return {
            "version": self.version,
            "bus": self.bus,
            "duration_s": ((self._end_ns or 0) - start_ns) / 1e9,
            "cycles": self._timing if self._timing else self._commands,
            "deadline_misses": self._misses if self._timing else None,
            "late_arrivals": self._late if self._timing else None,
            "latency_us": latency,
            "frames": {"rx": self._rx if self.can_frames else None,
                       "tx": self._tx if self.can_frames else None,
                       "rejected": self._kinds.get(REJECTED_KIND, 0)},
            "rms_error": rms,
            "nis": nis,
            "tracking": tracking,
            "trip": trip,
            "stop": self._stop,
            "events": dict(sorted(self._kinds.items())),
        }

