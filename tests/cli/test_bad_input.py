"""Bad input, each one line on stderr and exit code 2, nothing on stdout and never a traceback:
the gaps around tests/test_config.py (the configuration's validation), tests/test_loop.py and
tests/test_emulator.py (bad `run` and `emulate` options), tests/test_review.py and
tests/test_replay.py (bad log files), tests/test_profiles.py and tests/test_faults.py (bad
specifications at the library level).

Most cases call the command line's entry point in-process (the same code as the console
script, without a process start each); a sample runs the installed console script as well.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from mcap.writer import Writer
from support.harness import kernel_can_error

from sma_hil import cli as entry
from sma_hil.log.schema import METADATA_NAME, TOPICS


@pytest.fixture(autouse=True)
def in_tmp(tmp_path, monkeypatch):
    """Run each case in its own directory (the current one, where a run makes runs/)."""
    monkeypatch.chdir(tmp_path)


def sma_hil(capsys, *args: str, cli=None) -> tuple[int, str]:
    """``sma-hil ARGS`` in-process: the exit code and stderr (stdout must stay empty). With the
    ``cli`` fixture, as a subprocess with a timeout instead: for ``emulate``, which on input it
    wrongly accepted would serve forever."""
    if cli is not None:
        res = cli(*args, timeout=30)
        assert res.stdout == "", res.stdout
        return res.returncode, res.stderr
    try:
        code = entry.main(list(args))
    except SystemExit as exc:          # argparse's errors: the code the interpreter exits with
        code = 0 if exc.code is None else exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    assert out == "", out
    return code, err


def fill(args: list[str], files: dict) -> list[str]:
    """``args`` with each ``{name}`` replaced by the path of that file of ``files``."""
    out = []
    for arg in args:
        for name, path in files.items():
            arg = arg.replace("{" + name + "}", str(path))
        out.append(arg)
    return out


def assert_one_line(code: int, err: str, *words: str) -> None:
    assert code == 2, err
    assert "Traceback" not in err
    (line,) = err.strip().splitlines()
    assert not re.match(r"sma-hil (\w+): \1: ", line), line      # the command named once
    for word in words:
        assert word in line, (word, line)


@pytest.fixture
def files(tmp_path):
    """Bad configuration files, profile CSVs and logs; name -> path."""
    out = {}

    def write(name: str, data: bytes) -> None:
        out[name] = tmp_path / name
        out[name].write_bytes(data)

    write("malformed.toml", b"[wire\n")
    write("unknown.toml", b"[loop]\nratez = 1000\n")
    write("range.toml", b"[safety]\nV_max_V = 50\n")
    write("type.toml", b"[safety]\nT_max_C = \"hot\"\n")
    write("binary.toml", b"\xff\xfe[loop]\n")
    write("cpuneg.toml", b"[loop]\ncpu = -3\n")
    write("priority.toml", b"[loop]\nrt_priority = 100\n")
    write("cpu.toml", b"[loop]\ncpu = 4096\n")
    write("header.csv", b"t_s,voltage_V\n")
    write("columns.csv", b"time,volts\n0,1\n")
    write("row.csv", b"t_s,voltage_V\n0,1\nx,y\n")
    out["missing"] = tmp_path / "missing.toml"
    out["dir"] = tmp_path / "adir"
    out["dir"].mkdir()
    for name, cfg_text in (("noconfig.mcap", ""), ("badconfig.mcap", "[wire\n")):
        out[name] = tmp_path / name
        with out[name].open("wb") as fh:     # every topic, no message, the given config
            w = Writer(fh)
            w.start()
            w.add_metadata(METADATA_NAME, {"version": "0", "config": cfg_text, "bus": ""})
            for topic in TOPICS:
                w.register_channel(topic, "json", w.register_schema(topic, "jsonschema", b"{}"))
            w.finish()
    return out


CONFIGS = {"malformed.toml": "malformed TOML", "unknown.toml": "unknown key loop.ratez",
           "range.toml": "safety.V_max_V must be <=", "type.toml": "safety.T_max_C",
           "binary.toml": "cannot read", "missing": "cannot read", "dir": "cannot read",
           "cpuneg.toml": "loop.cpu must be -1", "priority.toml": "loop.rt_priority must be in"}


@pytest.mark.parametrize("command", ["run", "emulate"])
@pytest.mark.parametrize("name", CONFIGS)
def test_bad_configuration_files(capsys, cli, files, command, name):
    assert_one_line(*sma_hil(capsys, command, "--config", str(files[name]),
                             cli=cli if command == "emulate" else None),
                    CONFIGS[name], f"sma-hil {command}:")


def test_a_cpu_the_run_may_not_use(capsys, files, tmp_path):
    assert_one_line(*sma_hil(capsys, "run", "--config", str(files["cpu.toml"])),
                    "loop.cpu: CPU 4096 is not one this process may run on")
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("command", ["run", "emulate"])
@pytest.mark.parametrize("bus,words", [
    (["-i", "slcan"], "slcan needs a channel"),
    (["-i", "slcan", "-c", "/dev/null"], "cannot open slcan channel '/dev/null'"),
    (["-i", "slcan", "-c", "/dev/pts/4095"], "No such file or directory"),
    (["-i", "socketcan", "-c", "nosuch0"], "cannot open socketcan channel 'nosuch0'"),
    (["-i", "virtual", "-c", "x", "-b", "-5"], "bus.bitrate must be >= 0"),
    (["-b", "fast"], "invalid int value: 'fast'"),
], ids=["no channel", "not a tty", "no such pty", "no such interface", "negative bitrate",
        "bitrate not a number"])
def test_bad_bus_options(capsys, cli, command, bus, words, tmp_path):
    assert_one_line(*sma_hil(capsys, command, *bus, cli=cli if command == "emulate" else None),
                    words)
    assert list(tmp_path.iterdir()) == []  # no empty runs/ left behind


@pytest.mark.parametrize("args,words", [
    (["--profile", "constant:volts=abc"], "volts must be a number"),
    (["--profile", "constant:volts=nan"], "volts must be finite"),
    (["--profile", "switching-step:nonsense=1"], "unknown option 'nonsense'"),
    (["--profile", "csv:path={missing}"], "cannot read"),
    (["--profile", "csv:path={dir}"], "cannot read"),
    (["--profile", "csv:path={header.csv}"], "needs a header with columns t_s and voltage_V"),
    (["--profile", "csv:path={columns.csv}"], "needs a header with columns t_s and voltage_V"),
    (["--profile", "csv:path={row.csv}"], "must be a number"),
    (["--controller", "pid", "--reference", "sinusoid:amplitude=x"], "amplitude must be a number"),
    (["--controller", "pid", "--reference", "csv:path={missing}"], "cannot read"),
    (["--faults", "drop"], "expected key=value"),
    (["--faults", "delay=0.1,delay_periods=0"], "delay_periods must be > 0"),
    (["--faults", "stuck_at_s=soon"], "stuck_at_s must be a number"),
    (["-i", "virtual", "-c", "x", "--faults", "drop=0.1"], "applies to the embedded emulated rig"),
    (["--duration", "-1"], "must be > 0"),
    (["--duration", "1e999"], "loop.duration_s must be finite"),
    (["--rate", "0"], "must be > 0"),
    (["--log", "run.txt"], "--log must end in .mcap"),
], ids=lambda v: " ".join(v) if isinstance(v, list) else None)
def test_bad_run_options(capsys, files, args, words):
    assert_one_line(*sma_hil(capsys, "run", "--duration", "1", *fill(args, files)), words)


@pytest.mark.parametrize("args,words", [
    (["--rate", "3000"], "loop.rate_Hz must be in [100, 2000]"),
    (["--faults", "stuck_at_s=soon"], "stuck_at_s must be a number"),
], ids=["rate out of range", "fault not a number"])
def test_bad_emulate_options(capsys, cli, args, words):
    assert_one_line(*sma_hil(capsys, "emulate", *args, cli=cli), words)


def test_bad_files_for_replay(capsys, files, tmp_path):
    text = tmp_path / "notes.mcap"
    text.write_text("not a log\n")
    good_head = tmp_path / "head.mcap"
    good_head.write_bytes(files["noconfig.mcap"].read_bytes()[:100])
    for path, words in ((files["dir"], "cannot read"), (text, "not an MCAP file"),
                        (good_head, "nothing to review"),
                        (files["noconfig.mcap"], "the log carries no configuration"),
                        (files["badconfig.mcap"], "its configuration does not load")):
        assert_one_line(*sma_hil(capsys, "replay", str(path)), words)


def test_replay_of_a_log_without_encoder_samples(capsys, tmp_path):
    log = tmp_path / "sim.mcap"
    assert entry.main(["simulate", "--duration", "0.05", "--out", str(log)]) == 0
    capsys.readouterr()
    assert_one_line(*sma_hil(capsys, "replay", str(log)), "no /rig/encoder samples to replay")


def test_replay_out_paths(capsys, tmp_path):
    log = tmp_path / "run.mcap"
    assert entry.main(["run", "--lockstep", "--duration", "0.2", "--log", str(log), "-q"]) == 0
    capsys.readouterr()
    assert_one_line(*sma_hil(capsys, "replay", str(log), "--out", "replayed.txt"),
                    "--out must end in .mcap")
    # a directory that does not exist is refused before any work
    assert_one_line(*sma_hil(capsys, "replay", str(log), "--out", "/proc/no/such/x.mcap"),
                    "the directory /proc/no/such does not exist")
    # a path that cannot be written fails when the replay writes it, after its comparison
    code = entry.main(["replay", str(log), "--out", "/proc/x.mcap"])
    out, err = capsys.readouterr()
    assert "RMS replay vs truth" in out
    assert_one_line(code, err, "cannot write")
    assert not list(Path("/proc").glob(".x.partial*"))


def test_review_plot_to_a_path_that_cannot_be_written(capsys, tmp_path):
    log = tmp_path / "sim.mcap"
    assert entry.main(["simulate", "--duration", "0.05", "--out", str(log)]) == 0
    capsys.readouterr()
    assert_one_line(*sma_hil(capsys, "review", str(log), "--plot", "/proc/no/x.png"),
                    "the directory /proc/no does not exist")
    assert_one_line(*sma_hil(capsys, "review", str(log), "--plot", "/proc/x.png"),
                    "cannot write")


@pytest.mark.parametrize("args", [
    ["run", "--config", "{malformed.toml}"],
    ["emulate", "-i", "slcan", "-c", "/dev/null"],
    ["replay", "{badconfig.mcap}"],
])
def test_through_the_console_script(cli, files, args):
    res = cli(*fill(args, files), timeout=60)
    assert res.returncode == 2 and res.stdout == ""
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr



@pytest.mark.skipif(kernel_can_error() is None, reason="this kernel has CAN: nothing to say")
@pytest.mark.parametrize("command", ["run", "emulate"])
def test_socketcan_without_kernel_can_says_so(capsys, cli, command):
    assert_one_line(*sma_hil(capsys, command, "-i", "socketcan", "-c", "vcan0",
                             cli=cli if command == "emulate" else None),
                    "this kernel has no CAN support", "tools/vcan/vcan-vm")
