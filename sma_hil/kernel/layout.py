"""How the compiled kernel holds the model: flat float64 arrays, and their conversion to and
from the reference's objects (:class:`sma_hil.plant.model.Params`,
:class:`sma_hil.plant.model.PlantState` with its :class:`sma_hil.plant.hysteresis.Memory`).

Pure Python and numpy: the layouts are named here once, as module constants the kernel's
functions read (numba freezes a module's integer globals as compile-time constants).

The parameters are one array indexed by the :data:`PARAMS` names (the fields of ``Params``
that the kernel reads, its derived constants included).

A plant state is one array of :data:`STATE_SIZE` floats: the five physical values, the
memory's direction, its number of turning points and the pairs dropped on overflow, the active
branch (direction, offset, scale, end) and the turning points (tau_A_C, tau_M_C, xi), innermost
last, each a row of three. Directions are +1, -1 or 0 as floats.
"""

from __future__ import annotations

import math

import numpy as np

from ..plant import hysteresis
from ..plant.model import Params, PlantState

#: The ``Params`` fields the kernel reads, in the order of the parameter array.
PARAMS = ("r_over_l0_per_m", "theta0_rad", "eps0", "D_Pa", "eps_L", "Theta_T_Pa_per_C",
          "temp0_C", "torque_per_Pa_m3", "mgl_N_m", "k_s_N_m_per_rad", "theta_s_rad",
          "c_N_m_s_per_rad", "I_e_kg_m2", "h0_W_per_m2_C", "h2_W_per_m2_C3", "A_c_m2_per_m",
          "T_inf_C", "m_cp_J_per_m_C", "R_l0_sq_ohm_m", "stiff_Pa", "inv_C_A_C_per_Pa",
          "inv_C_M_C_per_Pa", "C_A_Pa_per_C", "C_M_Pa_per_C", "a_A_per_C", "A_s_C",
          "a_M_per_C", "M_f_C", "A_f_C", "r_p_m", "l0_m", "max_substep_s", "V_supply_V")
(R_OVER_L0, THETA0, EPS0, D, EPS_L, THETA_T, TEMP0, TORQUE_PER_PA, MGL, K_S, THETA_S, C_DAMP,
 I_E, H0, H2, A_C, T_INF, M_CP, R_L0_SQ, STIFF, INV_C_A, INV_C_M, C_A, C_M, A_A, A_S, A_M, M_F,
 A_F, R_P, L0, MAX_SUBSTEP, V_SUPPLY) = range(len(PARAMS))

#: Where the plant state's values are in its array.
THETA, OMEGA, SIGMA, TEMP, XI = range(5)
MEM_DIR, N_TURNS, DROPPED = 5, 6, 7
BR_DIR, BR_OFFSET, BR_SCALE, BR_END = 8, 9, 10, 11
TURNS = 12
MAX_TURNS = hysteresis.MAX_TURNS
STATE_SIZE = TURNS + 3 * MAX_TURNS


def pack_params(p: Params) -> np.ndarray:
    """The parameter array of ``p``."""
    return np.array([float(getattr(p, name)) for name in PARAMS])


def pack_state(s: PlantState) -> np.ndarray:
    """The state array of ``s``, its memory included."""
    a = np.zeros(STATE_SIZE)
    m = s.memory
    a[THETA:XI + 1] = (s.theta_rad, s.omega_rad_s, s.sigma_Pa, s.temp_C, s.xi)
    a[MEM_DIR], a[N_TURNS], a[DROPPED] = m.direction, len(m.turns), m.dropped
    b = m.branch
    a[BR_DIR:BR_END + 1] = (b.direction, b.offset, b.scale, b.end_C)
    for i, turn in enumerate(m.turns):
        a[TURNS + 3 * i:TURNS + 3 * i + 3] = turn
    return a


