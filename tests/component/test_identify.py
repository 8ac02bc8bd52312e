"""``sma-hil identify`` on real logs of the emulated rig whose plant has other parameters than
the run's configuration (a perturbed truth: convection, transformation temperatures and spring
off by a few per cent or degrees), read, fitted and written
by the command line's own entry point; the pieces checked against independent calculations."""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import hashlib
import io
import itertools
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from sma_hil import cli as entry
from sma_hil import config
from sma_hil.cli import identify as cli_identify
from sma_hil.control import profiles
from sma_hil.identify import fit, problem, records, report, uncertainty
from sma_hil.log import review
from sma_hil.plant import model
from sma_hil.rig import buses

RATE_HZ = 200.0           # the loop's rate for these logs: the plant still steps 0.5 ms
CFG = config.Config().replace(loop={"rate_Hz": RATE_HZ})
PERTURBED = {"heat": {"h0_W_per_m2_C": 20.0 * 1.3, "h2_W_per_m2_C3": 1e-3 * 0.7},
             "wire": {"A_s_C": 68.0 + 3.0, "M_s_C": 52.0 - 2.0},
             "arm": {"k_s_N_m_per_rad": 0.04 * 0.9}}
TRUTH = CFG.replace(**PERTURBED)


def _value(cfg: config.Config, name: str) -> float:
    p = problem.PARAMETERS[name]
    return float(getattr(getattr(cfg, p.table), p.key))


def _cli(capsys, *args: str) -> tuple[int, str, str]:
    try:
        code = entry.main(list(args))
    except SystemExit as exc:          # argparse's own errors
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def _one_line(code: int, err: str, want_code: int, *words: str) -> None:
    assert code == want_code, err
    assert "Traceback" not in err
    (line,) = err.strip().splitlines()
    for w in words:
        assert w in line, line


@pytest.fixture(scope="module")
def ident_log(tmp_path_factory) -> Path:
    """60 s of the ident profile on the rig with the perturbed truth."""
    path = tmp_path_factory.mktemp("ident") / "ident.mcap"
    return records.emulated_log(CFG, TRUTH, path, out=io.StringIO())


@pytest.fixture(scope="module")
def identified(ident_log, tmp_path_factory) -> tuple[dict, dict, Path]:
    """``sma-hil identify LOG --out rig.toml --json --starts 1 --jobs 2 --plot rig.png`` (the
    default parameters):
    the file's fitted values with their intervals (from its provenance comment), the JSON
    printed, and the file."""
    out = tmp_path_factory.mktemp("out") / "rig.toml"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = entry.main(["identify", str(ident_log), "--out", str(out), "--json",
                           "--starts", "1", "--jobs", "2", "--plot",
                           str(out.with_suffix(".png"))])
    assert code == 0
    fitted = {}
    for m in re.finditer(r"^#   (\w+)\.(\w+) = (\S+)  \[(\S+), (\S+)\]", out.read_text(),
                         re.M):
        fitted[m.group(2)] = tuple(float(m.group(i)) for i in (3, 4, 5))
    return fitted, json.loads(printed.getvalue()), out


def test_the_fit_model_is_the_emulators_plant(ident_log):
    """At the truth, the fit's simulation of the log's voltages gives every encoder count the
    emulated rig logged (the model is the same physics, stepped the same way), and its coarse
    1 ms substep stays within half a count of it."""
    rec = records.load_record(ident_log)
    count = rec.rad_per_count
    exact = problem.simulate_angles(model.Params.from_config(rec.cfg.replace(**PERTURBED)),
                                     rec.volts, rec.dt_s, rec.seq)
    assert np.array_equal(np.round(exact / count), np.round(rec.theta_rad / count))
    coarse = problem.simulate_angles(
        model.Params.from_config(problem.fit_params(rec.cfg.replace(**PERTURBED))),
        rec.volts, rec.dt_s, rec.seq)
    assert np.max(np.abs(coarse - exact)) < 0.5 * count
    # the voltage over each sample is the command the rig applied, the profile's to the
    # PWM_CMD's duty resolution (1/65535)
    prof = profiles.voltage_profile("ident")
    want = np.array([prof(k * rec.dt_s) for k in range(len(rec.volts) - 1)])
    assert np.max(np.abs(rec.volts[:-1] - want)) < 12.0 * 1e-4


