"""One offline run: the plant as truth, an estimator and a controller, without a bus.

The fast path of studies: the emulator's plant (:func:`sma_hil.plant.model.step`) with its
encoder's quantisation, and the loop's own :class:`~sma_hil.runtime.cycle.ControlCycle` (the
estimator the configuration names, the profile or the controller on the estimate, the
supervisor's clamp and trips, its heat bound included), sample by sample as the loop runs it:
correct with the new angle, command, predict. The truth may have other parameters than the
estimator (a mis-set convection coefficient, a warmer room) and the estimator may start off
the truth. Each run draws the encoder's sub-count zero offset from its seed (a real encoder's
counts do not line up with the arm's rest angle).

:func:`run` returns per-state errors and the filter's consistency figures (:class:`Result`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import estimation
from ..config import Config
from ..control import Controller, OpenLoop, Pid, make_controller
from ..estimation import Estimator
from ..plant import model
from ..plant.disturbances import Disturbances
from .cycle import ControlCycle

STATES = ("theta_rad", "omega_rad_s", "sigma_MPa", "temp_C")


@dataclass(frozen=True)
class Scenario:
    """What one run is: its input (a voltage ``profile``, or ``controller`` "pid" with a
    ``reference``), the estimator's configuration ``cfg``, the truth's (``truth_cfg``, default
    ``cfg``), the duration and the seed. The estimator's initial error is
    ``cfg.estimator.x0_error_*`` (plus, ``disturbed``, a draw from its P0)."""

    cfg: Config
    duration_s: float
    profile: str = ""
    controller: str = "none"
    reference: str = ""
    truth_cfg: Config | None = None
    estimator: str | None = None
    seed: int = 0
    #: Drive the truth with the heat and torque disturbances the coupled filter's process noise
    #: describes (q_T, q_omega of ``cfg.estimator``), and draw its initial error from P0.
    disturbed: bool = False


@dataclass
class Result:
    """What came out of one run: per-sample arrays (time, truth and estimate in the logged
    coordinates with the estimate's variances and the NEES terms e^2 / var of each, the NEES
    over the estimator's own four coordinates, NIS, whether the sample was accepted) and the
    run's counts."""

    t_s: np.ndarray
    truth: np.ndarray
    estimate: np.ndarray
    variance: np.ndarray
    nees: np.ndarray
    nees_terms: np.ndarray
    nis: np.ndarray
    accepted: np.ndarray
    volts: np.ndarray
    reference: np.ndarray
    trip: str | None
    longest_rejected_run: int
    catch_ups: int

    def rms(self, start: int = 0) -> np.ndarray:
        """RMS error per state (rad, rad/s, MPa, degC) from sample ``start``."""
        err = self.estimate[start:] - self.truth[start:]
        return np.sqrt(np.mean(err * err, axis=0))

    def figures(self) -> dict[str, Any]:
        """The run's summary figures, plain floats and ints (a row of a study's table)."""
        rms = self.rms()
        out: dict[str, Any] = {f"rms_{name}": float(v) for name, v in zip(STATES, rms,
                                                                          strict=True)}
        out["nees_mean"] = float(np.mean(self.nees))
        out["nees_median"] = float(np.median(self.nees))
        for name, v in zip(STATES, np.mean(self.nees_terms, axis=0), strict=True):
            out[f"nees_{name}"] = float(v)
        nis = self.nis[self.accepted]
        out["nis_mean"] = float(np.mean(nis)) if nis.size else math.nan
        out["rejected"] = int(np.count_nonzero(~self.accepted))
        out["longest_rejected_run"] = self.longest_rejected_run
        out["catch_ups"] = self.catch_ups
        out["trip"] = self.trip or ""
        track = self.reference - self.truth[:, 0]
        out["rms_tracking_rad"] = (float(np.sqrt(np.nanmean(track * track)))
                                   if np.any(np.isfinite(track)) else math.nan)
        return out


def run(sc: Scenario) -> Result:
    """Simulate the scenario; the estimator runs on the quantised angle at every sample."""
    cfg = sc.cfg
    truth_cfg = sc.truth_cfg or cfg
    dt = 1.0 / cfg.loop.rate_Hz
    n = int(round(sc.duration_s / dt)) + 1
    p_truth = model.Params.from_config(truth_cfg)
    rng = np.random.default_rng(sc.seed)
    count = 2.0 * math.pi / truth_cfg.encoder.counts_per_rev
    zero = float(rng.uniform(-0.5, 0.5)) * count
    e = cfg.estimator
    noise = Disturbances.none(n)
    if sc.disturbed:
        x0 = rng.standard_normal(3) * np.sqrt([e.p0_theta_rad2, e.p0_omega_rad2_s2, e.p0_temp_C2])
        cfg = cfg.replace(estimator={"x0_error_theta_rad": e.x0_error_theta_rad + x0[0],
                                     "x0_error_omega_rad_s": e.x0_error_omega_rad_s + x0[1],
                                     "x0_error_temp_C": e.x0_error_temp_C + x0[2]})
        noise = Disturbances.draw(p_truth, e.q_temp_C2_per_s, e.q_omega_rad2_per_s3, dt, n, rng)
    est = estimation.make_estimator(cfg, dt, sc.estimator)
    ctl = make_controller(cfg, dt, profile=sc.profile or None, controller=sc.controller,
                          reference=sc.reference or None)
    ctl.reset()
    cycle = ControlCycle.from_config(cfg, est, ctl, dt)
    if _compiled(est, ctl):
        return _run_compiled(cfg, p_truth, est, ctl, cycle, n, dt, count, zero, noise)
    s = model.initial_state(p_truth)
    truth = np.empty((n, 4))
    estimate = np.empty((n, 4))
    variance = np.empty((n, 4))
    nees = np.empty(n)
    nis = np.empty(n)
    accepted = np.empty(n, dtype=bool)
    volts_out = np.empty(n)
    ref = np.empty(n)
    longest = run_length = 0
    for k in range(n):
        t = k * dt
        z = round((s.theta_rad + zero) / count) * count - zero
        volts = cycle.control(k, z)
        ok, snap = cycle.accepted, cycle.snapshot
        run_length = 0 if ok else run_length + 1
        longest = max(longest, run_length)
        truth[k] = (s.theta_rad, s.omega_rad_s, s.sigma_Pa / estimation.PA_PER_MPA, s.temp_C)
        estimate[k] = snap[:4]
        variance[k] = snap[4:8]
        y, cov = est.coordinates()
        e = y - est.truth_coordinates(s)
        nees[k] = e @ np.linalg.solve(cov, e)
        nis[k] = est.nis
        accepted[k] = ok
        volts_out[k] = volts
        ref[k] = ctl.reference(t)
        s = noise.step(p_truth, s, k, volts, dt)
        cycle.predict(volts)
    err = estimate - truth
    return Result(np.arange(n) * dt, truth, estimate, variance, nees, err * err / variance, nis,
                  accepted, volts_out, ref, cycle.safety.tripped, longest, est.catch_ups)


def _compiled(est: Estimator, ctl: Controller) -> bool:
    """True when the run can go to the kernel whole: a compiled filter and a controller the
    kernel has (a voltage profile or the PID)."""
    from ..estimation import compiled

    return (isinstance(est, compiled.CompiledCoupledEKF | compiled.CompiledPaperEKF)
            and type(ctl) in (OpenLoop, Pid))


def _run_compiled(cfg: Config, p_truth: model.Params, est: Estimator, ctl: Controller,
                  cycle: ControlCycle, n: int, dt: float, count: float, zero: float,
                  noise: Disturbances) -> Result:
    """:func:`run` in one call of the kernel (:func:`sma_hil.kernel.scenario.run`)."""
    from ..estimation import compiled
    from ..kernel import layout
    from ..kernel import scenario as ks

    t = (np.arange(n) * dt).tolist()
    ref = np.array([ctl.reference(tk) for tk in t])
    if isinstance(ctl, Pid):
        settings = (ks.PID, ctl.kp, ctl.ki, ctl.kd, ctl.feedforward_V, ctl.V_max_V)
        profile = np.zeros(n)
    else:
        settings = (ks.OPEN_LOOP, 0.0, 0.0, 0.0, 0.0, 0.0)
        profile = np.array([ctl.output(tk, math.nan, math.nan) for tk in t])
    safety = cycle.safety
    sup = np.array([safety.V_max_V, safety.T_max_C, float(safety.fail_limit),
                    1.0 if safety.heat is not None else 0.0])
    assert isinstance(est, compiled.CompiledCoupledEKF | compiled.CompiledPaperEKF)
    kind = ks.COUPLED if isinstance(est, compiled.CompiledCoupledEKF) else ks.PAPER
    W = est.workspace
    pm_est = W[layout.CPM:] if kind == ks.COUPLED else W[layout.QPM:]
    truth, estimate, variance = np.empty((n, 4)), np.empty((n, 4)), np.empty((n, 4))
    nees, nis, volts = np.empty(n), np.empty(n), np.empty(n)
    accepted = np.empty(n, dtype=bool)
    trip, longest = ks.run(layout.pack_params(p_truth),
                           layout.pack_state(model.initial_state(p_truth)), pm_est, kind, W,
                           np.array(settings, dtype=float), sup, dt, count, zero, profile, ref,
                           np.array(noise.heat_W_per_m), np.array(noise.kick_rad_s), truth,
                           estimate, variance, nees, nis, accepted, volts)
    err = estimate - truth
    return Result(np.arange(n) * dt, truth, estimate, variance, nees, err * err / variance, nis,
                  accepted, volts, ref, ks.TRIPS[trip] or None, int(longest), est.catch_ups)
