"""The emulated plant's truth on its way to the log, off the cycle's latency path."""

from __future__ import annotations

from collections.abc import Callable

from ..kernel.stepper import TrueState
from ..plant import model
from ..rig import protocol
from .sink import SignalSink
from .stats import CycleStats


class TruthTap:
    """Two sources: an emulator in this process hands each sample's exact state to
    :meth:`record` (its ``truth_sink``), and the loop passes what it held on with the next
    cycle's signals (:meth:`pass_on`, after the command is sent); an emulator elsewhere sends
    EMU_TRUTH_A/B frames, paired by their 8-bit sample index (:meth:`on_frame`), whose full
    index is the one nearest above the latest seen.
    """

    def __init__(self, codec: protocol.Codec, recorder: SignalSink, p: model.Params,
                 stats: CycleStats, log_time_ns: Callable[[int], int]) -> None:
        self._rec, self._p, self._stats, self._log_time_ns = recorder, p, stats, log_time_ns
        self._a_name = codec["EMU_TRUTH_A"].name
        self._seq8_modulus = 1 << codec["EMU_TRUTH_A"].bit_length("seq8")
        self._a_pending: tuple[int, float, float] | None = None
        self._held: list[tuple[int, int, TrueState]] = []
        self._last_seq = -1

    def record(self, seq: int, state: TrueState) -> None:
        """The true state at sample ``seq`` from an emulator in this process (its
        ``truth_sink``): held at its log time, and handed to the recorder with the next
        cycle's signals, after its command is sent."""
        self._held.append((self._log_time_ns(seq), seq, state))

    def pass_on(self) -> None:
        """Hand what is held to the recorder."""
        held = self._held
        if not held:
            return
        rec, p = self._rec, self._p
        for stamp, seq, s in held:
            rec.truth(stamp, seq, s.theta_rad, s.omega_rad_s, s.sigma_Pa / 1e6, s.temp_C, s.xi,
                      model.strain(p, s.theta_rad))
        self._stats.truth += len(held)
        held.clear()

    def on_frame(self, name: str, values: dict, host_seq: int) -> None:
        """An EMU_TRUTH_A or _B frame's values; ``host_seq`` is the loop's latest sample."""
        seq8 = int(values["seq8"])
        if name == self._a_name:
            self._a_pending = (seq8, float(values["theta_rad"]), float(values["omega_rad_s"]))
            return
        pending = self._a_pending
        if pending is None or pending[0] != seq8:
            return
        ref = max(host_seq, self._last_seq) + 1
        seq = ref - (ref - seq8) % self._seq8_modulus
        self._last_seq = seq
        theta = pending[1]
        self._stats.truth += 1
        self._rec.truth(self._log_time_ns(seq), seq, theta, pending[2],
                        float(values["sigma_MPa"]), float(values["temp_C"]), float(values["xi"]),
                        model.strain(self._p, theta))
        self._a_pending = None