def test_the_perturbed_truth_is_recovered_inside_its_intervals(identified):
    fitted, printed, out = identified
    for name in ("h0", "h2", "A_s", "M_s", "k_s", "A_f", "M_f"):
        key = problem.PARAMETERS[name].key
        value, low, high = fitted[key]
        truth = _value(TRUTH, name)
        assert low <= truth <= high, (name, truth, low, high)
        if problem.PARAMETERS[name].unit == "degC":
            assert abs(value - truth) < 0.5, (name, value, truth)
        else:
            assert abs(value - truth) < 0.05 * truth, (name, value, truth)
    assert out.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the file is a configuration `sma-hil run --config` takes, with the fitted values, as
    # --json printed them
    cfg = config.load(out)
    for name in problem.DEFAULT_PARAMS:
        value = printed["parameters"][name]["value"]
        assert _value(cfg, name) == value
        assert fitted[problem.PARAMETERS[name].key][0] == pytest.approx(value, rel=1e-5)


def test_the_file_names_its_logs_by_hash(identified, ident_log):
    *_, out = identified
    text = out.read_text()
    digest = hashlib.sha256(ident_log.read_bytes()).hexdigest()
    assert f"{ident_log.name}  sha256 {digest}" in text
    residual = float(re.search(r"^# residual (\S+) counts RMS", text, re.M).group(1))
    # the model explains the angle to the encoder's resolution: quantisation, 1/sqrt(12)
    assert abs(residual - 1 / math.sqrt(12)) < 0.05


def test_the_identified_file_serves_the_coupled_filter(identified, tmp_path):
    """On an input the identification did not see, the coupled EKF on the identified file gets
    a temperature RMS within 20 % of the same filter on the true parameters, and the paper's
    parameters do worse."""
    *_, out = identified
    rms = {}
    for label, cfg in (("identified", config.load(out).replace(loop={"rate_Hz": RATE_HZ})),
                       ("true", TRUTH), ("paper", CFG)):
        log = records.emulated_log(cfg, TRUTH, tmp_path / f"{label}.mcap",
                                    profile="switching-step", duration_s=30.0,
                                    out=io.StringIO())
        rms[label] = review.summary(log)["rms_error"]["temp_C"]
    assert rms["identified"] <= 1.2 * rms["true"], rms
    assert rms["paper"] > 1.2 * rms["true"], rms


def test_a_log_where_the_wire_never_transforms_is_refused(capsys, tmp_path):
    log = records.emulated_log(CFG, TRUTH, tmp_path / "warm.mcap", profile="constant:volts=4",
                                duration_s=20.0, out=io.StringIO())
    code, out, err = _cli(capsys, "identify", str(log), "--out", str(tmp_path / "rig.toml"))
    _one_line(code, err, cli_identify.EXIT_NOT_IDENTIFIABLE, "not identifiable",
              "never transformed", "ident profile")
    assert out == "" and not (tmp_path / "rig.toml").exists()


def test_a_log_that_never_cools_back_cannot_give_the_cooling_temperatures(capsys, tmp_path):
    log = records.emulated_log(CFG, TRUTH, tmp_path / "hot.mcap", profile="constant:volts=8",
                                duration_s=20.0, out=io.StringIO())
    code, _, err = _cli(capsys, "identify", str(log))
    _one_line(code, err, cli_identify.EXIT_NOT_IDENTIFIABLE, "M_s, M_f", "never back on cooling")


HEATING_TRUTH = CFG.replace(heat=PERTURBED["heat"] | {"h2_W_per_m2_C3": 1e-3},
                            wire={"A_s_C": 71.0})


