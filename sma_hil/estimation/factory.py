"""The estimator a configuration names, with its initial state and noise figures."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from .. import kernel
from ..config import Config
from ..plant import model
from ..plant.model import Params, PlantState
from .base import PA_PER_MPA, Estimator
from .coupled import CoupledEKF
from .paper import PaperEKF

if TYPE_CHECKING:
    from .compiled import CompiledCoupledEKF, CompiledPaperEKF


def filter_initial_state(cfg: Config) -> PlantState:
    """The filter's initial plant state: the plant's, offset by ``cfg.estimator.x0_error_*``
    (the stress follows from the offset angle and temperature)."""
    p, e = Params.from_config(cfg), cfg.estimator
    s = model.initial_state(p)
    theta = s.theta_rad + e.x0_error_theta_rad
    temp = s.temp_C + e.x0_error_temp_C
    return s._replace(theta_rad=theta, omega_rad_s=s.omega_rad_s + e.x0_error_omega_rad_s,
                      sigma_Pa=model.stress_of(p, theta, temp, s.xi), temp_C=temp)


def count_rad(cfg: Config) -> float:
    """One encoder count in rad."""
    return 2.0 * math.pi / cfg.encoder.counts_per_rev


def make_estimator(cfg: Config, dt_s: float, kind: str | None = None,
                   backend: str | None = None) -> Estimator:
    """The estimator ``kind`` (default ``cfg.estimator.kind``) configured by ``cfg``, on
    ``backend`` (``compiled`` or ``python``; default the process's, :mod:`sma_hil.kernel`).

    Its initial state is the plant's initial state plus ``cfg.estimator.x0_error_*``.
    """
    coupled_cls: type[CoupledEKF | CompiledCoupledEKF] = CoupledEKF
    paper_cls: type[PaperEKF | CompiledPaperEKF] = PaperEKF
    if (backend or kernel.backend()) == "compiled":
        from .compiled import CompiledCoupledEKF, CompiledPaperEKF

        coupled_cls, paper_cls = CompiledCoupledEKF, CompiledPaperEKF
    e = cfg.estimator
    kind = e.kind if kind is None else kind
    p = Params.from_config(cfg)
    s = filter_initial_state(cfg)
    quantisation_var = count_rad(cfg) ** 2 / 12.0
    if kind == "paper":
        return paper_cls(p, dt_s, (s.theta_rad, s.omega_rad_s, s.sigma_Pa / PA_PER_MPA,
                                  s.temp_C), e.paper_p0, e.paper_q, e.sigma_v_rad, e.gate_chi2)
    if kind == "coupled":
        return coupled_cls(p, dt_s, s, (e.p0_theta_rad2, e.p0_omega_rad2_s2, e.p0_temp_C2,
                                       e.p0_xi, e.p0_h0_W2_per_m4_C2, quantisation_var),
                          (e.q_theta_rad2_per_s, e.q_omega_rad2_per_s3, e.q_temp_C2_per_s,
                           e.q_h0_W2_per_m4_C2_s), e.q_xi, e.sigma_v_rad,
                          e.bias_length_counts * count_rad(cfg), e.gate_chi2,
                          e.catch_up_after)
    raise ValueError(f"unknown estimator kind {kind!r} (known: paper, coupled)")

