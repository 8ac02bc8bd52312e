"""The controller's interface: what voltage to command, from the time and the state estimate.

One small surface (:class:`Controller`: ``reset``, ``output``, ``reference``) with
interchangeable back ends, so the loop never knows which one runs. Outputs are volts; the
safety supervisor (:mod:`sma_hil.control.safety`) clamps them independently.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

from .profiles import Profile


class Controller(ABC):
    """Maps (time, estimate) to a wire voltage; called once per control cycle."""

    name: str

    @abstractmethod
    def output(self, t_s: float, theta_rad: float, omega_rad_s: float) -> float:
        """Volts to command at rig time ``t_s`` given the estimated angle and rate."""

    def reset(self) -> None:  # noqa: B027 - optional hook: stateless controllers need nothing
        """Forget internal state (integrators) before a run."""

    def reference(self, t_s: float) -> float:
        """The angle reference at ``t_s`` (nan for open loop)."""
        return math.nan


class OpenLoop(Controller):
    """A voltage profile, independent of the state."""

    name = "open-loop"

    def __init__(self, profile: Profile) -> None:
        self.profile = profile

    def output(self, t_s: float, theta_rad: float, omega_rad_s: float) -> float:
        return self.profile(t_s)

