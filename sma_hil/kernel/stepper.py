"""The plant as a stepper, on either backend: what the emulator's firmware integrates as
truth (:class:`ReferencePlant` on :func:`sma_hil.plant.model.step`, :class:`CompiledPlant`
on the kernel) behind one surface: ``step(volts, dt_s)``, ``values()`` (the five physical
values, each sample) and ``state`` (the full state with its memory, when asked)."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from ..plant import model
from ..plant.model import Params, PlantState
from . import layout


class TrueState(NamedTuple):
    """The plant's physical values at a sample: SI, temperature in degC."""

    theta_rad: float
    omega_rad_s: float
    sigma_Pa: float
    temp_C: float
    xi: float


class ReferencePlant:
    """The plant on the Python reference."""

    def __init__(self, p: Params, state: PlantState) -> None:
        self._p, self.state = p, state

    def step(self, volts: float, dt_s: float) -> None:
        """One sample of ``dt_s`` seconds at the effective voltage ``volts``."""
        self.state = model.step(self._p, self.state, volts, dt_s)

    def values(self) -> TrueState:
        """The physical values now."""
        s = self.state
        return TrueState(s.theta_rad, s.omega_rad_s, s.sigma_Pa, s.temp_C, s.xi)


class CompiledPlant:
    """The plant on the kernel (:func:`sma_hil.kernel.plant.plant_step`), its state one
    array."""

    def __init__(self, p: Params, state: PlantState) -> None:
        from .plant import plant_step

        self._pm = layout.pack_params(p)
        self._s = layout.pack_state(state)
        self._values = self._s[:5]
        self._step = plant_step

    def step(self, volts: float, dt_s: float) -> None:
        """One sample of ``dt_s`` seconds at the effective voltage ``volts``."""
        self._step(self._pm, self._s, float(volts), float(dt_s))

    def values(self) -> TrueState:
        """The physical values now."""
        return TrueState(*self._values.tolist())

    @property
    def state(self) -> PlantState:
        """The full state, its memory included (built from the array)."""
        return layout.unpack_state(self._s)


def make_plant(p: Params, state: PlantState | None = None,
               backend: str | None = None) -> ReferencePlant | CompiledPlant:
    """The plant from ``state`` (default its initial state) on ``backend`` (default the
    process's, :func:`sma_hil.kernel.backend`)."""
    from . import backend as process_backend

    start = model.initial_state(p) if state is None else state
    if (backend or process_backend()) == "compiled":
        return CompiledPlant(p, start)
    return ReferencePlant(p, start)


def simulate(p: Params, voltage: Callable[[float], float], duration_s: float, dt_s: float,
             backend: str | None = None) -> np.ndarray:
    """:func:`sma_hil.plant.model.simulate` (the same rows) on ``backend`` (default the
    process's)."""
    from . import backend as process_backend

    if (backend or process_backend()) != "compiled":
        return model.simulate(p, voltage, duration_s, dt_s)
    from .plant import simulate_rows

    n = int(round(duration_s / dt_s)) + 1
    volts = np.array([min(voltage(k * dt_s), p.V_supply_V) for k in range(n)])
    out = np.empty((n, len(model.SIM_COLUMNS)))
    simulate_rows(layout.pack_params(p), layout.pack_state(model.initial_state(p)), volts,
                  float(dt_s), out)
    return out