@pytest.fixture(scope="module")
def heating_log(tmp_path_factory) -> Path:
    """20 s at 8 V on a rig whose h0 and A_s alone differ from the configuration's."""
    return records.emulated_log(CFG, HEATING_TRUTH, tmp_path_factory.mktemp("hot") / "h.mcap",
                                 profile="constant:volts=8", duration_s=20.0, out=io.StringIO())


def test_heating_alone_identifies_h0_and_A_s_from_three_starts(heating_log):
    """Where only h0 and A_s differ from the configuration, a heating log identifies both; the
    further starts end as they reach the first one's minimum."""
    truth = HEATING_TRUTH
    rec = records.load_record(heating_log)
    result = fit.fit([rec], ("h0", "A_s"), starts=3)
    for i, name in enumerate(("h0", "A_s")):
        assert result.low[i] <= _value(truth, name) <= result.high[i]
    # the intervals are uncertainty.covariance's (tools/identify/evidence.py's) at the optimum
    c = uncertainty.covariance(problem.Problem([rec], ("h0", "A_s")), result.jacobian,
                               result.residuals)
    assert np.array_equal(c.std, result.std) and np.array_equal(c.corr, result.corr)
    assert [s.status for s in result.starts[1:]] == ["reached the best start's minimum"] * 2
    assert all(s.cost <= result.starts[0].cost * 1.001 for s in result.starts)
    assert all(s.evaluations < result.starts[0].evaluations for s in result.starts[1:])


#: A heating band 12 and 10 degC above the configuration's (A_s 80, A_f 88 against 68, 78).
HIGH_BAND_TRUTH = CFG.replace(wire={"A_s_C": 80.0, "A_f_C": 88.0})


@pytest.fixture(scope="module")
def high_band_log(tmp_path_factory) -> Path:
    """10 s at 8 V on a rig whose heating band lies above the configuration's."""
    return records.emulated_log(CFG, HIGH_BAND_TRUTH,
                                 tmp_path_factory.mktemp("band") / "band.mcap",
                                 profile="constant:volts=8", duration_s=10.0, out=io.StringIO())


def test_a_band_end_fitted_alone_cannot_cross_its_fixed_partner(capsys, high_band_log):
    """A_s fitted with A_f fixed, on a log whose A_s lies beyond the configured A_f: the fit
    stops at the band's limit and says so (it stepped past A_f and ended with exit 2)."""
    code, out, err = _cli(capsys, "identify", str(high_band_log), "--params", "A_s",
                          "--starts", "1", "--jobs", "1")
    assert code != 2 and "Traceback" not in err, err
    fitted = float(re.search(r"^A_s +\S+ +(\S+)", out, re.M).group(1))
    assert fitted < _value(CFG, "A_f")
    assert "warning: A_s ended at its band's limit" in out and "fit A_f with it" in out


def _strict(text: str) -> object:
    def refuse(name: str) -> None:
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def test_json_is_strict_json_with_null_for_a_non_finite_number(capsys, high_band_log):
    """--json on a fit whose interval's upper end lies beyond the parameter's bound (A_s at its
    band's limit: no model cost there, a ratio not computed) prints null for it, never NaN."""
    code, out, err = _cli(capsys, "identify", str(high_band_log), "--params", "A_s",
                          "--starts", "1", "--jobs", "1", "--json")
    assert code == 0, err
    printed = _strict(out)
    ratio = printed["parameters"]["A_s"]["profile_ratio"]
    assert None in ratio and any(isinstance(x, float) for x in ratio)


@pytest.mark.parametrize("name", ["A_s", "A_f", "M_s", "M_f"])
def test_every_point_within_a_lone_band_ends_bounds_is_a_valid_band(name):
    """The bounds of a band's end fitted without its partner keep the band ordered in every log
    (the logs' configured partners differ: the tightest holds)."""
    cfgs = [CFG, CFG.replace(wire={"A_s_C": 60.0, "A_f_C": 74.0, "M_s_C": 56.0,
                                   "M_f_C": 40.0})]
    recs = [records.Record(Path(f"{k}.mcap"), "", c, 1 / RATE_HZ, np.zeros(2), np.arange(2),
                            np.zeros(2)) for k, c in enumerate(cfgs)]
    pr = problem.Problem(recs, ("h0", name))
    for corner in itertools.product(*zip(*pr.bounds, strict=True)):
        pr.configs(np.array(corner))          # ConfigError where the band is inverted