def unpack_state(a: np.ndarray) -> PlantState:
    """The reference's plant state of the array ``a``."""
    v = a.tolist()
    n = int(v[N_TURNS])
    turns = tuple(hysteresis.Turn(*v[TURNS + 3 * i:TURNS + 3 * i + 3]) for i in range(n))
    end = v[BR_END]
    branch = hysteresis.Branch(int(v[BR_DIR]), v[BR_OFFSET], v[BR_SCALE],
                               math.nan if math.isnan(end) else end)
    memory = hysteresis.Memory(int(v[MEM_DIR]), turns, branch, int(v[DROPPED]))
    return PlantState(v[THETA], v[OMEGA], v[SIGMA], v[TEMP], v[XI], memory)


def _offsets(*sizes: int) -> tuple[int, ...]:
    out, at = [], 0
    for size in sizes:
        out.append(at)
        at += size
    return (*out, at)


#: The coupled filter's workspace, one array: its coordinates y (6), covariance (6x6), its
#: settings (:data:`COUPLED_SETTINGS`), its counters and the last update's figures
#: (:data:`COUPLED_AUX`), the last snapshot (10), the carried plant state, work arrays (a
#: state, three 4x4, two 6x6, three 6-vectors and a 6x6 for the update) and the
#: model's parameters (so a call from Python passes one array).
COUPLED_SETTINGS = ("dt_s", "q_theta", "q_omega", "q_temp", "q_h0", "q_xi", "R_rad2",
                    "bias_var_rad2", "off_floor", "bias_per_rad", "dT_dh", "gate_chi2",
                    "catch_up_after", "spread")
COUPLED_AUX = ("innovation_rad", "nis", "rejected", "catch_ups", "run", "run_side",
               "run_first", "tangent_valid", "tangent_theta", "tangent_temp", "tangent_off")
(CY, CCOV, CSET, CAUX, CSNAP, CS, CS1, CF, CJK, CTMP4, CPHI, CTMP6, CVEC, CK6, CPM,
 COUPLED_SIZE) = _offsets(6, 36, len(COUPLED_SETTINGS), len(COUPLED_AUX), 10, STATE_SIZE,
                          STATE_SIZE, 16, 16, 16, 36, 36, 18, 36, len(PARAMS))
(K_DT, K_Q_THETA, K_Q_OMEGA, K_Q_TEMP, K_Q_H0, K_Q_XI, K_R, K_BIAS_VAR, K_OFF_FLOOR,
 K_BIAS_PER_RAD, K_DT_DH, K_GATE, K_CATCH_UP_AFTER, K_SPREAD) = (
    CSET + i for i in range(len(COUPLED_SETTINGS)))
(K_INNOVATION, K_NIS, K_REJECTED, K_CATCH_UPS, K_RUN, K_RUN_SIDE, K_RUN_FIRST, K_TANGENT_OK,
 K_TAN_THETA, K_TAN_TEMP, K_TAN_OFF) = (CAUX + i for i in range(len(COUPLED_AUX)))

#: The paper filter's workspace: x (4), covariance (4x4), settings, counters and figures, the
#: estimate before the last, the snapshot (10), work arrays (two 4x4, two 4-vectors, a 4x4)
#: and the parameters.
PAPER_SETTINGS = ("dt_s", "q", "R_rad2", "gate_chi2")
PAPER_AUX = ("innovation_rad", "nis", "rejected", "has_older", "older_theta_rad",
             "older_omega_rad_s")
(QX, QCOV, QSET, QAUX, QSNAP, QA, QTMP, QVEC, QOUT, QPM, PAPER_SIZE) = _offsets(
    4, 16, len(PAPER_SETTINGS), len(PAPER_AUX), 10, 16, 16, 8, 16, len(PARAMS))
Q_DT, Q_Q, Q_R, Q_GATE = (QSET + i for i in range(len(PAPER_SETTINGS)))
(Q_INNOVATION, Q_NIS, Q_REJECTED, Q_HAS_OLDER, Q_OLDER_THETA, Q_OLDER_OMEGA) = (
    QAUX + i for i in range(len(PAPER_AUX)))
