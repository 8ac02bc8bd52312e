"""The compiled kernel against the Python reference, its oracle: the plant, both filters and
the whole offline scenario, over the estimation matrix's inputs (studies/estimation.toml),
its truths (exact, mis-set convection both ways, a warmer room, disturbed) and its initial
errors, with the shipped settings.

What "equal" means: the plant is the same operations in the same order, so its states are
equal bit for bit. The filters sum their matrix products in another order than numpy's BLAS
does, so they agree to rounding: each coordinate within 1e-9 of its own scale over the run
(the largest magnitude it takes), each covariance entry within 1e-9 of its correlation's
scale over the run, sqrt(max P_ii max P_jj). Not of the entry's own value at each sample:
rounding differences pass through the model's ill-conditioned steps (the offset's
contraction toward a branch's end divides by the distance left to it) and reach 2e-9 of an
entry where it has shrunk to 1e-3 of its scale (xi's offset variance near the end of a
heating branch: 3e-16 absolute), and an entry that cancels to near zero has no relative
precision of its own.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import tomllib

import numpy as np
import pytest
from support import REPO

from sma_hil import config, estimation, kernel
from sma_hil.control.profiles import voltage_profile
from sma_hil.kernel import layout
from sma_hil.kernel.stepper import make_plant
from sma_hil.plant import model
from sma_hil.runtime import offline

numba = pytest.importorskip("numba")

STUDY_FILE = REPO / "studies" / "estimation.toml"
STUDY = tomllib.loads(STUDY_FILE.read_text(encoding="utf-8"))
INPUTS = list(STUDY["inputs"])
TRUTHS = ("exact", "h0 x0.8", "h0 x1.2", "T_inf +3", "disturbed")
ERRORS_C = (0.0, 15.0, -10.0)
#: the equality tests' runs are cut to this (the inputs act within it: steps at 1-5 s,
#: sinusoids of 12.6 s period, a csv stroke): the full length runs in tools/check
MAX_DURATION_S = 12.0
TOL = 1e-9


def _spec(name: str) -> tuple[dict, float]:
    spec = dict(STUDY["inputs"][name])
    for key in ("profile", "reference"):
        if spec.get(key, "").startswith("csv:path="):
            spec[key] = f"csv:path={STUDY_FILE.parent / spec[key][len('csv:path='):]}"
    return spec, min(float(spec.pop("duration_s")), MAX_DURATION_S)


def _scenario(name: str, truth: str, error_C: float, kind: str, seed: int) -> offline.Scenario:
    spec, duration = _spec(name)
    base = config.Config()
    changes = {k: v for k, v in STUDY["truths"][truth].items() if k != "disturbed"}
    return offline.Scenario(cfg=base.replace(estimator={"x0_error_temp_C": error_C}),
                            duration_s=duration, estimator=kind, seed=seed,
                            truth_cfg=base.replace(**changes) if changes else None,
                            disturbed=bool(STUDY["truths"][truth].get("disturbed")), **spec)


#: every input with every truth, the initial error and the filter rotating over the cells
CELLS = [(name, truth, ERRORS_C[(i + j) % 3], ("coupled", "paper")[(i + j) % 2])
         for i, name in enumerate(INPUTS) for j, truth in enumerate(TRUTHS)]


@pytest.fixture(autouse=True)
def _environment_backend_after():
    """Each test may switch the process's backend; the next starts from the environment's."""
    yield
    kernel.use(None)


def _run(sc: offline.Scenario, backend: str) -> offline.Result:
    kernel.use(backend)
    return offline.run(sc)


@pytest.mark.parametrize("name,truth,error_C,kind", CELLS)
def test_the_filters_equal_the_reference_on_every_coordinate_and_covariance_entry(
        name, truth, error_C, kind):
    """Both filters driven sample by sample with the reference run's volts and its truth's
    quantised angles: the compiled filter's coordinates and covariance at every sample equal
    the reference's."""
    ref = _run(_scenario(name, truth, error_C, kind, seed=5), "python")
    cfg = _scenario(name, truth, error_C, kind, seed=5).cfg
    dt = 1.0 / cfg.loop.rate_Hz
    filters = [estimation.make_estimator(cfg, dt, kind, backend=b) for b in ("python",
                                                                           "compiled")]
    drives = [estimation.Driver(f) for f in filters]
    # the true angle quantised by an encoder with a sub-count zero offset, as offline.run does
    count = 2.0 * math.pi / cfg.encoder.counts_per_rev
    zero = 0.37 * count
    z = np.round((ref.truth[:, 0] + zero) / count) * count - zero
    n = len(z)
    coords: list[list[np.ndarray]] = [[], []]
    covs: list[list[np.ndarray]] = [[], []]
    for k in range(n):
        for i, (f, d) in enumerate(zip(filters, drives, strict=True)):
            d.correct(k, float(z[k]))
            y, P = f.full_state() if kind == "coupled" else f.coordinates()
            coords[i].append(y)
            covs[i].append(P)
            d.predict(float(ref.volts[k]))
    y_ref, y_k = np.array(coords[0]), np.array(coords[1])
    P_ref, P_k = np.array(covs[0]), np.array(covs[1])
    scale = np.maximum(np.max(np.abs(y_ref), axis=0), 1e-300)
    assert np.all(np.abs(y_k - y_ref) <= TOL * scale), np.max(np.abs(y_k - y_ref) / scale)
    diag = np.sqrt(np.max(np.einsum("kii->ki", P_ref), axis=0))
    worst = np.max(np.abs(P_k - P_ref) / np.outer(diag, diag))
    assert worst <= TOL, worst
    assert filters[0].rejected == filters[1].rejected
    assert filters[0].catch_ups == filters[1].catch_ups


