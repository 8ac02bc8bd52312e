"""The estimators over many runs and long runs: Monte Carlo consistency, recovery from a wrong
initial temperature, and a covariance that stays symmetric positive definite."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from sma_hil import config, ekf, model, profiles

CFG = config.Config()
P = model.Params.from_config(CFG)
DT = 0.001


def test_wrong_initial_temperature_coupled_recovers_paper_does_not():
    """+15 degC initial error on the default run: during and after the transformation the
    coupled filter's temperature RMS error is under a third of the paper filter's."""
    cfg = CFG.replace(estimator={"x0_error_temp_C": 15.0})
    truth = ekf.simulate_truth(cfg, profiles.voltage_profile(CFG.loop.profile),
                               CFG.loop.duration_s, DT)
    start = int(np.flatnonzero(truth.xi < 1.0)[0])
    assert 3.0 < start * DT < 10.0, "the transformation starts after the initial transient"
    rms = {}
    for kind in ("paper", "coupled"):
        est = ekf.make_estimator(cfg, DT, kind)
        assert est.x[3] == pytest.approx(truth.x[0, 3] + 15.0)
        out = ekf.run_estimator(est, truth.volts, truth.z_rad)
        rms[kind] = math.sqrt(np.mean((out[start:, 3] - truth.x[start:, 3]) ** 2))
    assert rms["coupled"] < rms["paper"] / 3, rms


#: The Monte Carlo scenario: the default switching-step run from 5.0 s (xi = 0.91, heating at
#: 9 V) for 1.8 s, through the heating transformation to xi = 0.11. Process noise small enough
#: that it does not reverse the transformation within a sample (the branch kinks are one-sided).
MC_START_S, MC_DURATION_S, MC_RUNS = 5.0, 1.8, 50
MC_Q = (1e-9, 1e-3, 0.1, 1e-4)  # rad^2/s, rad^2/s^3, MPa^2/s, degC^2/s
MC_P0 = (1e-8, 1e-4, 1e-2, 1e-4)  # rad^2, rad^2/s^2, MPa^2, degC^2


def test_monte_carlo_nees_and_nis_are_consistent():
    """Truth simulated with the filter's own noise model (white process noise of diag(q) dt
    after every sample, Gaussian measurement noise sigma_v, initial error drawn from P0): the
    run-averaged NEES (4 states) and NIS (1 measurement) lie inside the two-sided 95%
    chi-square bounds, on average over the run and at >= 90% of its samples."""
    sigma_v = CFG.estimator.sigma_v_rad
    switching = profiles.voltage_profile("switching-step")
    s0 = model.initial_state(P)
    for k in range(int(round(MC_START_S / DT))):
        s0 = model.step(P, s0, switching(k * DT), DT)
    assert 0.85 < s0.xi < 0.95 and s0.memory.direction == 1
    rng = np.random.default_rng(20040517)
    n = int(round(MC_DURATION_S / DT)) + 1
    nees = np.empty((MC_RUNS, n))
    nis = np.empty((MC_RUNS, n))
    for r in range(MC_RUNS):
        truth = ekf.simulate_truth(CFG, lambda t: 9.0, MC_DURATION_S, DT, quantise=False,
                                   sigma_v_rad=sigma_v, q_per_s=MC_Q, rng=rng, start=s0)
        x0 = truth.x[0] + rng.standard_normal(4) * np.sqrt(MC_P0)
        start = s0._replace(theta_rad=x0[0], omega_rad_s=x0[1], sigma_Pa=x0[2] * 1e6,
                            temp_C=x0[3])
        est = ekf.CoupledEKF(P, DT, start, MC_P0, MC_Q, sigma_v, gate_chi2=math.inf)
        for k in range(n):
            if k:
                est.predict(float(truth.volts[k - 1]))
            assert est.update(float(truth.z_rad[k]))
            nis[r, k] = est.nis
            e = est.x - truth.x[k]
            nees[r, k] = e @ np.linalg.solve(est.P, e)
    assert truth.xi[-1] < 0.2, "the scenario crosses the transformation"
    for values, dim in ((nees, 4), (nis, 1)):
        lo, hi = chi2.ppf([0.025, 0.975], dim * MC_RUNS) / MC_RUNS
        mean = values.mean(axis=0)
        assert lo < mean.mean() < hi, (dim, mean.mean(), lo, hi)
        assert np.mean((mean > lo) & (mean < hi)) >= 0.9, (dim, np.mean((mean > lo) & (mean < hi)))


def test_covariance_stays_symmetric_positive_definite_over_a_million_steps():
    """Both real filters, 10^6 samples each of 500 s of repeated switching-step cycles at the
    2 kHz loop rate (one model substep per sample, which keeps this test to seconds), with
    every 997th sample missing and every 1009th a 50-count spike."""
    dt = 0.0005
    cycle = profiles.voltage_profile("switching-step:high=9,low=6,t_high=10,t_low=20")
    truth = ekf.simulate_truth(CFG, lambda t: cycle(t % 40.0), 500.0 - dt, dt)
    n = len(truth.z_rad)
    assert n == 1_000_000
    z = truth.z_rad.copy()
    z[997::997] = np.nan
    spikes = np.zeros(n, dtype=bool)
    spikes[500::1009] = True
    spikes &= ~np.isnan(z)
    z[spikes] += 50 * 2 * math.pi / CFG.encoder.counts_per_rev
    for kind in ("paper", "coupled"):
        est = ekf.make_estimator(CFG, dt, kind)
        vs, zs = truth.volts.tolist(), z.tolist()
        est.update(zs[0])
        smallest = math.inf
        for k in range(1, n):
            est.predict(vs[k - 1])
            zk = zs[k]
            est.update(None if zk != zk else zk)
            if k % 1000 == 0 or k == n - 1:
                Pk = est.P
                assert np.all(np.isfinite(Pk)) and np.array_equal(Pk, Pk.T)
                np.linalg.cholesky(Pk)
                smallest = min(smallest, np.linalg.eigvalsh(Pk)[0])
        assert smallest > 0
        assert est.rejected == np.count_nonzero(spikes), f"{kind}: only the spikes are gated"
        assert abs(est.x[0] - truth.x[-1, 0]) < 1e-3, f"{kind} lost track of the arm"
