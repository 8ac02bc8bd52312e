"""The estimators against finite differences, independent matrix algebra and their own contracts
(docs/MODEL.md, the filters)."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from sma_hil import config, estimation
from sma_hil.control import profiles
from sma_hil.plant import model

CFG = config.Config()
P = model.Params.from_config(CFG)
DT = 0.001
COUNT_RAD = 2 * math.pi / CFG.encoder.counts_per_rev
FD_STEPS = np.array([1e-6, 1e-4, 1e-3, 1e-3])  # rad, rad/s, MPa, degC


def _state_at(volts, t_s: float) -> model.PlantState:
    s = model.initial_state(P)
    for k in range(int(round(t_s / DT))):
        s = model.step(P, s, volts(k * DT), DT)
    return s


def _x_of(s: model.PlantState) -> np.ndarray:
    return np.array([s.theta_rad, s.omega_rad_s, s.sigma_Pa * 1e-6, s.temp_C])


def _column_errors(jac: np.ndarray, fd: np.ndarray) -> np.ndarray:
    """Relative error per column; a column that is zero by finite differences must be zero."""
    out = []
    for j in range(4):
        scale = np.linalg.norm(fd[:, j])
        err = np.linalg.norm(jac[:, j] - fd[:, j])
        out.append(err / scale if scale > 0 else err)
    return np.array(out)


@pytest.fixture(scope="module")
def default_run() -> estimation.Truth:
    """The default run: switching-step, 30 s at 1 kHz, encoder-quantised angle."""
    return estimation.simulate_truth(CFG, profiles.voltage_profile(CFG.loop.profile),
                              CFG.loop.duration_s, 1.0 / CFG.loop.rate_Hz)


# --- Jacobians against central finite differences of each filter's own f ---------------------

@pytest.mark.parametrize("x,theta_older,accel,volts", [
    ((-0.70, 0.30, 120.0, 70.0), -0.7003, 2.0, 9.0),
    ((0.40, -0.20, 160.0, 95.0), 0.4002, -5.0, 0.0),
    ((-0.785, 0.0, 98.1, 20.0), -0.785, 0.0, 6.0),
])
def test_paper_jacobian_matches_central_differences(x, theta_older, accel, volts):
    x = np.array(x)

    def f(v: np.ndarray) -> np.ndarray:
        return np.array(estimation.paper_transition(P, DT, tuple(v), theta_older, accel, volts)[0])

    fd = np.column_stack([(f(x + e) - f(x - e)) / (2 * e[j])
                          for j, e in enumerate(np.diag(FD_STEPS))])
    A = np.array(estimation.paper_transition(P, DT, tuple(x), theta_older, accel, volts)[1])
    assert np.all(_column_errors(A, fd) < 1e-5), _column_errors(A, fd)
    # the paper's structure: A21 = 1/dt, A32 = c / (r_p A_w) in MPa, temperature decoupled
    assert A[1, 0] == pytest.approx(1 / DT)
    assert A[2, 1] == pytest.approx(CFG.arm.c_N_m_s_per_rad / (P.r_p_m * P.A_w_m2) * 1e-6)
    assert np.all(A[3, :3] == 0) and np.all(A[:3, 3] == 0)


# --- the filters' covariance arithmetic against independent matrix algebra -------------------

def _predicted(est: estimation.CoupledEKF, y: np.ndarray, volts: float) -> np.ndarray:
    """The coupled filter's mean prediction from its coordinates y (a copy of the filter set
    to y, the memory kept)."""
    e = copy.deepcopy(est)
    e.set_coordinates(tuple(y))
    e.predict(volts)
    return e.full_state()[0]


def test_paper_predict_and_update_match_the_textbook_equations():
    """P- = A P A^T + Q and the Joseph-form update, x+ = x- + K (z - theta-), from numpy."""
    e = CFG.estimator
    est = estimation.make_estimator(CFG, DT, "paper")
    q, R = np.full(4, e.paper_q), e.sigma_v_rad ** 2
    H = np.array([[1.0, 0.0, 0.0, 0.0]])
    profile = profiles.voltage_profile("switching-step")
    rng = np.random.default_rng(3)
    s = model.initial_state(P)
    for k in range(1, 8001):
        volts = profile((k - 1) * DT)
        s = model.step(P, s, volts, DT)
        A = np.array(estimation.paper_transition(P, DT, tuple(est.x), 0.0, 0.0, volts)[1])
        P_post = est.P
        est.predict(volts)
        prior_x, prior_P = est.x, est.P
        assert np.allclose(prior_P, A @ P_post @ A.T + np.diag(q), rtol=1e-9,
                           atol=1e-12 * np.abs(prior_P).max())
        z = s.theta_rad + rng.normal(0.0, e.sigma_v_rad)
        assert est.update(z)
        K = prior_P @ H.T / (prior_P[0, 0] + R)
        IKH = np.eye(4) - K @ H
        y = z - prior_x[0]
        assert est.innovation_rad == pytest.approx(y, rel=1e-12, abs=1e-18)
        assert est.nis == pytest.approx(y * y / (prior_P[0, 0] + R), rel=1e-12)
        assert np.allclose(est.x, prior_x + K[:, 0] * y, rtol=1e-12, atol=1e-12)
        joseph = IKH @ prior_P @ IKH.T + R * K @ K.T
        assert np.allclose(est.P, joseph, rtol=1e-8, atol=1e-12 * np.abs(joseph).max())


@pytest.mark.parametrize("noise", ["small", "shipped"])
@pytest.mark.parametrize("t_s,volts", [(3.0, 9.0), (6.0, 9.0), (23.5, 0.0), (12.0, 6.0)])
def test_coupled_predict_and_update_match_the_textbook_equations(t_s, volts, noise):
    """In all six coordinates: P- = F P F^T + Q with F the finite-difference Jacobian of the
    filter's own mean prediction (below a band, in the heating and cooling bands, on a flat
    branch), Q from the configuration; then the Joseph-form update for z = theta + bias.
    With the temperature's initial and process variances at 1e-6 and at their shipped
    values."""
    cfg = CFG if noise == "shipped" else \
        CFG.replace(estimator={"p0_temp_C2": 1e-6, "q_temp_C2_per_s": 1e-6})
    e = cfg.estimator
    est = estimation.make_estimator(cfg, DT)
    switching = profiles.voltage_profile("switching-step")
    s = model.initial_state(P)
    for k in range(int(round(t_s / DT))):
        est.update(estimation.quantise_angle(s.theta_rad, CFG.encoder.counts_per_rev))
        volts_k = switching(k * DT)
        s = model.step(P, s, volts_k, DT)
        est.predict(volts_k)
    y0, P0 = est.full_state()
    xi0 = est.plant_state.xi
    steps = np.array([1e-8, 1e-5, 1e-5, 1e-7, 1e-4, 1e-8])
    F = np.column_stack([(_predicted(est, y0 + h, volts) - _predicted(est, y0 - h, volts))
                         / (2 * h[j]) for j, h in enumerate(np.diag(steps))])
    est.predict(volts)
    y1, P1 = est.full_state()
    # the quantisation error's decay is scheduled by the rate estimate, not linearised in it
    phi = math.exp(-abs(y0[1] + y1[1]) * 0.5 * DT / COUNT_RAD)
    assert y1[5] == pytest.approx(phi * y0[5], rel=1e-12)
    F[5] = 0.0
    F[5, 5] = phi
    Q = np.diag([e.q_theta_rad2_per_s * DT, e.q_omega_rad2_per_s3 * DT, e.q_temp_C2_per_s * DT,
                 e.q_xi * abs(est.plant_state.xi - xi0), e.q_h0_W2_per_m4_C2_s * DT,
                 (1 - phi * phi) * COUNT_RAD ** 2 / 12])
    expected = F @ P0 @ F.T + Q
    scale = np.sqrt(np.outer(np.diag(expected), np.diag(expected)))
    assert np.all(np.abs(P1 - expected) / scale < 1e-3), np.abs(P1 - expected) / scale
    z = estimation.quantise_angle(model.step(P, s, volts, DT).theta_rad, CFG.encoder.counts_per_rev)
    H = np.array([[1.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
    R = e.sigma_v_rad ** 2
    assert est.update(z)
    S = (H @ P1 @ H.T)[0, 0] + R
    K = P1 @ H.T / S
    inn = z - y1[0] - y1[5]
    assert est.innovation_rad == pytest.approx(inn, rel=1e-9, abs=1e-15)
    assert est.nis == pytest.approx(inn * inn / S, rel=1e-9)
    IKH = np.eye(6) - K @ H
    y2, P2 = est.full_state()
    assert np.allclose(y2, y1 + K[:, 0] * inn, rtol=1e-9, atol=1e-12)
    joseph = IKH @ P1 @ IKH.T + R * K @ K.T
    assert np.allclose(P2, joseph, rtol=1e-7, atol=1e-12 * np.abs(joseph).max())
    assert np.array_equal(P2, P2.T) and np.all(np.linalg.eigvalsh(P2) > 0)


# --- what the filters' structure implies ------------------------------------------------------

def test_paper_filter_never_corrects_temperature(default_run):
    """Its A decouples temperature and P0 is diagonal, so the temperature gain is exactly 0:
    the estimate is the heat equation run open loop from the initial temperature."""
    est = estimation.make_estimator(CFG, DT, "paper")
    temp = CFG.plant.temp0_C
    for k, z in enumerate(default_run.z_rad.tolist()):
        if k:
            volts = float(default_run.volts[k - 1])
            est.predict(volts)
            temp += DT * model.temp_rate(P, temp, model.joule_power(P, volts))
        before = est.x[3]
        assert est.update(z)
        assert est.x[3] == before
        assert est.P[0, 3] == 0.0 and est.P[3, 0] == 0.0
        assert est.x[3] == pytest.approx(temp, rel=1e-12)


@pytest.mark.parametrize("error_C", [15.0, -10.0])
def test_coupled_filter_corrects_temperature_from_the_angle(default_run, error_C):
    """Started off the truth by the estimation matrix's initial errors, the coupled filter's
    temperature converges to the truth through the angle alone: over the first 8 s its RMS
    error is under a third of the same filter's without corrections (the matrix's claim
    against the paper filter), under 0.5 degC over the last 4 of them, and every sample's
    correction moves the temperature."""
    cfg = CFG.replace(estimator={"x0_error_temp_C": error_C})
    n = 8000
    errors = {}
    for corrected in (True, False):
        est = estimation.make_estimator(cfg, DT, "coupled")
        moves, err = [], []
        for k, z in enumerate(default_run.z_rad[:n].tolist()):
            if k:
                est.predict(float(default_run.volts[k - 1]))
            before = est.x[3]
            if corrected:
                assert est.update(z)
                moves.append(abs(est.x[3] - before))
            err.append(est.x[3] - default_run.x[k, 3])
        errors[corrected] = np.array(err)
        if corrected:
            assert est.P[0, 3] != 0.0
            assert max(moves) > 1e-3 and np.count_nonzero(moves) > 0.9 * len(moves)
    assert abs(errors[True][0]) == pytest.approx(abs(error_C), abs=0.5)
    rms = {c: float(np.sqrt(np.mean(e ** 2))) for c, e in errors.items()}
    assert rms[True] < rms[False] / 3, rms
    assert np.sqrt(np.mean(errors[True][n // 2:] ** 2)) < 0.5
    assert abs(errors[True][-1]) < 0.05 * abs(error_C) + 0.2


# --- missing samples and gating -----------------------------------------------------------------

def _settled(kind: str, steps: int = 3000) -> tuple[estimation.Estimator, model.PlantState]:
    """A filter run on the arm at rest, heated at 4 V (below the transformation)."""
    est = estimation.make_estimator(CFG, DT, kind)
    s = model.initial_state(P)
    for _ in range(steps):
        s = model.step(P, s, 4.0, DT)
        est.predict(4.0)
        est.update(estimation.quantise_angle(s.theta_rad, CFG.encoder.counts_per_rev))
    return est, s


@pytest.mark.parametrize("kind", ["paper", "coupled"])
def test_missing_samples_grow_the_covariance(kind):
    est, s = _settled(kind)
    rejected = est.rejected
    variances = [np.diag(est.P)]
    for _ in range(20):
        est.predict(4.0)
        assert est.update(None) is False
        assert math.isnan(est.innovation_rad) and math.isnan(est.nis)
        variances.append(np.diag(est.P))
    growth = np.diff(np.array(variances)[:, 0])
    assert np.all(growth > 0), "the angle variance must grow at every predict-only step"
    assert np.all(np.linalg.eigvalsh(est.P) > 0)
    assert est.rejected == rejected, "a missing sample is not a rejected one"
    s = model.step(P, s, 4.0, DT)
    est.predict(4.0)
    grown = est.P[0, 0]
    assert est.update(estimation.quantise_angle(s.theta_rad, CFG.encoder.counts_per_rev))
    assert est.P[0, 0] < grown


@pytest.mark.parametrize("kind", ["paper", "coupled"])
def test_a_spike_of_50_counts_is_gated_out(kind):
    est, s = _settled(kind)
    twin, _ = _settled(kind)
    s = model.step(P, s, 4.0, DT)
    for f in (est, twin):
        f.predict(4.0)
    x_before, P_before, rejected = est.x, est.P, est.rejected
    # the measurement the filter predicts: the angle, plus the coupled filter's quantisation
    # error estimate
    expected = x_before[0] + (est.full_state()[0][5] if kind == "coupled" else 0.0)
    spike = estimation.quantise_angle(s.theta_rad, CFG.encoder.counts_per_rev) + 50 * COUNT_RAD
    assert est.update(spike) is False
    assert est.rejected == rejected + 1 and est.catch_ups == 0
    assert est.nis > CFG.estimator.gate_chi2
    assert est.innovation_rad == pytest.approx(spike - expected)
    assert np.array_equal(est.x, x_before) and np.array_equal(est.P, P_before)
    twin.update(None)
    for _ in range(200):  # afterwards it runs exactly as if the sample had been missing
        s = model.step(P, s, 4.0, DT)
        z = estimation.quantise_angle(s.theta_rad, CFG.encoder.counts_per_rev)
        for f in (est, twin):
            f.predict(4.0)
            assert f.update(z)
    assert np.array_equal(est.x, twin.x) and np.array_equal(est.P, twin.P)


@pytest.mark.parametrize("kind", ["paper", "coupled"])
def test_non_finite_angle_is_rejected(kind):
    est, _ = _settled(kind, steps=10)
    x_before = est.x
    est.predict(4.0)
    prior = est.x
    assert est.update(math.nan) is False
    assert np.array_equal(est.x, prior) and not np.array_equal(prior, x_before)


def test_driver_makes_the_loops_calls_in_order():
    """The one order (estimation.Driver): from the prior of sample 0, a first sample at 2 is reached
    by predict-only steps at 0 V; a missing angle is an update(None); missing samples are
    predict-only steps at the voltage in force; ``also`` steps with every prediction."""
    calls: list[tuple[str, float | None]] = []

    class Recording:
        def update(self, theta_rad: float | None) -> bool:
            calls.append(("update", theta_rad))
            return theta_rad is not None

        def predict(self, volts: float) -> None:
            calls.append(("predict", volts))

    heat: list[float] = []
    drive = estimation.Driver(Recording(), heat.append)
    assert drive.correct(2, 0.1)
    drive.predict(5.0)
    assert not drive.correct(3, None)
    drive.predict(6.0)
    assert drive.correct(6, 0.3)
    none, at_0, at_6 = ("update", None), ("predict", 0.0), ("predict", 6.0)
    assert calls == [none, at_0, none, at_0, ("update", 0.1), ("predict", 5.0), none, at_6,
                     none, at_6, none, at_6, ("update", 0.3)]
    assert heat == [0.0, 0.0, 5.0, 6.0, 6.0, 6.0]
    assert (drive.seq, drive.volts) == (6, 6.0)


@pytest.mark.parametrize("kind", ["paper", "coupled"])
def test_skipped_samples_and_missing_angles_are_the_same_predict_only_steps(kind):
    """The loop's and replay's form (samples absent from the sequence) and run_estimator's
    (nan angles) give the same estimates to the bit, a late first sample and a gated spike
    included."""
    truth = estimation.simulate_truth(CFG, lambda t: 0.0 if t < 0.0025 else 7.0, 0.2, DT)
    z = truth.z_rad.copy()
    z[:3] = np.nan
    z[50:60] = np.nan
    z[120] += 50 * COUNT_RAD
    est = estimation.make_estimator(CFG, DT, kind)
    out = estimation.run_estimator(est, truth.volts, z)
    twin = estimation.make_estimator(CFG, DT, kind)
    drive = estimation.Driver(twin)
    present = np.flatnonzero(np.isfinite(z))
    verdicts = []
    for k in present.tolist():
        verdicts.append(drive.correct(k, float(z[k])))
        assert twin.snapshot() == tuple(out[k].tolist())
        drive.predict(float(truth.volts[k]))
    assert verdicts.count(False) == est.rejected == twin.rejected == 1


# --- convergence from a wrong initial state (the paper's figure 10) ---------------------------

@pytest.mark.parametrize("kind", ["paper", "coupled"])
def test_wrong_initial_angle_and_velocity_converge_within_five_steps(kind):
    cfg = CFG.replace(estimator={"x0_error_theta_rad": 0.05, "x0_error_omega_rad_s": 0.5})
    truth = estimation.simulate_truth(cfg, lambda t: 7.0, 0.02, DT)
    est = estimation.make_estimator(cfg, DT, kind)
    assert est.x[0] - truth.x[0, 0] == pytest.approx(0.05)
    out = estimation.run_estimator(est, truth.volts, truth.z_rad)
    err = out[:, :2] - truth.x[:, :2]
    assert est.rejected == 0
    assert np.all(np.abs(err[5:, 0]) < COUNT_RAD), "angle within a count after five steps"
    assert np.all(np.abs(err[5:, 1]) < 0.05), "velocity within 0.05 rad/s (from 0.5)"


# --- the default run -------------------------------------------------------------------------

def test_default_filter_tracks_the_default_run_without_gating(default_run):
    assert CFG.estimator.kind == "coupled"
    coupled = estimation.make_estimator(CFG, 1.0 / CFG.loop.rate_Hz)
    paper = estimation.make_estimator(CFG, 1.0 / CFG.loop.rate_Hz, "paper")
    rms = {}
    for est in (coupled, paper):
        out = estimation.run_estimator(est, default_run.volts, default_run.z_rad)
        assert est.rejected == 0, f"{est.name} gated out a normal sample"
        rms[est.name] = np.sqrt(np.mean((out[:, :4] - default_run.x) ** 2, axis=0))
    raw = np.sqrt(np.mean((default_run.z_rad - default_run.x[:, 0]) ** 2))
    assert rms["coupled"][0] < raw, "the filtered angle is no better than the raw encoder"
    # velocity and stress: the coupled filter beats the paper's finite differences tenfold
    assert np.all(rms["coupled"][1:3] * 10 < rms["paper"][1:3])
    # temperature: docs/estimation-matrix.md's claim for the exact cells with no initial
    # error, at most 0.5 degC above the paper filter's (0.199 against 0.001 there)
    assert rms["coupled"][3] <= rms["paper"][3] + 0.5, rms


# --- interface and helpers ---------------------------------------------------------------------

def test_make_estimator_kind_and_initial_state():
    cfg = CFG.replace(estimator={"kind": "paper", "x0_error_theta_rad": 0.01,
                                 "x0_error_omega_rad_s": -0.2, "x0_error_temp_C": 4.0})
    plant = _x_of(model.initial_state(P))
    paper = estimation.make_estimator(cfg, DT)
    assert paper.name == "paper" and paper.dt_s == DT
    # the stress follows from the offset angle and temperature by the constitutive law
    sigma = model.stress_of(P, plant[0] + 0.01, plant[3] + 4.0, 1.0) * 1e-6
    assert np.allclose(paper.x, plant + [0.01, -0.2, sigma - plant[2], 4.0], rtol=1e-12)
    assert np.array_equal(paper.P, np.eye(4) * cfg.estimator.paper_p0)
    coupled = estimation.make_estimator(cfg, DT, "coupled")
    assert coupled.name == "coupled"
    s = coupled.plant_state
    assert coupled.x[[0, 1, 3]] == pytest.approx(plant[[0, 1, 3]] + [0.01, -0.2, 4.0])
    # the coupled filter's initial state obeys the constitutive law with xi in [0, 1]
    assert 0.0 <= s.xi <= 1.0
    assert s.sigma_Pa == pytest.approx(model.stress_of(P, s.theta_rad, s.temp_C, s.xi),
                                       rel=1e-12)
    for est in (paper, coupled):
        assert math.isnan(est.innovation_rad) and math.isnan(est.nis) and est.rejected == 0
        snap = est.snapshot()
        assert len(snap) == len(estimation.SNAPSHOT_FIELDS)
        assert all(type(v) is float for v in snap)
        assert snap[:4] == tuple(est.x) and snap[4:8] == tuple(np.diag(est.P))
    with pytest.raises(ValueError, match="unknown estimator kind"):
        estimation.make_estimator(cfg, DT, "ukf")


def test_x_and_P_are_copies():
    est = estimation.make_estimator(CFG, DT)
    est.x[0] = 99.0
    est.P[0, 0] = -1.0
    assert est.x[0] != 99.0 and est.P[0, 0] > 0


@pytest.mark.parametrize("theta,temp,sigma_MPa", [(-0.785, 20.0, 98.1), (0.2, 85.0, 170.0),
                                                  (0.5, 100.0, 160.0)])
def test_xi_from_stress_inverts_the_constitutive_law(theta, temp, sigma_MPa):
    xi, d_theta, d_temp, d_sigma = model.xi_from_stress(P, theta, temp, sigma_MPa * 1e6)
    back = model.stress_of(P, theta, temp, xi)
    assert back == pytest.approx(sigma_MPa * 1e6, rel=1e-12)
    for i, (h, d) in enumerate(((1e-4, d_theta), (1e-2, d_temp), (1e3, d_sigma))):
        args = [theta, temp, sigma_MPa * 1e6]
        up, down = list(args), list(args)
        up[i] += h
        down[i] -= h
        fd = (model.xi_from_stress(P, *up)[0] - model.xi_from_stress(P, *down)[0]) / (2 * h)
        assert d == pytest.approx(fd, rel=1e-6)


def test_arm_accel_partials_match_central_differences():
    theta, omega, sigma = 0.3, -0.4, 150e6
    d = model.arm_accel_partials(P, theta)
    for i, h in enumerate((1e-6, 1e-6, 1e2)):
        args = [theta, omega, sigma]
        up, down = list(args), list(args)
        up[i] += h
        down[i] -= h
        fd = (model.arm_accel(P, *up) - model.arm_accel(P, *down)) / (2 * h)
        assert d[i] == pytest.approx(fd, rel=1e-7)


def test_a_cold_wire_read_low_is_a_cooler_wire_within_the_bound():
    """A cold, fully martensitic wire read 0.25 count low for 3 s: xi cannot rise above 1, so
    the filter explains the reading by a cooler wire (its thermal stress) and by the encoder's
    quantisation error, and no state leaves what the plant can be in."""
    est = estimation.make_estimator(CFG, DT)
    s = model.initial_state(P)
    for _ in range(3000):
        s = model.step(P, s, 0.0, DT)
        est.predict(0.0)
        est.update(s.theta_rad - 0.25 * COUNT_RAD)
        assert 1.0 - 1e-9 <= est.plant_state.xi <= 1.0
        assert np.all(np.linalg.eigvalsh(est.full_state()[1]) > 0)
    y, _ = est.full_state()
    # the reading's offset is shared between the angle (a cooler wire) and the quantisation
    # error; together they make it up
    assert y[0] + y[5] == pytest.approx(s.theta_rad - 0.25 * COUNT_RAD, abs=0.02 * COUNT_RAD)
    assert y[5] < 0.0 and y[0] < s.theta_rad
    stiffness = -model.arm_accel_partials(P, s.theta_rad)[0] * P.I_e_kg_m2  # spring, gravity
    wire = P.r_p_m * P.A_w_m2 * P.D_Pa * P.r_p_m / P.l0_m  # N m/rad of the wire at fixed xi
    lift = P.r_p_m * P.A_w_m2 * P.Theta_T_Pa_per_C / (stiffness + wire)  # rad per degC
    assert y[2] - s.temp_C == pytest.approx((y[0] - s.theta_rad) / lift, rel=0.05)
