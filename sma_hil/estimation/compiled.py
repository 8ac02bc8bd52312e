"""The two filters on the compiled kernel (:mod:`sma_hil.kernel.filters`): the same estimators
as :class:`~.coupled.CoupledEKF` and :class:`~.paper.PaperEKF`, the same interface, their
state in one workspace array each and every step one call into compiled code.

Built by :func:`sma_hil.estimation.make_estimator` when the compiled backend runs
(:mod:`sma_hil.kernel`); tests hold each equal to its reference.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from ..kernel import filters as kf
from ..kernel import layout as L
from ..kernel import warm
from ..plant import hysteresis
from ..plant.model import Params, PlantState
from .base import PA_PER_MPA, Estimator, State
from .coupled import CATCH_UP_FIRST, CATCH_UP_MAX_SCALE, SPREAD

assert (kf.CATCH_UP_FIRST, kf.CATCH_UP_MAX_SCALE) == (CATCH_UP_FIRST, CATCH_UP_MAX_SCALE)


class _InWorkspace:
    """An attribute of the Estimator interface (a counter, the last update's figures) kept in
    the kernel's workspace at ``index``, read as ``kind``."""

    def __init__(self, index: int, kind: type[float] | type[int]) -> None:
        self.index, self.kind = index, kind

    def __get__(self, obj: _OnKernel | None, owner: type | None = None) -> Any:
        return self.kind(obj.workspace[self.index]) if obj is not None else math.nan

    def __set__(self, obj: _OnKernel, value: float) -> None:
        obj.workspace[self.index] = value


class _OnKernel(Estimator):
    """What both compiled filters share: their one workspace array (``SIZE`` floats, made
    before the base class sets its counters), the snapshot at ``SNAP`` in it, and the kernel's
    entry points each subclass names (``_predict``, ``_update``, ``_snapshot``, ``_replay``):
    every call is one call into compiled code."""

    SIZE: int
    SNAP: int
    _predict: Callable[[np.ndarray, float], None]
    _update: Callable[[np.ndarray, float, bool], bool]
    _snapshot: Callable[[np.ndarray], None]
    _replay: Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], None]

    def __init__(self, dt_s: float, gate_chi2: float) -> None:
        self.workspace = np.zeros(self.SIZE)
        """The kernel's workspace (:mod:`sma_hil.kernel.layout`): the filter's whole state."""
        self._snap = self.workspace[self.SNAP:self.SNAP + 10]
        super().__init__(dt_s, gate_chi2)

    def predict(self, volts: float) -> None:
        self._predict(self.workspace, float(volts))

    def update(self, theta_rad: float | None) -> bool:
        if theta_rad is None:
            return self._update(self.workspace, 0.0, False)
        return self._update(self.workspace, float(theta_rad), True)

    def snapshot(self) -> tuple[float, ...]:
        self._snapshot(self.workspace)
        return tuple(self._snap.tolist())

    def fast_replay(self, volts_V: np.ndarray, z_rad: np.ndarray) -> np.ndarray:
        out = np.empty((len(z_rad), 10))
        self._replay(self.workspace, np.ascontiguousarray(volts_V, dtype=float),
                     np.ascontiguousarray(z_rad, dtype=float), out)
        return out


