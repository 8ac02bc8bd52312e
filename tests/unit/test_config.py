"""Configuration: defaults round-trip through TOML; each bad value is one line naming its key."""

from __future__ import annotations

import dataclasses

import pytest

from sma_hil import config


def test_defaults_round_trip():
    text = config.dumps(config.Config())
    assert config.loads(text) == config.Config()


def test_every_field_round_trips_when_changed():
    cfg = config.Config().replace(
        wire={"R_ohm_per_m": 33.3, "A_s_C": 60.5}, arm={"theta_s_rad": -2.0},
        loop={"lockstep": True, "profile": 'csv:path="x y".csv'}, log={"queue_size": 7},
        estimator={"kind": "paper", "x0_error_temp_C": 15.0},
    )
    assert config.loads(config.dumps(cfg)) == cfg


def test_defaults_follow_the_spec():
    cfg = config.Config()
    assert cfg.wire.d_m == 150e-6 and cfg.wire.R_ohm_per_m == 50.8
    assert (cfg.wire.A_s_C, cfg.wire.A_f_C, cfg.wire.M_s_C, cfg.wire.M_f_C) == (68, 78, 52, 42)
    assert cfg.plant.sigma0_Pa == 98.1e6 and cfg.encoder.counts_per_rev == 8000


def test_partial_file_takes_defaults(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[wire]\nR_ohm_per_m = 40\n")
    cfg = config.load(path)
    assert cfg.wire.R_ohm_per_m == 40.0 and isinstance(cfg.wire.R_ohm_per_m, float)
    assert cfg.heat == config.Heat()


@pytest.mark.parametrize("text,key", [
    ("[wire]\nresistance = 1\n", "wire.resistance"),
    ("[nonsense]\nx = 1\n", "nonsense"),
    ("[wire]\nR_ohm_per_m = \"fifty\"\n", "wire.R_ohm_per_m"),
    ("[encoder]\ncounts_per_rev = 8000.5\n", "encoder.counts_per_rev"),
    ("[loop]\nlockstep = 1\n", "loop.lockstep"),
    ("[wire]\nR_ohm_per_m = -50.8\n", "wire.R_ohm_per_m"),
    ("[wire]\nA_f_C = 60\n", "wire.A_f_C"),
    ("[wire]\nM_s_C = 40\n", "wire.M_s_C"),
    ("[plant]\nmax_substep_s = 0\n", "plant.max_substep_s"),
    ("[loop]\nrate_Hz = 5000\n", "loop.rate_Hz"),
    ("[plant]\nxi0 = 1.5\n", "plant.xi0"),
    ("[estimator]\nkind = \"ukf\"\n", "estimator.kind"),
    ("[wire]\nd_m = nan\n", "wire.d_m"),
    ("[safety]\nV_max_V = 20\n", "safety.V_max_V"),
    ("[arm]\ntheta_s_rad = \"manual\"\n", "arm.theta_s_rad"),
    ("[heat]\nT_inf_C = -300\n", "heat.T_inf_C"),
    ("[wire\nR = 1\n", "malformed TOML"),
    # a mistyped name gets the closest known one
    ("[safety]\nV_max_v = 3\n", "unknown key safety.V_max_v; did you mean safety.V_max_V?"),
    ("[loop]\nrate_hz = 500\n", "unknown key loop.rate_hz; did you mean loop.rate_Hz?"),
    ("[safty]\nV_max_V = 3\n", "unknown table [safty]; did you mean safety?"),
])
def test_bad_values_are_one_line_naming_the_key(text, key):
    with pytest.raises(config.ConfigError) as info:
        config.loads(text)
    message = str(info.value)
    assert key in message
    assert "\n" not in message


def test_an_unknown_key_like_none_gets_no_guess():
    with pytest.raises(config.ConfigError) as info:
        config.loads("[safety]\nzzzz = 3\n")
    assert "did you mean" not in str(info.value)


def test_cli_config_defaults_loads_back(cli, tmp_path):
    out = cli("config", "--defaults")
    assert out.returncode == 0, out.stderr
    path = tmp_path / "defaults.toml"
    path.write_text(out.stdout)
    assert config.load(path) == config.Config()
    groups = {f.name for f in dataclasses.fields(config.Config)}
    assert {line.strip("[]") for line in out.stdout.splitlines() if line.startswith("[")} == groups


@pytest.mark.parametrize("text", ["[wire]\nR_ohm_per_m = -1\n", "[wire]\nfoo = 1\n", "[[[", ""])
def test_cli_bad_config_exit_2_one_line(cli, tmp_path, text):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = cli("simulate", "--config", str(path), "--duration", "0.01")
    if not text:  # an empty file is a valid configuration: all defaults
        assert out.returncode == 0, out.stderr
        return
    assert out.returncode == 2
    assert len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert "Traceback" not in out.stderr


def test_cli_missing_config_file(cli, tmp_path):
    out = cli("config", "--config", str(tmp_path / "nope.toml"))
    assert out.returncode == 2
    assert "nope.toml" in out.stderr and len(out.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("key", ["p0_sigma_MPa2", "q_sigma_MPa2_per_s", "x0_error_sigma_MPa"])
def test_a_retired_key_is_refused_with_its_reason_and_dropped_from_an_old_log(key):
    text = f"[estimator]\n{key} = 1.0\n"
    with pytest.raises(config.ConfigError, match=f"estimator.{key} was retired"):
        config.loads(text)
    assert config.loads(text, drop_retired=True) == config.Config()
