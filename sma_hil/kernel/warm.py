"""Load every entry point of the kernel once (compiling it on a fresh install, loading numba's
cache after), on a scratch model, so that nothing compiles on a run's path."""

from __future__ import annotations

import numpy as np

from ..config import Config
from ..plant import model
from . import filters, layout, plant, scenario


def warm() -> None:
    """Call each entry point with the argument types a run passes."""
    p = model.Params.from_config(Config())
    pm = layout.pack_params(p)
    s = layout.pack_state(model.initial_state(p))
    plant.plant_step(pm, s.copy(), 1.0, 1e-3)
    plant.simulate_angles(pm, s.copy(), np.ones(3), 1e-3, np.empty(3))
    w = np.zeros(layout.COUPLED_SIZE)
    w[layout.CS:layout.CS + layout.STATE_SIZE] = s
    w[layout.CCOV:layout.CCOV + 36] = np.eye(6).ravel()
    w[layout.K_DT], w[layout.K_R], w[layout.K_GATE], w[layout.K_BIAS_PER_RAD] = 1e-3, 1e-8, 1e9, 1.0
    w[layout.CPM:] = pm
    filters.coupled_set_w(w)
    filters.coupled_predict_w(w, 1.0)
    filters.coupled_update_w(w, 0.0, True)
    filters.coupled_update_w(w, 0.0, False)
    filters.coupled_snapshot_w(w)
    filters.coupled_tangent_w(w)
    q = np.zeros(layout.PAPER_SIZE)
    q[layout.QCOV:layout.QCOV + 16] = np.eye(4).ravel()
    q[layout.Q_DT], q[layout.Q_R], q[layout.Q_GATE] = 1e-3, 1e-8, 1e9
    q[layout.QPM:] = pm
    filters.paper_predict_w(q, 1.0)
    filters.paper_update_w(q, 0.0, True)
    filters.paper_update_w(q, 0.0, False)
    filters.paper_snapshot(q)
    scenario.warm(pm, s, w, q)
