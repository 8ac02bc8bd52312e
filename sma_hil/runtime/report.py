"""What each control cycle reports: its signals to the recorder (with the truth held for it),
its counts, its events and the status line's figures."""

from __future__ import annotations

import math

from ..estimation import SNAP_TEMP
from .cycle import ControlCycle
from .host_link import HostLink
from .sink import SignalSink
from .stats import CycleStats, Status
from .truth import TruthTap


class CycleReport:
    """The bookkeeping after a cycle's command is sent: :meth:`cycle`."""

    def __init__(self, cycle: ControlCycle, link: HostLink, truth: TruthTap,
                 recorder: SignalSink, stats: CycleStats) -> None:
        self.cycle, self.link, self.truth, self.rec, self.stats = (cycle, link, truth,
                                                                   recorder, stats)
        self.status = Status()
        self.dt_s = cycle.dt_s
        self._cmd_id = link.command.frame_id
        self._last_rx = 0.0

    def cycle_done(self, seq: int, last: int, counts: int, theta_rad: float, rig_us: int,
                   volts: float, data_tx: bytes, t_rx: float, t_tx: float,
                   miss: bool, arrival_us: float = math.nan, late: bool = False) -> None:
        """Sample ``seq`` (the one taken before it: ``last``) answered with ``volts`` in
        ``data_tx``: received at ``t_rx`` and sent at ``t_tx`` (perf_counter, s), ``miss`` if
        past its deadline, ``arrival_us`` how long past its slot the host waited for the frame
        and ``late`` if the miss was mostly that (a late arrival, not a host miss)."""
        st, cycle = self.stats, self.cycle
        st.frames_tx += 1
        st.cycles += 1
        if miss:
            st.deadline_misses += 1
            st.late_arrivals += late
        snap = cycle.snapshot
        t_s = seq * self.dt_s
        period_us = (t_rx - self._last_rx) * 1e6 if st.cycles > 1 else math.nan
        self.rec.cycle(self.link.log_time_ns(seq), seq, counts, theta_rad, rig_us,
                       self.link.duty, volts, cycle.controller.reference(t_s), self._cmd_id,
                       data_tx, snap, st.cycles, (t_tx - t_rx) * 1e6, period_us, miss,
                       arrival_us, miss and late)
        self._last_rx = t_rx
        self.truth.pass_on()
        self._account(seq, last, cycle.accepted, cycle.tripped)
        status = self.status
        status.t_s, status.theta_rad, status.volts = t_s, theta_rad, volts
        status.temp_C, status.misses, status.cycles = snap[SNAP_TEMP], st.deadline_misses, \
            st.cycles
        status.late_arrivals = st.late_arrivals

    def _account(self, seq: int, last: int, accepted: bool, tripped: bool) -> None:
        """The cycle's counts and events: missing samples before it, a gated sample, an
        estimator catch-up, a trip."""
        st, est, link, safety = self.stats, self.cycle.est, self.link, self.cycle.safety
        if seq - last > 1:
            gap = seq - last - 1
            st.missing_samples += gap
            link.event("warning", "sample_missing",
                       f"{gap} sample(s) missing before {seq}: predict-only", seq)
        if not accepted:
            st.gated += 1
            link.event("warning", "sample_gated",
                       f"sample {seq}: innovation {est.innovation_rad:.3g} rad, NIS "
                       f"{est.nis:.3g} above the gate", seq)
        elif est.catch_ups != st.catch_ups:
            st.catch_ups = est.catch_ups
            link.event("warning", "estimator_catch_up",
                       f"sample {seq}: the estimator was behind (innovation "
                       f"{est.innovation_rad:.3g} rad after a run of gated samples); its "
                       "covariance widened and the sample taken", seq)
        if tripped:
            link.event("error", "trip", f"{safety.tripped}: {safety.detail}", seq)