def test_bad_input_is_one_line_and_exit_2(capsys, tmp_path, ident_log):
    text = tmp_path / "notes.txt"
    text.write_text("not a log\n")
    _one_line(*_cli(capsys, "identify", str(text))[::2], 2, "not an MCAP file")
    _one_line(*_cli(capsys, "identify", str(tmp_path / "missing.mcap"))[::2], 2,
              "no such file")
    sim = tmp_path / "sim.mcap"            # the plant alone: commands and truth, no encoder
    assert entry.main(["simulate", "--duration", "0.5", "--out", str(sim)]) == 0
    capsys.readouterr()
    _one_line(*_cli(capsys, "identify", str(sim))[::2], 2, "no /rig/encoder samples")
    _one_line(*_cli(capsys, "identify", str(ident_log), "--params", "h0,bogus")[::2], 2,
              "unknown parameter 'bogus'")
    _one_line(*_cli(capsys, "identify", str(ident_log), "--out", "/proc/rig.toml")[::2], 2,
              "cannot write /proc/rig.toml")
    _one_line(*_cli(capsys, "identify", str(ident_log), "--out",
                    str(tmp_path / "no" / "rig.toml"))[::2], 2, "does not exist")
    (tmp_path / "rig.toml").write_text("# mine\n")
    _one_line(*_cli(capsys, "identify", str(ident_log), "--out",
                    str(tmp_path / "rig.toml"))[::2], 2, "--force")
    assert (tmp_path / "rig.toml").read_text() == "# mine\n"
    _one_line(*_cli(capsys, "identify", str(ident_log), "--out", str(ident_log))[::2], 2,
              "is the input file")


def test_the_sandwich_covariance_against_a_direct_sum():
    """The FFT's Bartlett-weighted sum of score autocovariances equals the textbook double
    loop; with no lag it is White's (J'J)^-1 J' diag(r^2) J (J'J)^-1."""
    rng = np.random.default_rng(4)
    jac, r = rng.standard_normal((300, 3)), rng.standard_normal(300)
    a_inv = np.linalg.inv(jac.T @ jac)
    white = a_inv @ (jac.T * r * r) @ jac @ a_inv
    assert np.allclose(uncertainty.sandwich_covariance(jac, r, 0), white)
    s = jac * r[:, None]
    lag = 7
    omega = s.T @ s
    for k in range(1, lag + 1):
        g = s[k:].T @ s[:-k]
        omega += (1 - k / (lag + 1)) * (g + g.T)
    assert np.allclose(uncertainty.sandwich_covariance(jac, r, lag), a_inv @ omega @ a_inv)


@pytest.mark.parametrize("scale", [0.7, 1.0, 1.3])
def test_the_ident_profile_drives_both_transformations_within_the_limits(scale):
    """Under the ident profile the plant, with its convection 30 % either way, transforms fully
    on heating and back on cooling, within V_max and below T_max; a seeded realisation stays
    within its jitter."""
    cfg = config.Config()
    plant = cfg.replace(heat={"h0_W_per_m2_C": 20.0 * scale})
    prof = profiles.voltage_profile("ident")
    rows = model.simulate(model.Params.from_config(plant), prof, 60.0, 0.01)
    xi, temp = rows[:, 6], rows[:, 5]
    first = rows[:, 0] < 28.0
    assert xi[first].min() == 0.0 and xi[first][-1] == 1.0       # heated through, cooled back
    assert temp.max() < cfg.safety.T_max_C - (4.0 if scale < 1 else 10.0)
    assert max(rows[:, 1]) <= cfg.safety.V_max_V
    jittered = profiles.voltage_profile("ident:seed=5")
    levels = {round(jittered(t), 6) for t in np.arange(0.0, 70.0, 0.05)}
    assert len(levels) == 3 and 0.0 in levels
    assert all(abs(v - 8.2) <= 0.15 or abs(v - 7.2) <= 0.15 for v in levels - {0.0})


