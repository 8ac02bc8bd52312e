"""Simulated truth for estimation studies and tests: the plant from its initial state, the
angle measured like the encoder, with the heat and torque disturbances the coupled filter's
process noise describes (:mod:`sma_hil.plant.disturbances`)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from ..config import Config
from ..plant import model
from ..plant.disturbances import Disturbances
from ..plant.model import Params, PlantState
from .base import PA_PER_MPA


def quantise_angle(theta_rad: float, counts_per_rev: int) -> float:
    """The angle an encoder of ``counts_per_rev`` reports: the nearest whole count, in rad."""
    step = 2.0 * math.pi / counts_per_rev
    return round(theta_rad / step) * step


class Truth(NamedTuple):
    """A simulated run: per sample k the time, the voltage applied over [t_k, t_k+1), the true
    state in filter units (theta_rad, omega_rad_s, sigma_MPa, temp_C), xi and the measured
    angle (nan where the sample is missing)."""

    t_s: np.ndarray
    volts: np.ndarray
    x: np.ndarray
    xi: np.ndarray
    z_rad: np.ndarray


def simulate_truth(cfg: Config, voltage: Callable[[float], float], duration_s: float,
                   dt_s: float, *, quantise: bool = True, sigma_v_rad: float = 0.0,
                   disturbance: tuple[float, float] | None = None,
                   rng: np.random.Generator | None = None,
                   start: PlantState | None = None) -> Truth:
    """Truth for studies and tests: :func:`sma_hil.plant.model.step` from ``start`` (default the
    plant's initial state), the angle measured like the encoder (``quantise``) plus Gaussian
    noise of ``sigma_v_rad``. ``disturbance`` (q_T in degC^2/s, q_omega in rad^2/s^3) drives
    the plant with white heat and torque disturbances of those spectral densities: the heat as
    a random power over each sample (so the transformation follows it by the memory rule), the
    torque as a random change of the rate. ``rng`` is needed for either noise.
    """
    p = Params.from_config(cfg)
    n = int(round(duration_s / dt_s)) + 1
    s = model.initial_state(p) if start is None else start
    t = np.arange(n) * dt_s
    volts = [voltage(tk) for tk in t.tolist()]
    noise = Disturbances.none(n)
    if disturbance is not None:
        if rng is None:
            raise ValueError("simulate_truth: disturbances need rng")
        q_T, q_omega = disturbance
        noise = Disturbances.draw(p, q_T, q_omega, dt_s, n, rng)
    rows = []
    for k in range(n):
        rows.append((s.theta_rad, s.omega_rad_s, s.sigma_Pa / PA_PER_MPA, s.temp_C, s.xi))
        s = noise.step(p, s, k, volts[k], dt_s)
    table = np.array(rows)
    x = table[:, :4]
    z = x[:, 0].copy()
    if quantise:
        counts = cfg.encoder.counts_per_rev
        z = np.array([quantise_angle(v, counts) for v in z.tolist()])
    if sigma_v_rad > 0:
        if rng is None:
            raise ValueError("simulate_truth: measurement noise needs rng")
        z = z + rng.normal(0.0, sigma_v_rad, n)
    return Truth(t, np.array(volts), x, table[:, 4].copy(), z)

