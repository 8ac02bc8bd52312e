"""The one order of an estimator's calls over a run's samples (:class:`Driver`), and a
recorded run replayed through it (:func:`run_estimator`)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .base import SNAPSHOT_FIELDS, Estimator


class Driver:
    """The one sequence of an estimator's calls over a run's samples: the loop, replay,
    :func:`run_estimator` and :mod:`sma_hil.runtime.offline` all step their estimator through it.

    The estimate starts as the prior of sample 0 (:attr:`seq`). Each sample k is two halves,
    which the loop splits around its command: :meth:`correct` with the angle measured at k,
    then :meth:`predict` to k + 1 with the voltage applied from k on. Samples missing before
    k (a gap in the indices: frames lost or rejected) are predict-only steps, ``update(None)``
    then a prediction at the voltage in force (the rig holds its last command; 0 V before
    any), so a first sample after 0 is reached from the initial estimate at 0 V; an angle of
    None is a predict-only step too. A gated sample is the estimator's own verdict:
    :meth:`correct` returns False and the estimate is unchanged.

    ``also`` (optional) is called with the voltage at every prediction, gaps included, to
    step something with the filter (the loop's heat bound). Nothing here allocates: it runs
    on the loop's hot path.
    """

    __slots__ = ("est", "seq", "volts", "_also")

    def __init__(self, est: Estimator, also: Callable[[float], None] | None = None) -> None:
        self.est = est
        #: The sample the estimate is the prior of.
        self.seq = 0
        #: The effective voltage in force (V): the last one predicted with.
        self.volts = 0.0
        self._also = also

    def correct(self, seq: int, theta_rad: float | None) -> bool:
        """Sample ``seq`` (at least :attr:`seq`: samples come in order): predict-only steps
        through the samples missing before it, then the update with its angle ``theta_rad``
        (rad; None: none). Returns the update's verdict: True if the angle was used."""
        est = self.est
        while self.seq < seq:
            est.update(None)
            self.predict(self.volts)
        return est.update(theta_rad)

    def predict(self, volts: float) -> None:
        """The prediction to the next sample with the effective voltage ``volts`` (V) applied
        over this one; it is the voltage in force from now on."""
        self.est.predict(volts)
        also = self._also
        if also is not None:
            also(volts)
        self.volts = volts
        self.seq += 1



def run_estimator(est: Estimator, volts: np.ndarray, z_rad: np.ndarray) -> np.ndarray:
    """Replay a run offline through :class:`Driver`: one :meth:`Estimator.snapshot` row per
    sample (n x 10).

    The filter's initial state is the estimate at sample 0, which is corrected with z_0; each
    later sample k predicts with volts[k-1] (V) and corrects with z_k (rad; nan: missing, a
    predict-only step).
    """
    fast = est.fast_replay(volts, z_rad)
    if fast is not None:
        return fast
    n = len(z_rad)
    out = np.empty((n, len(SNAPSHOT_FIELDS)))
    vs, zs = volts.tolist(), z_rad.tolist()
    drive = Driver(est)
    for k in range(n):
        if k:
            drive.predict(vs[k - 1])
        zk = zs[k]
        drive.correct(k, None if zk != zk else zk)
        out[k] = est.snapshot()
    return out
