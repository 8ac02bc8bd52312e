"""One control cycle, with no I/O: the same code on the bus and offline.

A sample k is two halves, which the loop splits around its command so the prediction is off
the frame-to-command latency:

1. :meth:`ControlCycle.control`: the estimator's correction with the angle measured at k
   (predict-only steps first for samples missing before it), the supervisor's checks of the
   estimate (and of a fault the rig reports), the controller's voltage from the estimate, and
   the supervisor's clamp: the volts to command;
2. :meth:`ControlCycle.predict`: the estimator's prediction to k + 1 with the voltage just
   commanded, and the supervisor's heat bound with it.

The bus loop (:mod:`sma_hil.runtime.loop`) and the offline run (:mod:`sma_hil.runtime.offline`)
both step one of these; neither knows which estimator or controller runs.
"""

from __future__ import annotations

from ..config import Config
from ..control import Controller
from ..control.safety import HeatBound, Supervisor
from ..estimation import SNAP_OMEGA, SNAP_TEMP, SNAP_THETA, Driver, Estimator
from ..plant.model import Params


class ControlCycle:
    """Correct, check, control, clamp; then predict. After :meth:`control`, ``snapshot`` is
    the corrected estimate (:data:`sma_hil.estimation.SNAPSHOT_FIELDS`), ``accepted`` whether
    the sample was used and ``tripped`` whether the supervisor tripped on this sample."""

    def __init__(self, estimator: Estimator, controller: Controller, safety: Supervisor,
                 dt_s: float) -> None:
        self.est = estimator
        self.controller = controller
        self.safety = safety
        self.dt_s = dt_s
        self.snapshot: tuple[float, ...] = ()
        self.accepted = False
        self.tripped = False
        heat = safety.heat
        #: the estimator's calls in their one order; the heat bound steps with its predictions
        self._drive = Driver(estimator, None if heat is None else heat.advance)

    @classmethod
    def from_config(cls, cfg: Config, estimator: Estimator, controller: Controller,
                    dt_s: float) -> ControlCycle:
        """The cycle with the configuration's supervisor (and its heat bound, when
        ``safety.heat_balance_check``)."""
        heat = (HeatBound(Params.from_config(cfg), dt_s) if cfg.safety.heat_balance_check
                else None)
        return cls(estimator, controller, Supervisor(cfg.safety, heat), dt_s)

    def control(self, seq: int, theta_rad: float | None, rig_fault: str | None = None) -> float:
        """The volts to command for sample ``seq`` given its measured angle (rad; None: none);
        ``rig_fault`` is what the rig reports when a fault of its own counts (a trip)."""
        accepted = self._drive.correct(seq, theta_rad)
        snap = self.est.snapshot()
        safety = self.safety
        tripped = safety.check_estimate(snap[SNAP_TEMP], accepted, True)
        if rig_fault is not None:
            tripped = safety.trip("rig_fault", rig_fault) or tripped
        self.snapshot, self.accepted, self.tripped = snap, accepted, tripped
        return safety.clamp(self.controller.output(seq * self.dt_s, snap[SNAP_THETA],
                                                   snap[SNAP_OMEGA]))

    def predict(self, volts: float) -> None:
        """The prediction to the next sample with ``volts`` (V) applied over this one."""
        self._drive.predict(volts)