@pytest.mark.parametrize("name,truth,error_C,kind", CELLS[::3])
def test_the_compiled_scenario_equals_the_reference_run(name, truth, error_C, kind):
    """The whole offline run in one kernel call (plant, quantisation, disturbances, filter,
    controller, supervisor) against the reference's sample-by-sample run."""
    a = _run(_scenario(name, truth, error_C, kind, seed=7), "python")
    b = _run(_scenario(name, truth, error_C, kind, seed=7), "compiled")
    for field in ("truth", "estimate", "variance", "volts", "nees"):
        x, y = getattr(a, field), getattr(b, field)
        scale = np.maximum(np.max(np.abs(x), axis=0), 1e-300)
        assert np.all(np.abs(x - y) <= TOL * scale), (field, np.max(np.abs(x - y) / scale))
    assert np.array_equal(a.accepted, b.accepted)
    np.testing.assert_array_equal(np.isnan(a.nis), np.isnan(b.nis))
    assert (a.trip, a.longest_rejected_run, a.catch_ups) == (b.trip, b.longest_rejected_run,
                                                             b.catch_ups)


@pytest.mark.parametrize("trip_case", ["over_temperature", "heat_bound", "divergence"])
def test_the_compiled_scenario_trips_as_the_reference_does(trip_case):
    """The supervisor's trips in the kernel: the estimate over T_max, the heat bound over it
    while the estimate lags (a filter started 25 degC cold), the innovation failures of a
    filter that cannot follow (its gate made tiny)."""
    base = config.Config()
    cfg = {"over_temperature": base.replace(safety={"T_max_C": 60.0}),
           "heat_bound": base.replace(safety={"T_max_C": 60.0},
                                      estimator={"x0_error_temp_C": -25.0}),
           "divergence": base.replace(estimator={"gate_chi2": 1e-6, "catch_up_after": 0})
           }[trip_case]
    sc = offline.Scenario(cfg=cfg, duration_s=6.0, profile="constant:volts=9", seed=2)
    a, b = (_run(sc, backend) for backend in ("python", "compiled"))
    assert a.trip is not None
    assert a.trip == b.trip
    np.testing.assert_array_equal(a.volts == 0.0, b.volts == 0.0)
    assert np.max(np.abs(a.truth - b.truth)) <= TOL * np.max(np.abs(a.truth))


def _dither(n: int, seed: int = 3) -> list[float]:
    """A voltage random walk (V), folded into [0, 20] and clipped to [0, 10]: it heats into
    the band and reverses there every few hundred samples (8 turning points at most)."""
    rng = np.random.default_rng(seed)
    return np.clip(np.cumsum(rng.normal(0.0, 0.3, n)) % 20.0, 0.0, 10.0).tolist()


PLANT_PROFILES = ["switching-step", "sinusoid:amplitude=10,omega=0.5",
                  "sinusoid:amplitude=4,omega=30,offset=5", "constant:volts=7"]


@pytest.mark.parametrize("profile", PLANT_PROFILES + ["dither"])
@pytest.mark.parametrize("truth", ["exact", "h0 x0.8", "T_inf +3"])
def test_the_compiled_plant_equals_the_reference_bit_for_bit(profile, truth):
    """The emulator's truth: every state value equal, and the hysteresis memory (its
    turning points, branch and overflow count) equal at every sample. ``dither``: a voltage
    random walk that reverses the transformation every few samples, filling the memory."""
    base = config.Config()
    changes = STUDY["truths"][truth]
    p = model.Params.from_config(base.replace(**changes) if changes else base)
    dt, n = 1e-3, 15000
    if profile == "dither":
        n = 30000
        volts = _dither(n)
    else:
        f = voltage_profile(profile)
        volts = [min(f(k * dt), p.V_supply_V) for k in range(n)]
    ref, comp = make_plant(p, backend="python"), make_plant(p, backend="compiled")
    turns = 0
    for k in range(n):
        ref.step(volts[k], dt)
        comp.step(volts[k], dt)
        assert ref.values() == comp.values(), k
        if k % 97 == 0:
            assert comp.state == ref.state or math.isnan(ref.state.memory.branch.end_C), k
            turns = max(turns, len(ref.state.memory.turns))
    if profile == "dither":
        assert turns >= 2, "the dither must draw minor loops"


