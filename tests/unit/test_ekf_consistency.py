"""The estimators over many runs and long runs: Monte Carlo consistency, recovery from a wrong
initial temperature, and a covariance that stays symmetric positive definite (the full
scenario matrix: tools/check/estimation_matrix.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from support import REPO

from sma_hil import config, estimation
from sma_hil.control import profiles
from sma_hil.plant import model
from sma_hil.runtime import offline

CFG = config.Config()
STUDIES = REPO / "studies"
P = model.Params.from_config(CFG)
DT = 0.001


def test_wrong_initial_temperature_coupled_recovers_paper_does_not():
    """+15 degC initial error on the default run: during and after the transformation the
    coupled filter's temperature RMS error is under a third of the paper filter's."""
    cfg = CFG.replace(estimator={"x0_error_temp_C": 15.0})
    truth = estimation.simulate_truth(cfg, profiles.voltage_profile(CFG.loop.profile),
                               CFG.loop.duration_s, DT)
    start = int(np.flatnonzero(truth.xi < 1.0)[0])
    assert 3.0 < start * DT < 10.0, "the transformation starts after the initial transient"
    rms = {}
    for kind in ("paper", "coupled"):
        est = estimation.make_estimator(cfg, DT, kind)
        assert est.x[3] == pytest.approx(truth.x[0, 3] + 15.0)
        out = estimation.run_estimator(est, truth.volts, truth.z_rad)
        rms[kind] = math.sqrt(np.mean((out[start:, 3] - truth.x[start:, 3]) ** 2))
    assert rms["coupled"] < rms["paper"] / 3, rms


def _runs(inputs: dict[str, dict], seeds: int, disturbed: bool) -> dict[str, list]:
    out: dict[str, list] = {}
    for name, spec in inputs.items():
        out[name] = [offline.run(offline.Scenario(cfg=CFG, seed=seed, disturbed=disturbed,
                                                    **spec)) for seed in range(seeds)]
    return out


def test_the_shipped_filter_is_not_overconfident_on_the_emulated_rig():
    """The emulator's plant as truth (deterministic, encoder-quantised, a random sub-count zero
    per run), the shipped defaults, exact parameters: for every logged state the squared error
    averaged over runs and time stays within its estimated variance (NEES term <= 1), and so
    does the innovation of every accepted sample (NIS <= 1). The filter's process noise is an
    allowance for a real rig's model errors, so on an exact model it is conservative
    (docs/MODEL.md, "Consistency")."""
    runs = _runs({"switching-step": {"profile": "switching-step", "duration_s": 15.0},
                  "pid 0.3 rad": {"controller": "pid", "reference": "step:theta=0.3",
                                  "duration_s": 15.0},
                  "partial stroke": {"profile": f"csv:path={STUDIES / 'partial_stroke.csv'}",
                                     "duration_s": 15.0}}, 4, disturbed=False)
    for name, results in runs.items():
        terms = np.mean([r.nees_terms.mean(axis=0) for r in results], axis=0)
        nis = np.mean(np.concatenate([r.nis[r.accepted] for r in results]))
        assert np.all(terms < 1.0), (name, terms)
        assert nis < 1.0, (name, nis)
        assert all(r.accepted.all() for r in results), name


def test_the_shipped_filter_follows_the_disturbances_of_its_error_budget():
    """The truth driven by the heat and torque disturbances the filter's process noise
    describes, its initial error drawn from P0: each logged state's NEES term, averaged over
    20 runs and the run, is of order one (between 0.5 and 2; the hysteresis rectifies heat
    noise, which a Gaussian filter cannot represent exactly: docs/MODEL.md)."""
    runs = _runs({"switching-step": {"profile": "switching-step", "duration_s": 15.0}}, 20,
                 disturbed=True)
    terms = np.mean([r.nees_terms.mean(axis=0) for r in runs["switching-step"]], axis=0)
    assert np.all((terms > 0.5) & (terms < 2.0)), terms


def test_covariance_stays_symmetric_positive_definite_over_a_million_steps():
    """Both real filters, 10^6 samples each of 500 s of repeated switching-step cycles at the
    2 kHz loop rate (one model substep per sample, which keeps this test to seconds), with
    every 997th sample missing and every 1009th a 50-count spike."""
    dt = 0.0005
    cycle = profiles.voltage_profile("switching-step:high=9,low=6,t_high=10,t_low=20")
    truth = estimation.simulate_truth(CFG, lambda t: cycle(t % 40.0), 500.0 - dt, dt)
    n = len(truth.z_rad)
    assert n == 1_000_000
    z = truth.z_rad.copy()
    z[997::997] = np.nan
    spikes = np.zeros(n, dtype=bool)
    spikes[500::1009] = True
    spikes &= ~np.isnan(z)
    z[spikes] += 50 * 2 * math.pi / CFG.encoder.counts_per_rev
    for kind in ("paper", "coupled"):
        est = estimation.make_estimator(CFG, dt, kind)
        drive = estimation.Driver(est)
        vs, zs = truth.volts.tolist(), z.tolist()
        smallest = math.inf
        for k in range(n):
            if k:
                drive.predict(vs[k - 1])
            zk = zs[k]
            drive.correct(k, None if zk != zk else zk)
            if k % 1000 == 0 or k == n - 1:
                Pk = est.coordinates()[1]
                assert np.all(np.isfinite(Pk)) and np.array_equal(Pk, Pk.T)
                np.linalg.cholesky(Pk)
                smallest = min(smallest, np.linalg.eigvalsh(Pk)[0])
        assert smallest > 0
        assert est.rejected == np.count_nonzero(spikes), f"{kind}: only the spikes are gated"
        assert abs(est.x[0] - truth.x[-1, 0]) < 1e-3, f"{kind} lost track of the arm"
