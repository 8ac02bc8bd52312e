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
