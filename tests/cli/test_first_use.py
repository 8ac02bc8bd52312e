"""What a new user met in a first week, each case once wrong: exit codes and messages (the
emulator's signals, a signal during start-up, python-can's configuration that names no bus),
nonsense once accepted in silence (a negative voltage, ``--config`` with ``--defaults``), and
words (a reference's errors, the bare command, the configuration's comments; a mistyped key's
guess is test_config's)."""

from __future__ import annotations

import os
import signal
import subprocess

import pytest
from support.harness import cli_command

from sma_hil import cli as entry
from sma_hil import config


@pytest.fixture(autouse=True)
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


def one_line(res: subprocess.CompletedProcess, code: int, *words: str) -> str:
    assert res.returncode == code, res.stderr
    assert "Traceback" not in res.stderr
    (line,) = res.stderr.strip().splitlines()
    for word in words:
        assert word in line, (word, line)
    return line


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_emulate_ends_with_128_plus_the_signal(sig):
    proc = subprocess.Popen([*cli_command(), "emulate", "--slcan-pty"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().startswith("slcan-pty /dev/pts/")   # it serves
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + sig, err
    assert "samples" in err and "Traceback" not in err


def test_a_signal_while_the_command_line_is_read_names_the_command(monkeypatch, capsys):
    build = entry.build_parser

    def interrupted_while_building():
        parser = build()
        signal.raise_signal(signal.SIGINT)      # the real signal, as Ctrl-C delivers it
        return parser

    monkeypatch.setattr(entry, "build_parser", interrupted_while_building)
    code = entry.main(["run", "--lockstep"])
    err = capsys.readouterr().err
    assert code == 130
    assert err == "sma-hil run: interrupted by SIGINT during start-up\n"


def test_bare_sma_hil_prints_its_usage(cli):
    res = cli()
    assert res.returncode == 2 and res.stdout == ""
    assert res.stderr.startswith("usage: sma-hil") and "name a command" in res.stderr
    for command in ("run", "emulate", "review", "simulate", "config"):
        assert command in res.stderr


@pytest.mark.parametrize("command", ["run", "emulate"])
def test_can_config_without_a_python_can_configuration_says_what_to_do(cli, tmp_path,
                                                                       command):
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")} | {
        "HOME": str(home)}
    res = cli(command, "--can-config", "--lockstep", env=env, timeout=60)
    one_line(res, 2, "names no interface", "CAN_INTERFACE", "~/.canrc", "-i/-c")
    assert "None" not in res.stderr


@pytest.mark.parametrize("command", ["run", "simulate"])
@pytest.mark.parametrize("profile,key", [
    ("constant:volts=-5", "volts"), ("switching-step:high=-1", "high"),
    ("switching-step:low=-0.5", "low"), ("ident:low=-2", "low"),
])
def test_a_negative_voltage_is_refused(cli, command, profile, key):
    res = cli(command, "--profile", profile, "--duration", "0.1", timeout=60)
    one_line(res, 2, f"sma-hil {command}: profile:", f"{key} must be >= 0 V")
    assert not os.path.exists("runs")


def test_a_negative_voltage_in_a_csv_profile_is_refused(cli, tmp_path):
    path = tmp_path / "v.csv"
    path.write_text("t_s,voltage_V\n0,3\n1,-2\n")
    one_line(cli("simulate", "--profile", f"csv:path={path}"), 2, "voltage_V must be >= 0",
             "-2 V")


def test_config_refuses_a_file_with_the_defaults(cli, tmp_path):
    path = tmp_path / "ok.toml"
    path.write_text("[safety]\nV_max_V = 8.0\n")
    one_line(cli("config", "--config", str(path), "--defaults"), 2, "--defaults", "--config")
    assert "V_max_V = 8.0" in cli("config", "--config", str(path)).stdout


@pytest.mark.parametrize("reference", ["step:thta=0.2", "ramp:theta=1", "step", "csv:path=x"])
def test_a_references_errors_are_labelled_reference(cli, reference):
    line = one_line(cli("run", "--controller", "pid", "--reference", reference), 2,
                    "sma-hil run: reference: ")
    assert "profile:" not in line


def test_the_configurations_comments_are_plain_and_wrapped(cli):
    text = cli("config", "--defaults").stdout
    comments = [line for line in text.splitlines() if line.startswith("#")]
    assert len(comments) > 13                   # one table's comment wraps onto many lines
    assert all(len(line) <= 88 for line in text.splitlines())
    assert "``" not in text and ":data:" not in text
    assert config.loads(text) == config.Config()


@pytest.mark.parametrize("command", [[], *([c.__name__.rsplit(".", 1)[-1]]
                                         for c in entry.COMMANDS)])
def test_help_shows_no_markup(cli, command):
    res = cli(*command, "--help")
    assert res.returncode == 0 and "``" not in res.stdout and ":class:" not in res.stdout


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupted_runs_log_says_which_signal_stopped_it(cli, tmp_path, sig):
    from support.logs import read_topics

    log = tmp_path / "stopped.mcap"
    proc = subprocess.Popen([*cli_command(), "run", "--lockstep", "--duration", "600", "-q",
                             "--log", str(log)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stderr.readline().startswith("sma-hil run: ")    # the banner: it runs
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + sig
    name = signal.Signals(sig).name
    (stop,) = [e["message"] for e in read_topics(log)["/events"] if e["kind"] == "stop"]
    assert f" by {name}; 0 V sent" in stop
    assert f"stop | {stop}" in " ".join(out.replace("│", "|").split())     # the run's summary
    reviewed = cli("review", str(log))
    assert f" by {name}; 0 V sent" in reviewed.stdout
    assert f"by {name}" in cli("review", str(log), "--json").stdout


def test_a_completed_runs_stop_names_no_cause(cli, tmp_path):
    res = cli("run", "--lockstep", "--duration", "0.2", "-q", "--log", "done.mcap")
    assert res.returncode == 0, res.stderr
    assert "run stopped after 201 cycles; 0 V sent" in res.stdout


def test_result_lines_are_not_wrapped_off_a_terminal(cli, tmp_path):
    """Piped (to grep, a file), each figure is one line however long; rich wrapped them at
    80 columns."""
    folder = tmp_path / "a-long-directory-name-for-the-log"
    folder.mkdir()
    res = cli("run", "--lockstep", "--duration", "0.2", "-q", "--log",
              str(folder / ("x" * 60 + ".mcap")))
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert any(len(line) > 80 for line in lines)
    (nis,) = [line for line in lines if "NIS of used samples" in line]
    assert "samples" in nis.split("NIS")[1] and ("conservative" in nis or "consistent" in nis
                                                  or "overconfident" in nis)
    (log_line,) = [line for line in lines if line.startswith("log: ")]
    assert log_line.endswith("x" * 60 + ".mcap")


@pytest.mark.parametrize("volts", [12.5, 30.0])
def test_simulate_above_the_supply_runs_at_the_supply_with_a_warning(cli, volts):
    """A PWM stage at duty 1 delivers its supply and no more: 30 V simulates as 12 V does."""
    import io

    import numpy as np

    supply = config.Config().pwm.V_supply_V
    res = cli("simulate", "--profile", f"constant:volts={volts:g}", "--duration", "2")
    assert res.returncode == 0
    (warning,) = res.stderr.strip().splitlines()
    assert f"reaches {volts:g} V, above the supply pwm.V_supply_V {supply:g} V" in warning
    at_supply = cli("simulate", "--profile", f"constant:volts={supply:g}", "--duration", "2")
    assert at_supply.stderr == ""
    got, want = (np.loadtxt(io.StringIO(r.stdout), delimiter=",", skiprows=1)
                 for r in (res, at_supply))
    assert np.array_equal(got, want) and np.all(got[:, 1] == supply)


def test_simulate_below_the_supply_says_nothing(cli):
    res = cli("simulate", "--profile", "sinusoid:amplitude=11.9", "--duration", "15")
    assert res.returncode == 0 and res.stderr == ""