def test_unseen_parameters_are_those_along_the_null_space():
    """A parameter the residuals do not move, or two that move them only together, lie along
    the Jacobian's null space (their interval is infinite); a full-rank Jacobian has none."""
    rng = np.random.default_rng(2)
    jac = rng.standard_normal((5000, 5))
    assert not uncertainty.unseen(jac).any()
    jac[:, 3] = 0.0
    assert uncertainty.unseen(jac).tolist() == [False, False, False, True, False]
    jac[:, 1] = -2.5 * jac[:, 0]
    assert uncertainty.unseen(jac).tolist() == [True, True, False, True, False]


def test_the_fit_on_a_dask_scheduler_is_the_fit_here(heating_log):
    """--scheduler: the evaluations on a dask.distributed cluster's worker process give the
    same fit, to the bit, as in this process."""
    from distributed import LocalCluster

    rec = records.load_record(heating_log)
    here = fit.fit([rec], ("h0", "A_s"), starts=1)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        there = fit.fit([rec], ("h0", "A_s"), starts=1,
                             scheduler=cluster.scheduler_address)
    assert np.array_equal(here.value, there.value) and np.array_equal(here.std, there.std)
    assert there.starts[0].evaluations == here.starts[0].evaluations


def test_the_written_configuration_is_the_plant_not_the_logs_bus(heating_log, tmp_path,
                                                                 capsys):
    """A log taken over a pty (its configuration names ``slcan /dev/pts/N``, with faults
    injected): the file identify writes carries the fitted plant and the log's other tables,
    but the default bus (the embedded rig) and no faults, so ``run --config`` works once the
    emulator and its pty are gone. A configuration that names a bus runs on the embedded rig
    with ``--embedded``."""
    rec = records.load_record(heating_log)
    pty = tmp_path / "pts-9"                       # no such tty: nothing to open
    lab = rec.cfg.replace(bus={"interface": "slcan", "channel": str(pty), "bitrate": 500000},
                          emulator={"faults": "drop=0.01"})
    taken = dataclasses.replace(rec, cfg=lab)
    result = fit.fit([taken], ("h0",), starts=1)
    text = report.config_text(result, [taken], dt.datetime.now(dt.UTC))
    assert str(pty) not in text
    cfg = config.loads(text)
    assert cfg.bus == config.Bus() and buses.selection(cfg.bus) == "embedded"
    assert cfg.emulator.faults == "" and cfg.wire == lab.wire and cfg.arm == lab.arm
    assert cfg.heat.h0_W_per_m2_C == float(result.value[0])
    assert cfg.heat.h2_W_per_m2_C3 == lab.heat.h2_W_per_m2_C3

    fitted, named = tmp_path / "fit.toml", tmp_path / "lab.toml"
    fitted.write_text(text, encoding="utf-8")
    named.write_text(text.replace("[bus]\n", f'[bus]\ninterface = "slcan"\nchannel = "{pty}"\n')
                     .replace('interface = ""\n', "").replace('channel = ""\n', ""),
                     encoding="utf-8")
    assert buses.selection(config.load(named).bus) == "named"
    run = ["run", "--lockstep", "--duration", "0.2", "-q", "--force"]
    for cfg_file, extra in ((fitted, []), (named, ["--embedded"])):
        log = tmp_path / f"{cfg_file.stem}.mcap"
        assert entry.main([*run, "--config", str(cfg_file), *extra, "--log", str(log)]) == 0
        assert review.summary(log)["bus"].startswith("embedded emulated rig")
    capsys.readouterr()
    for extra, words in (([], "bus: cannot open slcan"),
                         (["--embedded", "-i", "socketcan", "-c", "vcan0"],
                          "--embedded runs the emulated rig in this process")):
        code = entry.main([*run, "--config", str(named), *extra,
                           "--log", str(tmp_path / "no.mcap")])
        (line,) = capsys.readouterr().err.splitlines()
        assert code == 2 and words in line, line
