"""Load the kernel's entry points before they are needed (compiling each on a fresh install,
loading numba's cache after), so that nothing compiles on a run's path: the plant's when the
backend is chosen, each filter's when one is built (on a copy of its own workspace)."""

from __future__ import annotations

import numpy as np

from ..config import Config
from ..plant import model
from . import filters, layout, plant

_warm: set[str] = set()


def warm_plant() -> None:
    """The plant's step (and with it numba's code generator)."""
    if "plant" not in _warm:
        p = model.Params.from_config(Config())
        plant.plant_step(layout.pack_params(p), layout.pack_state(model.initial_state(p)),
                         1.0, 1e-3)
        _warm.add("plant")


def warm_coupled(workspace: np.ndarray) -> None:
    """The coupled filter's entry points, on a copy of ``workspace``."""
    if "coupled" not in _warm:
        w = workspace.copy()
        filters.coupled_set_w(w)
        filters.coupled_tangent_w(w)
        filters.coupled_snapshot_w(w)
        filters.coupled_predict_w(w, 0.0)
        filters.coupled_update_w(w, float(w[layout.CY]), True)
        filters.coupled_update_w(w, 0.0, False)
        _warm.add("coupled")


def warm_paper(workspace: np.ndarray) -> None:
    """The paper filter's entry points, on a copy of ``workspace``."""
    if "paper" not in _warm:
        w = workspace.copy()
        filters.paper_snapshot(w)
        filters.paper_predict_w(w, 0.0)
        filters.paper_update_w(w, float(w[layout.QX]), True)
        filters.paper_update_w(w, 0.0, False)
        _warm.add("paper")


def warm_all() -> None:
    """Every entry point: the ones a run loads, and the replay's, the offline scenario's,
    the simulation's and identify's (a test session, or a machine prepared ahead of use)."""
    from . import scenario

    warm_plant()
    p = model.Params.from_config(Config())
    pm = layout.pack_params(p)
    s = layout.pack_state(model.initial_state(p))
    n = 3
    plant.simulate_angles(pm, s.copy(), np.ones(n), 1e-3, np.empty(n))
    plant.simulate_rows(pm, s.copy(), np.ones(n), 1e-3, np.empty((n, len(model.SIM_COLUMNS))))
    w = np.zeros(layout.COUPLED_SIZE)
    w[layout.CS:layout.CS + layout.STATE_SIZE] = s
    w[layout.CCOV:layout.CCOV + 36] = np.eye(6).ravel()
    w[layout.K_DT], w[layout.K_R], w[layout.K_GATE] = 1e-3, 1e-8, 1e9
    w[layout.K_BIAS_PER_RAD] = 1.0
    w[layout.CPM:] = pm
    warm_coupled(w)
    q = np.zeros(layout.PAPER_SIZE)
    q[layout.QCOV:layout.QCOV + 16] = np.eye(4).ravel()
    q[layout.Q_DT], q[layout.Q_R], q[layout.Q_GATE] = 1e-3, 1e-8, 1e9
    q[layout.QPM:] = pm
    warm_paper(q)
    z = np.zeros(n)
    filters.coupled_replay_w(w.copy(), np.ones(n), z, np.empty((n, 10)))
    filters.paper_replay_w(q.copy(), np.ones(n), z, np.empty((n, 10)))
    for kind, W, params in ((scenario.COUPLED, w, w[layout.CPM:]),
                            (scenario.PAPER, q, q[layout.QPM:])):
        W = W.copy()
        scenario.run(pm, s, params, kind, W, np.zeros(6), np.array([10.0, 100.0, 10.0, 1.0]),
                     1e-3, 1e-3, 0.0, np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n),
                     np.empty((n, 4)), np.empty((n, 4)), np.empty((n, 4)), np.empty(n),
                     np.empty(n), np.empty(n, dtype=np.bool_), np.empty(n))
