"""The estimator's interface: what the loop, replay and the studies call, whatever filter runs.

Per sample the caller runs ``predict(volts)`` with the voltage applied over the last sample,
then ``update(theta_rad)`` with the new angle, or ``update(None)`` when there is none (a
predict-only step); :class:`sma_hil.estimation.driver.Driver` makes those calls in one order.
A sample whose normalised innovation squared exceeds the gate (or that is not finite) leaves
the estimate unchanged and counts in ``rejected``. A snapshot is the estimate as the log's
``/ekf/state`` holds it (:data:`SNAPSHOT_FIELDS`): the filters carry stress in MPa
(:data:`PA_PER_MPA`) so the states have comparable figures.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np

from ..plant.model import PlantState

#: Pa per MPa: the filters carry stress in MPa so the states have comparable figures.
PA_PER_MPA = 1e6

State = tuple[float, float, float, float]

SNAPSHOT_FIELDS = ("theta_rad", "omega_rad_s", "sigma_MPa", "temp_C", "var_theta_rad2",
                   "var_omega_rad2_s2", "var_sigma_MPa2", "var_temp_C2", "innovation_rad",
                   "nis")
#: Where the estimate's angle, rate and temperature are in a snapshot.
SNAP_THETA, SNAP_OMEGA, SNAP_TEMP = (SNAPSHOT_FIELDS.index(f) for f in
                                     ("theta_rad", "omega_rad_s", "temp_C"))


class Estimator(ABC):
    """A discrete-time state estimator of the arm, sampled every ``dt_s`` seconds.

    Attributes: ``name`` (``paper`` or ``coupled``), ``dt_s``, ``innovation_rad`` and ``nis``
    of the last update (nan before any, after a predict-only step and for a missing angle),
    ``rejected`` (samples gated out so far), ``catch_ups`` (times a filter found behind
    widened its covariance and took the sample instead of gating it).
    """

    name: str

    def __init__(self, dt_s: float, gate_chi2: float) -> None:
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0 (got {dt_s})")
        self.dt_s = float(dt_s)
        self._gate = float(gate_chi2)
        self.innovation_rad = math.nan
        self.nis = math.nan
        self.rejected = 0
        self.catch_ups = 0

    @property
    @abstractmethod
    def x(self) -> np.ndarray:
        """The state estimate (theta_rad, omega_rad_s, sigma_MPa, temp_C), a new array."""

    @property
    @abstractmethod
    def P(self) -> np.ndarray:
        """The 4x4 error covariance in the units of :attr:`x`, a new array."""

    @abstractmethod
    def predict(self, volts: float) -> None:
        """Advance one sample of ``dt_s`` with the effective voltage ``volts`` applied over it."""

    @abstractmethod
    def update(self, theta_rad: float | None) -> bool:
        """Correct with a measured angle (rad); None is a predict-only step.

        Returns True if the sample was used, False if it was missing, not finite or gated out
        (its NIS above the gate); a gated sample leaves the estimate unchanged.
        """

    @abstractmethod
    def snapshot(self) -> tuple[float, ...]:
        """Plain floats for the log, in the order of :data:`SNAPSHOT_FIELDS`."""

    @abstractmethod
    def coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        """The estimate in the filter's own four coordinates and their covariance (what its
        NEES is computed over)."""

    @abstractmethod
    def truth_coordinates(self, truth: PlantState) -> np.ndarray:
        """A true plant state in the coordinates of :meth:`coordinates`."""

    def fast_replay(self, volts_V: np.ndarray, z_rad: np.ndarray) -> np.ndarray | None:
        """A recorded run replayed in one call where this estimator has one (the compiled
        filters), exactly as :func:`sma_hil.estimation.run_estimator` steps it; None here."""
        return None


def joseph(P: np.ndarray, K: np.ndarray, H: np.ndarray, R: float) -> np.ndarray:
    """The covariance after a scalar measurement z = H x + v (variance R) taken with the gain
    K: the Joseph form (I - K H) P (I - K H)^T + K R K^T, kept symmetric. For the optimal gain
    K = P H^T / S it equals P - K S K^T, without that form's cancellation where P is far wider
    than R (the paper filter's first sample: P0 = I against R = 5e-8 rad^2)."""
    A = np.eye(len(K)) - np.outer(K, H)
    P = A @ P @ A.T + np.outer(K, K) * R
    return 0.5 * (P + P.T)
