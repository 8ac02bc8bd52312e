"""State estimators for the SMA arm: one small interface, interchangeable filters.

Every filter estimates the arm's angle, its rate, the wire's stress and temperature from the
effective wire voltage and the measured arm angle (docs/MODEL.md, "The filters"):

- :class:`~.paper.PaperEKF` (``paper``): the 2004 paper's filter exactly as the paper has it,
  the baseline;
- :class:`~.coupled.CoupledEKF` (``coupled``): the filter on the full plant model, with the
  hysteresis memory carried, in its own coordinates.

Modules: :mod:`.base` (the :class:`Estimator` interface and the snapshot's fields),
:mod:`.driver` (:class:`Driver`, the one order of an estimator's calls, and
:func:`run_estimator`), :mod:`.paper`, :mod:`.coupled`, :mod:`.factory`
(:func:`make_estimator` from a configuration) and :mod:`.truth` (simulated truth for studies
and tests). The names below are the package's public surface.
"""

from .base import (
    PA_PER_MPA,
    SNAP_OMEGA,
    SNAP_TEMP,
    SNAP_THETA,
    SNAPSHOT_FIELDS,
    Estimator,
)
from .coupled import CATCH_UP_FIRST, CATCH_UP_MAX_SCALE, CoupledEKF
from .driver import Driver, run_estimator
from .factory import count_rad, filter_initial_state, make_estimator
from .paper import PaperEKF, paper_transition
from .truth import Truth, quantise_angle, simulate_truth

__all__ = ["CATCH_UP_FIRST", "CATCH_UP_MAX_SCALE", "PA_PER_MPA", "SNAPSHOT_FIELDS", "SNAP_OMEGA",
           "SNAP_TEMP", "SNAP_THETA", "CoupledEKF", "Driver", "Estimator", "PaperEKF", "Truth",
           "count_rad", "filter_initial_state", "make_estimator", "paper_transition",
           "quantise_angle", "run_estimator", "simulate_truth"]
