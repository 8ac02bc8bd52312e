"""What a new user meets before the first command: the main job never reaches a real rig
through python-can's own configuration unless asked, the run says what it drives and with
what limit before it drives it, and options that would do nothing or limits applied in
silence are refused or reported."""

from __future__ import annotations

import json
import os
import re

import pytest
from support.logs import read_topics

from sma_hil.log import reader

#: The lab's adapter in these tests: a name longer than Linux's 15-character interface names,
#: so no machine can have it (a bench PC has its adapter up as can0); the suite's interface
#: guard (support/guard) refuses any CAN interface but vcan0 and vcan1 besides.
LAB_ADAPTER = "sma-hil-no-such-adapter"

@pytest.fixture(autouse=True)
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


@pytest.fixture
def lab_canrc(tmp_path) -> dict[str, str]:
    """An environment whose ~/.canrc and CAN_INTERFACE name the lab's adapter."""
    home = tmp_path / "home"
    home.mkdir()
    (home / ".canrc").write_text(f"[default]\ninterface = socketcan\nchannel = {LAB_ADAPTER}\n")
    return {**os.environ, "HOME": str(home), "CAN_INTERFACE": "socketcan",
            "CAN_CHANNEL": LAB_ADAPTER}


def test_the_main_job_ignores_python_cans_configuration(cli, lab_canrc):
    res = cli("run", "--lockstep", "--duration", "0.3", "--log", "main.mcap", "-q",
              env=lab_canrc)
    assert res.returncode == 0, res.stderr
    log = reader.read_log("main.mcap")
    assert log.metadata["bus"].startswith("embedded emulated rig")


def test_python_cans_configuration_only_when_asked(cli, lab_canrc):
    res = cli("run", "--lockstep", "--duration", "0.3", "--log", "asked.mcap", "-q",
              "--can-config", env=lab_canrc)
    # it reaches for the configured adapter, which cannot exist
    assert res.returncode == 2, res.stderr
    assert f"socketcan channel '{LAB_ADAPTER}'" in res.stderr and "Traceback" not in res.stderr
    assert not os.path.exists("asked.mcap")
    res = cli("run", "--can-config", "-i", "virtual", "--duration", "0.1", env=lab_canrc)
    assert res.returncode == 2 and "drop -i/-c" in res.stderr


@pytest.mark.parametrize("args,words", [
    (["emulate"], "name the bus the rig is on"),
    (["run", "-c", LAB_ADAPTER], "without an interface"),
    (["run", "--reference", "step:theta=0.2"], "--reference is the angle reference of "
                                               "--controller pid"),
])
def test_a_bus_or_input_that_would_do_something_else_is_refused(cli, args, words):
    res = cli(*args, timeout=30)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], res.stderr
    assert not os.path.exists("runs")


def test_a_profile_with_a_pid_configuration_is_refused(cli, tmp_path):
    (tmp_path / "pid.toml").write_text('[loop]\ncontroller = "pid"\n')
    res = cli("run", "--config", "pid.toml", "--profile", "constant:volts=5")
    assert res.returncode == 2 and "--profile is an open-loop input" in res.stderr


def test_the_run_names_its_bus_input_and_limit_before_it_drives_the_wire(cli):
    res = cli("run", "--lockstep", "--duration", "0.3", "--controller", "pid", "--reference",
              "step:theta=0.1", "--log", "named.mcap", "-q")
    assert res.returncode == 0, res.stderr
    first = res.stderr.splitlines()[0]
    assert re.match(r"sma-hil run: embedded emulated rig on virtual channel \S+; pid on "
                    r"reference step:theta=0.1; V_max 10 V; 0.3 s in lockstep; log named.mcap",
                    first), first


def test_a_profile_above_V_max_is_clamped_with_a_warning_and_counted(cli):
    res = cli("run", "--lockstep", "--duration", "0.5", "--profile", "constant:volts=50",
              "--log", "hot.mcap", "-q")
    assert res.returncode == 0, res.stderr
    warning = [line for line in res.stderr.splitlines() if "warning" in line]
    assert warning == ["sma-hil run: warning: the profile reaches 50 V, above V_max 10 V: "
                       "every command above it is clamped to it"]
    topics = read_topics("hot.mcap")
    volts = [m["voltage_V"] for m in topics["/rig/command"]]
    at_limit = sum(1 for v in volts if v == 10.0)
    assert at_limit > 400 and max(volts) == 10.0
    events = {e["kind"]: e["message"] for e in topics["/events"]}
    assert "input_above_V_max" in events
    assert events["commands_clamped"] == f"{at_limit} commands above V_max 10 V were clamped to it"
    # nothing is clamped, nothing is said, below the limit
    res = cli("run", "--lockstep", "--duration", "0.2", "--profile", "constant:volts=9",
              "--log", "fine.mcap", "-q")
    kinds = {e["kind"] for e in read_topics("fine.mcap")["/events"]}
    assert "warning" not in res.stderr and not kinds & {"commands_clamped",
                                                        "input_above_V_max"}
    assert json.loads(cli("review", "fine.mcap", "--json").stdout)["cycles"] > 0


def test_help_shows_every_profile_reference_and_fault(cli):
    """--help gives the syntax itself (not a pointer to a module), and it stays in step with
    what the code accepts."""
    import dataclasses

    from sma_hil.rig import faults

    text = cli("run", "--help").stdout
    for key in (f.name for f in dataclasses.fields(faults.FaultSpec)):
        assert f"{key}=" in text, key
    for name in ("constant:volts=", "switching-step", "sinusoid", "csv:path=", "step:theta=",
                 "constant:theta=", "sinusoid:amplitude="):
        assert name in text, name
    assert "seed=" in cli("emulate", "--help").stdout
    assert "switching-step" in cli("simulate", "--help").stdout
