"""The two filters on the compiled kernel (:mod:`sma_hil.kernel.filters`): the same estimators
as :class:`~.coupled.CoupledEKF` and :class:`~.paper.PaperEKF`, the same interface, their
state in one workspace array each and every step one call into compiled code.

Built by :func:`sma_hil.estimation.make_estimator` when the compiled backend runs
(:mod:`sma_hil.kernel`); tests hold each equal to its reference.
"""

from __future__ import annotations

import numpy as np

from ..kernel import filters as kf
from ..kernel import layout as L
from ..kernel import warm
from ..plant import hysteresis
from ..plant.model import Params, PlantState
from .base import PA_PER_MPA, Estimator, State
from .coupled import CATCH_UP_FIRST, CATCH_UP_MAX_SCALE, SPREAD

assert (kf.CATCH_UP_FIRST, kf.CATCH_UP_MAX_SCALE) == (CATCH_UP_FIRST, CATCH_UP_MAX_SCALE)


class CompiledCoupledEKF(Estimator):
    """:class:`~.coupled.CoupledEKF` on the kernel (its arguments and attributes)."""

    name = "coupled"

    def __init__(self, p: Params, dt_s: float, state: PlantState,
                 p0: tuple[float, float, float, float, float, float], q_per_s: State,
                 q_xi: float, sigma_v_rad: float, bias_length_rad: float, gate_chi2: float,
                 catch_up_after: int) -> None:
        super().__init__(dt_s, gate_chi2)
        self._p = p
        W = self._w_init()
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
        self._snap = W[L.CSNAP:L.CSNAP + 10]
        self._predict, self._update = kf.coupled_predict_w, kf.coupled_update_w
        self._snapshot = kf.coupled_snapshot_w

    # the counters and the last update's figures live in the workspace
    @property
    def innovation_rad(self) -> float:
        return float(self._w[L.K_INNOVATION])

    @innovation_rad.setter
    def innovation_rad(self, value: float) -> None:
        self._w_init()[L.K_INNOVATION] = value

    @property
    def nis(self) -> float:
        return float(self._w[L.K_NIS])

    @nis.setter
    def nis(self, value: float) -> None:
        self._w_init()[L.K_NIS] = value

    @property
    def rejected(self) -> int:
        return int(self._w[L.K_REJECTED])

    @rejected.setter
    def rejected(self, value: int) -> None:
        self._w_init()[L.K_REJECTED] = value

    @property
    def catch_ups(self) -> int:
        return int(self._w[L.K_CATCH_UPS])

    @catch_ups.setter
    def catch_ups(self, value: int) -> None:
        self._w_init()[L.K_CATCH_UPS] = value

    def _w_init(self) -> np.ndarray:
        """The workspace (made here when the base class sets the counters first)."""
        if "_w" not in self.__dict__:
            self._w = np.zeros(L.COUPLED_SIZE)
        return self._w

    @property
    def workspace(self) -> np.ndarray:
        """The kernel's workspace (:mod:`sma_hil.kernel.layout`): the filter's whole state."""
        return self._w

    def predict(self, volts: float) -> None:
        self._predict(self._w, float(volts))

    def update(self, theta_rad: float | None) -> bool:
        if theta_rad is None:
            return self._update(self._w, 0.0, False)
        return self._update(self._w, float(theta_rad), True)

    def snapshot(self) -> tuple[float, ...]:
        self._snapshot(self._w)
        return tuple(self._snap.tolist())

    def fast_replay(self, volts_V: np.ndarray, z_rad: np.ndarray) -> np.ndarray:
        out = np.empty((len(z_rad), 10))
        kf.coupled_replay_w(self._w, np.ascontiguousarray(volts_V, dtype=float),
                            np.ascontiguousarray(z_rad, dtype=float), out)
        return out

    @property
    def plant_state(self) -> PlantState:
        """The carried plant state (SI, with xi and the hysteresis memory)."""
        return L.unpack_state(self._w[L.CS:L.CS + L.STATE_SIZE])

    @property
    def xi_offset(self) -> float:
        return float(self._w[L.CY + 3])

    @property
    def h0_error(self) -> float:
        return float(self._w[L.CY + 4])

    def set_coordinates(self, y: tuple[float, ...]) -> None:
        """Set the estimate to the coordinates ``y`` (theta, omega, T, xi_offset, h0_error,
        bias), the memory kept and slid to it; the covariance is unchanged."""
        self._w[L.CY:L.CY + 6] = [float(v) for v in y]
        kf.coupled_set_w(self._w)

    def _full(self) -> np.ndarray:
        return self._w[L.CCOV:L.CCOV + 36].reshape(6, 6).copy()

    def _stress_row(self) -> tuple[float, float, float]:
        d_th, d_T, d_off = kf.coupled_tangent_w(self._w)
        return d_th / PA_PER_MPA, d_T / PA_PER_MPA, d_off / PA_PER_MPA

    @property
    def x(self) -> np.ndarray:
        S = self._w[L.CS:L.CS + L.STATE_SIZE]
        return np.array([S[L.THETA], S[L.OMEGA], S[L.SIGMA] / PA_PER_MPA, S[L.TEMP]])

    @property
    def P(self) -> np.ndarray:
        c_th, c_T, c_off = self._stress_row()
        J = np.zeros((4, 6))
        J[0, 0] = J[1, 1] = J[3, 2] = 1.0
        J[2, 0], J[2, 2], J[2, 3] = c_th, c_T, c_off
        return J @ self._full() @ J.T

    def coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        return self._w[L.CY:L.CY + 4].copy(), self._full()[:4, :4]

    def full_state(self) -> tuple[np.ndarray, np.ndarray]:
        return self._w[L.CY:L.CY + 6].copy(), self._full()

    def truth_coordinates(self, truth: PlantState) -> np.ndarray:
        S = self._w[L.CS:L.CS + L.STATE_SIZE]
        d = int(S[L.BR_DIR])
        b = hysteresis.Branch(d, float(S[L.BR_OFFSET]), float(S[L.BR_SCALE]),
                              float(S[L.BR_END]))
        on = hysteresis.branch_value(self._p, b, hysteresis.tau(self._p, d, truth.temp_C,
                                                                truth.sigma_Pa))[0]
        return np.array([truth.theta_rad, truth.omega_rad_s, truth.temp_C, truth.xi - on])