class CompiledCoupledEKF(_OnKernel):
    """:class:`~.coupled.CoupledEKF` on the kernel (its arguments and attributes)."""

    name = "coupled"
    SIZE, SNAP = L.COUPLED_SIZE, L.CSNAP
    innovation_rad = _InWorkspace(L.K_INNOVATION, float)
    nis = _InWorkspace(L.K_NIS, float)
    rejected = _InWorkspace(L.K_REJECTED, int)
    catch_ups = _InWorkspace(L.K_CATCH_UPS, int)

    def __init__(self, p: Params, dt_s: float, state: PlantState,
                 p0: tuple[float, float, float, float, float, float], q_per_s: State,
                 q_xi: float, sigma_v_rad: float, bias_length_rad: float, gate_chi2: float,
                 catch_up_after: int) -> None:
        super().__init__(dt_s, gate_chi2)
        self._p = p
        W = self.workspace
        W[L.CPM:] = L.pack_params(p)
        W[L.CS:L.CS + L.STATE_SIZE] = L.pack_state(state)
        W[L.CY:L.CY + 6] = (state.theta_rad, state.omega_rad_s, state.temp_C, 0.0, 0.0, 0.0)
        W[L.CCOV:L.CCOV + 36] = np.diag([float(v) for v in p0]).ravel()
        q_th, q_om, q_T, q_h = (float(q) * self.dt_s for q in q_per_s)
        W[L.CSET:L.CSET + len(L.COUPLED_SETTINGS)] = (
            self.dt_s, q_th, q_om, q_T, q_h, float(q_xi), float(sigma_v_rad) ** 2, p0[5], p0[3],
            1.0 / float(bias_length_rad), -self.dt_s * p.A_c_m2_per_m / p.m_cp_J_per_m_C,
            self._gate, float(int(catch_up_after)), SPREAD)
        kf.coupled_set_w(W)
        warm.warm_coupled(W)
        self._predict, self._update = kf.coupled_predict_w, kf.coupled_update_w
        self._snapshot, self._replay = kf.coupled_snapshot_w, kf.coupled_replay_w

    @property
    def plant_state(self) -> PlantState:
        """The carried plant state (SI, with xi and the hysteresis memory)."""
        return L.unpack_state(self.workspace[L.CS:L.CS + L.STATE_SIZE])

    @property
    def xi_offset(self) -> float:
        return float(self.workspace[L.CY + 3])

    @property
    def h0_error(self) -> float:
        return float(self.workspace[L.CY + 4])

    def set_coordinates(self, y: tuple[float, ...]) -> None:
        """Set the estimate to the coordinates ``y`` (theta, omega, T, xi_offset, h0_error,
        bias), the memory kept and slid to it; the covariance is unchanged."""
        self.workspace[L.CY:L.CY + 6] = [float(v) for v in y]
        kf.coupled_set_w(self.workspace)

    def _full(self) -> np.ndarray:
        return self.workspace[L.CCOV:L.CCOV + 36].reshape(6, 6).copy()

    def _stress_row(self) -> tuple[float, float, float]:
        d_th, d_T, d_off = kf.coupled_tangent_w(self.workspace)
        return d_th / PA_PER_MPA, d_T / PA_PER_MPA, d_off / PA_PER_MPA

    @property
    def x(self) -> np.ndarray:
        S = self.workspace[L.CS:L.CS + L.STATE_SIZE]
        return np.array([S[L.THETA], S[L.OMEGA], S[L.SIGMA] / PA_PER_MPA, S[L.TEMP]])

    @property
    def P(self) -> np.ndarray:
        c_th, c_T, c_off = self._stress_row()
        J = np.zeros((4, 6))
        J[0, 0] = J[1, 1] = J[3, 2] = 1.0
        J[2, 0], J[2, 2], J[2, 3] = c_th, c_T, c_off
        return J @ self._full() @ J.T

    def coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        return self.workspace[L.CY:L.CY + 4].copy(), self._full()[:4, :4]

    def full_state(self) -> tuple[np.ndarray, np.ndarray]:
        return self.workspace[L.CY:L.CY + 6].copy(), self._full()

    def truth_coordinates(self, truth: PlantState) -> np.ndarray:
        S = self.workspace[L.CS:L.CS + L.STATE_SIZE]
        d = int(S[L.BR_DIR])
        b = hysteresis.Branch(d, float(S[L.BR_OFFSET]), float(S[L.BR_SCALE]),
                              float(S[L.BR_END]))
        on = hysteresis.branch_value(self._p, b, hysteresis.tau(self._p, d, truth.temp_C,
                                                                truth.sigma_Pa))[0]
        return np.array([truth.theta_rad, truth.omega_rad_s, truth.temp_C, truth.xi - on])


class CompiledPaperEKF(_OnKernel):
    """:class:`~.paper.PaperEKF` on the kernel (its arguments and attributes)."""

    name = "paper"
    SIZE, SNAP = L.PAPER_SIZE, L.QSNAP
    innovation_rad = _InWorkspace(L.Q_INNOVATION, float)
    nis = _InWorkspace(L.Q_NIS, float)
    rejected = _InWorkspace(L.Q_REJECTED, int)

    def __init__(self, p: Params, dt_s: float, x0: State, p0: float, q: float,
                 sigma_v_rad: float, gate_chi2: float) -> None:
        super().__init__(dt_s, gate_chi2)
        W = self.workspace
        W[L.QPM:] = L.pack_params(p)
        W[L.QX:L.QX + 4] = [float(v) for v in x0]
        W[L.QCOV:L.QCOV + 16] = (float(p0) * np.eye(4)).ravel()
        W[L.QSET:L.QSET + len(L.PAPER_SETTINGS)] = (self.dt_s, float(q),
                                                     float(sigma_v_rad) ** 2, self._gate)
        warm.warm_paper(W)
        self._predict, self._update = kf.paper_predict_w, kf.paper_update_w
        self._snapshot, self._replay = kf.paper_snapshot, kf.paper_replay_w

    @property
    def x(self) -> np.ndarray:
        return self.workspace[L.QX:L.QX + 4].copy()

    @property
    def P(self) -> np.ndarray:
        return self.workspace[L.QCOV:L.QCOV + 16].reshape(4, 4).copy()

    def coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        return self.x, self.P

    def truth_coordinates(self, truth: PlantState) -> np.ndarray:
        return np.array([truth.theta_rad, truth.omega_rad_s, truth.sigma_Pa / PA_PER_MPA,
                         truth.temp_C])