def test_identify_simulates_the_same_angles_on_both_backends():
    from sma_hil.identify.problem import simulate_angles

    p = model.Params.from_config(config.Config())
    volts = np.clip(np.sin(np.arange(8000) * 2e-3) * 9.0, 0.0, None)
    seq = np.arange(0, 8000, 7)
    got = {}
    for backend in ("python", "compiled"):
        kernel.use(backend)
        got[backend] = simulate_angles(p, volts, 1e-3, seq)
    np.testing.assert_array_equal(got["python"], got["compiled"])


def test_the_layout_round_trips_a_state_and_its_memory():
    p = model.Params.from_config(config.Config())
    s = model.initial_state(p)
    fullest = s
    for v in _dither(30000):
        s = model.step(p, s, v, 1e-3)
        if len(s.memory.turns) > len(fullest.memory.turns):
            fullest = s
    assert len(fullest.memory.turns) >= 4
    for state in (fullest, s):
        assert layout.unpack_state(layout.pack_state(state)) == state


def _python(code: str, backend: str | None, *extra_path: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "SMA_HIL_BACKEND"}
    if backend is not None:
        env["SMA_HIL_BACKEND"] = backend
    if extra_path:
        env["PYTHONPATH"] = os.pathsep.join((*extra_path, env.get("PYTHONPATH", "")))
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=600)


PROBE = ("import sys; from sma_hil import estimation, config, kernel; "
         "e = estimation.make_estimator(config.Config(), 1e-3); "
         "print(kernel.backend(), type(e).__name__, 'numba' in sys.modules)")


def test_the_backend_is_chosen_by_the_environment():
    assert _python(PROBE, None).stdout.split() == ["compiled", "CompiledCoupledEKF", "True"]
    assert _python(PROBE, "compiled").stdout.split() == ["compiled", "CompiledCoupledEKF",
                                                         "True"]
    python = _python(PROBE, "python")
    assert python.stdout.split() == ["python", "CoupledEKF", "False"], python.stderr


def test_a_platform_without_the_compiled_backend_falls_back_with_one_line(tmp_path):
    (tmp_path / "numba").mkdir()
    (tmp_path / "numba" / "__init__.py").write_text(
        "raise ImportError('numba is not built for this platform')\n")
    r = _python(PROBE, None, str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["python", "CoupledEKF", "False"]
    assert r.stderr.strip().splitlines() == [
        "sma-hil: warning: the compiled backend cannot load (numba is not built for this "
        "platform); running the python backend"]


def test_an_unknown_backend_is_one_line_and_exit_2(tmp_path):
    env = {**os.environ, "SMA_HIL_BACKEND": "fortran"}
    r = subprocess.run([sys.executable, "-m", "sma_hil", "run", "--lockstep", "--duration",
                        "0.01", "--log", str(tmp_path / "x.mcap")], capture_output=True,
                       text=True, env=env, timeout=600)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines() == [
        "sma-hil run: SMA_HIL_BACKEND='fortran' is not a backend: use 'compiled' or 'python'"]
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize("kind", ["coupled", "paper"])
def test_a_replay_equals_the_reference_with_missing_samples(kind):
    """run_estimator (replay, `sma-hil replay`) in one kernel call: the snapshots equal the
    reference's driver, samples missing (NaN angles: predict-only steps) included."""
    cfg = config.Config()
    truth = estimation.simulate_truth(cfg, voltage_profile("sinusoid:amplitude=10,omega=0.5"),
                                      15.0, 1e-3)
    z = truth.z_rad.copy()
    z[np.random.default_rng(8).random(len(z)) < 0.05] = np.nan
    z[3000:3400] = np.nan
    rows = {b: estimation.run_estimator(estimation.make_estimator(cfg, 1e-3, kind, backend=b),
                                        truth.volts, z) for b in ("python", "compiled")}
    a, b = rows["python"], rows["compiled"]
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    scale = np.nanmax(np.abs(a), axis=0)
    assert np.nanmax(np.abs(a - b) / scale) <= TOL


def test_simulate_gives_the_same_rows_on_both_backends():
    from sma_hil import api

    rows = {}
    for backend in ("python", "compiled"):
        kernel.use(backend)
        rows[backend] = api.simulate(profile="switching-step", duration_s=20.0)
    np.testing.assert_array_equal(rows["python"], rows["compiled"])


def test_the_log_says_which_backend_computed_it(tmp_path):
    from sma_hil.log import reader

    for backend in ("python", "compiled"):
        log = tmp_path / f"{backend}.mcap"
        r = subprocess.run([sys.executable, "-m", "sma_hil", "run", "--lockstep", "--duration",
                            "0.2", "--log", str(log)], capture_output=True, text=True,
                           env={**os.environ, "SMA_HIL_BACKEND": backend}, timeout=600)
        assert r.returncode == 0, r.stderr
        assert reader.read_log(log).metadata["backend"] == backend