class CompiledPaperEKF(Estimator):
    """:class:`~.paper.PaperEKF` on the kernel (its arguments and attributes)."""

    name = "paper"

    def __init__(self, p: Params, dt_s: float, x0: State, p0: float, q: float,
                 sigma_v_rad: float, gate_chi2: float) -> None:
        super().__init__(dt_s, gate_chi2)
        W = self._w_init()
        W[L.QPM:] = L.pack_params(p)
        W[L.QX:L.QX + 4] = [float(v) for v in x0]
        W[L.QCOV:L.QCOV + 16] = (float(p0) * np.eye(4)).ravel()
        W[L.QSET:L.QSET + len(L.PAPER_SETTINGS)] = (self.dt_s, float(q),
                                                     float(sigma_v_rad) ** 2, self._gate)
        warm.warm_paper(W)
        self._snap = W[L.QSNAP:L.QSNAP + 10]
        self._predict, self._update = kf.paper_predict_w, kf.paper_update_w
        self._snapshot = kf.paper_snapshot

    def _w_init(self) -> np.ndarray:
        if "_w" not in self.__dict__:
            self._w = np.zeros(L.PAPER_SIZE)
        return self._w

    @property
    def innovation_rad(self) -> float:
        return float(self._w[L.Q_INNOVATION])

    @innovation_rad.setter
    def innovation_rad(self, value: float) -> None:
        self._w_init()[L.Q_INNOVATION] = value

    @property
    def nis(self) -> float:
        return float(self._w[L.Q_NIS])

    @nis.setter
    def nis(self, value: float) -> None:
        self._w_init()[L.Q_NIS] = value

    @property
    def rejected(self) -> int:
        return int(self._w[L.Q_REJECTED])

    @rejected.setter
    def rejected(self, value: int) -> None:
        self._w_init()[L.Q_REJECTED] = value

    @property
    def workspace(self) -> np.ndarray:
        """The kernel's workspace (:mod:`sma_hil.kernel.layout`): the filter's whole state."""
        return self._w

    def predict(self, volts: float) -> None:
        self._predict(self._w, float(volts))

    def update(self, theta_rad: float | None) -> bool:
        if theta_rad is None:
            return self._update(self._w, 0.0, False)
        return self._update(self._w, float(theta_rad), True)

    def snapshot(self) -> tuple[float, ...]:
        self._snapshot(self._w)
        return tuple(self._snap.tolist())

    def fast_replay(self, volts_V: np.ndarray, z_rad: np.ndarray) -> np.ndarray:
        out = np.empty((len(z_rad), 10))
        kf.paper_replay_w(self._w, np.ascontiguousarray(volts_V, dtype=float),
                          np.ascontiguousarray(z_rad, dtype=float), out)
        return out

    @property
    def x(self) -> np.ndarray:
        return self._w[L.QX:L.QX + 4].copy()

    @property
    def P(self) -> np.ndarray:
        return self._w[L.QCOV:L.QCOV + 16].reshape(4, 4).copy()

    def coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        return self.x, self.P

    def truth_coordinates(self, truth: PlantState) -> np.ndarray:
        return np.array([truth.theta_rad, truth.omega_rad_s, truth.sigma_Pa / PA_PER_MPA,
                         truth.temp_C])

