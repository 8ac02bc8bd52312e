"""The Python API (:mod:`sma_hil.api`, at the package's top) and the scripts in examples/, run
as a user runs them: real processes, real logs, read back independently with the mcap library."""

from __future__ import annotations

import io
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from support import REPO
from support.harness import CFG, assert_safe, logged_cycles, then
from support.logs import read_topics

import sma_hil
from sma_hil.plant import model

EXAMPLES = REPO / "examples"


def _example(name: str, tmp_path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(EXAMPLES / name), str(tmp_path)], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)


def test_quickstart_runs_and_its_pid_run_reaches_the_step(tmp_path):
    res = _example("quickstart.py", tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Traceback" not in res.stderr
    topics = read_topics(tmp_path / "quickstart.mcap")
    assert_safe(topics)
    enc = topics["/rig/encoder"]
    last_second = [m["theta_rad"] for m in enc if m["seq"] >= enc[-1]["seq"] - 1000]
    assert abs(np.mean(last_second) - 0.3) < 0.02          # README's closed-loop claim
    refs = [m["reference_rad"] for m in topics["/rig/command"][:-1]]
    assert len(set(refs)) == 2 and refs[-1] == 0.3 and refs.index(0.3) == 1000   # at t = 1 s


def test_own_controller_holds_the_band_with_two_voltages(tmp_path):
    res = _example("own_controller.py", tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    topics = read_topics(tmp_path / "bang-bang.mcap")
    assert_safe(topics)
    volts = {round(m["voltage_V"], 9) for m in topics["/rig/command"]}
    assert volts == {0.0, 8.0}
    held = [m["theta_rad"] for m in topics["/rig/encoder"] if m["seq"] >= 10_000]
    assert len(held) == 10_001 and 0.2 < min(held) and max(held) < 0.3


def test_importing_the_package_is_light():
    """The recorder's writer process imports the package: its top loads no numpy, no
    python-can, no mcap until an API name is used."""
    code = ("import sys, sma_hil; heavy = {'numpy', 'can', 'mcap', 'sma_hil.api'}; "
            "print(sorted(heavy & set(sys.modules))); sma_hil.Config; "
            "print(sorted({'sma_hil.config'} & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split("\n")
    assert out[0] == "[]" and out[1] == "['sma_hil.config']"
    with pytest.raises(AttributeError, match="no attribute 'nonsense'"):
        sma_hil.nonsense  # noqa: B018


def test_simulate_is_the_model_run_over_the_profile():
    rows = sma_hil.simulate(CFG, profile="constant:volts=8", duration_s=0.5)
    p = model.Params.from_config(CFG)
    s = model.initial_state(p)
    for k in range(len(rows)):
        assert rows[k, 2] == s.theta_rad and rows[k, 5] == s.temp_C
        s = model.step(p, s, 8.0, 1.0 / CFG.loop.rate_Hz)
    assert len(rows) == 501 and rows[0, 0] == 0.0 and rows[-1, 0] == pytest.approx(0.5)


def test_run_takes_a_file_options_and_a_stop(tmp_path):
    """A TOML path for the configuration; a stop set from another thread ends a real-time run
    early, at 0 V, with its log closed."""
    rig_toml = tmp_path / "rig.toml"
    rig_toml.write_text("[loop]\nprofile = \"constant:volts=7\"\n")
    stop = threading.Event()
    # once 1000 cycles are on disk (after a time, a loaded machine's run may not have started)
    then(lambda: logged_cycles(tmp_path / "a.mcap", 1000), "1000 logged cycles", stop.set)
    outcome = sma_hil.run(rig_toml, duration_s=30.0, log=tmp_path / "a.mcap", stop=stop,
                          out=io.StringIO())
    assert outcome.exit_code == 0 and outcome.reason == "stopped"
    topics = read_topics(outcome.log_path)
    assert len(topics["/rig/encoder"]) >= 1000             # stopped early: reason "stopped"
    assert {m["voltage_V"] for m in topics["/rig/command"][:-1]} == {7.0}
    assert_safe(topics)
    figures = sma_hil.review(outcome.log_path)
    assert figures["cycles"] == outcome.stats.cycles


def test_bad_input_raises_one_clear_error(tmp_path):
    with pytest.raises(sma_hil.InputError, match="unknown voltage profile 'nonsense'"):
        sma_hil.run(profile="nonsense:volts=1", log=tmp_path / "x.mcap", out=io.StringIO())
    with pytest.raises(TypeError, match="duration"):
        sma_hil.run(duration=3)                              # the name is duration_s
    assert not list(tmp_path.iterdir())


def test_a_run_is_quiet_unless_asked(tmp_path, capfd):
    """A notebook's run prints nothing (not even to the process's stderr) unless ``out`` is
    given; given, the banner goes there, the profile above V_max warned about."""
    outcome = sma_hil.run(log=tmp_path / "a.mcap", lockstep=True, duration_s=0.2)
    assert outcome.exit_code == 0
    assert capfd.readouterr() == ("", "")
    told = io.StringIO()
    outcome = sma_hil.run(log=tmp_path / "b.mcap", lockstep=True, duration_s=0.2,
                          profile="constant:volts=11", out=told)
    assert outcome.exit_code == 0
    lines = told.getvalue().splitlines()
    assert lines[0].startswith("sma-hil run: embedded emulated rig"), lines
    assert lines[1].startswith("sma-hil run: warning: the profile reaches 11 V"), lines
    assert capfd.readouterr() == ("", "")
