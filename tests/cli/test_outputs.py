"""Output files as a new user meets them: never overwritten without --force, never the
command's own input, never in a directory that does not exist (but the runs directory), never
left half-written when Ctrl-C or SIGTERM ends a command; and a reader that closes stdout early
is not an error of the run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from support.harness import catches, cli_command, has_open, wait_until
from support.logs import read_topics


@pytest.fixture(autouse=True)
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


@pytest.fixture(scope="module")
def long_log(tmp_path_factory) -> Path:
    """A 30 s lockstep run's log: long enough that reviewing, plotting or replaying it takes
    seconds."""
    path = tmp_path_factory.mktemp("long") / "long.mcap"
    res = subprocess.run([*cli_command(), "run", "--lockstep", "--duration", "30", "--log",
                          str(path), "-q"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    return path


def _one_line(res: subprocess.CompletedProcess, code: int, *words: str) -> None:
    assert res.returncode == code, res.stdout + res.stderr
    assert "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    for word in words:
        assert word in lines[0], (word, lines[0])


def test_an_existing_output_is_refused_unless_forced(cli, tmp_path):
    res = cli("run", "--lockstep", "--duration", "0.2", "--log", "a.mcap", "-q")
    assert res.returncode == 0, res.stderr
    before = Path("a.mcap").read_bytes()
    for args in (("run", "--lockstep", "--duration", "0.2", "--log", "a.mcap", "-q"),
                 ("simulate", "--duration", "0.1", "--out", "a.mcap"),
                 ("replay", "a.mcap", "--out", "a.mcap", "--force"),
                 ("review", "a.mcap", "--plot", "a.mcap", "--force")):
        res = cli(*args)
        _one_line(res, 2, "a.mcap")
    assert Path("a.mcap").read_bytes() == before, "the run's log was touched"
    Path("p.png").write_bytes(b"not a plot")
    _one_line(cli("review", "a.mcap", "--plot", "p.png"), 2, "p.png exists", "--force")
    assert Path("p.png").read_bytes() == b"not a plot"
    # replay's output may never be its input, however it is spelled
    _one_line(cli("replay", "a.mcap", "--out", str(tmp_path / "a.mcap"), "--force"), 2,
              "is the input file")
    assert Path("a.mcap").read_bytes() == before
    for args in (("run", "--lockstep", "--duration", "0.2", "--log", "a.mcap", "-q", "--force"),
                 ("review", "a.mcap", "--plot", "p.png", "--force")):
        assert cli(*args).returncode == 0
    assert Path("a.mcap").read_bytes() != before
    assert Path("p.png").read_bytes()[:4] == b"\x89PNG"
    assert not list(tmp_path.glob(".*partial*"))


def test_a_missing_directory_is_refused_except_the_runs_directory(cli, tmp_path):
    _one_line(cli("run", "--lockstep", "--duration", "0.2", "--log", "no/such/x.mcap", "-q"), 2,
              "the directory no/such does not exist")
    _one_line(cli("simulate", "--out", "nowhere/x.csv"), 2, "does not exist")
    assert not Path("no").exists() and not Path("nowhere").exists()
    res = cli("run", "--lockstep", "--duration", "0.2", "--log", "runs/named.mcap", "-q")
    assert res.returncode == 0, res.stderr
    assert Path("runs/named.mcap").is_file()


def _into_the_work(proc: subprocess.Popen, case: str, target: Path, long_log: Path) -> None:
    """Wait until the command has its own signal handlers (SIGTERM is caught: Python alone
    does not catch it) and, but for the run, is doing its work: writing its output's partial
    file (simulate) or reading its input log (replay, review)."""
    wait_until(lambda: catches(proc.pid, signal.SIGTERM), "the command's signal handlers",
               proc, poll_s=0.005)
    if case == "simulate":
        wait_until(lambda: list(target.parent.glob(f".{target.stem}.partial-*")),
                   "simulate writing its partial file", proc, poll_s=0.01)
    elif case != "run at start":
        wait_until(lambda: has_open(proc.pid, long_log), f"{case} reading its log", proc,
                   poll_s=0.01)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("case", ["simulate", "replay", "review --plot", "run at start"])
def test_a_signal_ends_a_command_in_one_line_and_leaves_no_partial_file(tmp_path, long_log,
                                                                         sig, case):
    target = tmp_path / {"simulate": "sim.mcap", "replay": "replayed.mcap",
                         "review --plot": "plot.png", "run at start": "run.mcap"}[case]
    # simulate: 100 s take seconds to compute, then seconds to write (the partial file's time)
    args = {"simulate": ["simulate", "--duration", "100", "--out", str(target)],
            "replay": ["replay", str(long_log), "--out", str(target)],
            "review --plot": ["review", str(long_log), "--plot", str(target)],
            "run at start": ["run", "--lockstep", "--duration", "5", "--log", str(target),
                             "-q"]}[case]
    proc = subprocess.Popen([*cli_command(), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    _into_the_work(proc, case, target, long_log)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    res = subprocess.CompletedProcess(args, proc.returncode, out, err)
    if case == "run at start" and proc.returncode == 128 + sig:
        # the signal came during setup (before the loop): nothing was sent, no log was left
        _one_line(res, 128 + sig, "interrupted by", signal.Signals(sig).name)
        assert not target.exists()
    elif case == "run at start":
        # it came once the run had its handlers (the 5 s run cannot have ended before it):
        # the run stops cleanly at 0 V and closes a valid log of what it did
        assert proc.returncode == 128 + sig, out + err
        assert f"stopped by {signal.Signals(sig).name}" in out and "Traceback" not in err
        topics = read_topics(target)                 # CRCs validated
        volts = [m["voltage_V"] for m in topics["/rig/command"]]
        assert not volts or volts[-1] == 0.0, "the last command was not 0 V"
        assert "stop" in [e["kind"] for e in topics["/events"]]
    else:
        _one_line(res, 128 + sig, "interrupted by", signal.Signals(sig).name)
        assert not target.exists()
    assert not list(tmp_path.glob(".*partial*")), list(tmp_path.iterdir())


def test_a_reader_that_closes_stdout_early_does_not_fail_the_run(tmp_path):
    """``sma-hil run ... | head -1``: the summary's reader goes away; the run's exit code
    stands."""
    cmd = " ".join([*cli_command(), "run", "--lockstep", "--duration", "0.3", "--log",
                    str(tmp_path / "r.mcap"), "-q"])
    res = subprocess.run(["bash", "-o", "pipefail", "-c", f"{cmd} | head -1"],
                         capture_output=True, text=True, timeout=120, env=os.environ)
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr and "BrokenPipe" not in res.stderr
    assert len(res.stdout.splitlines()) == 1


def _stderr_on_a_terminal(*args: str) -> tuple[int, bytes]:
    """Run the command with its stderr on a pseudo-terminal; its exit code and what the
    terminal got."""
    import pty
    import select

    master, slave = pty.openpty()
    proc = subprocess.Popen([*cli_command(), *args], stdout=subprocess.DEVNULL, stderr=slave)
    os.close(slave)
    data = b""
    while True:
        ready, _, _ = select.select([master], [], [], 30)
        if not ready:
            break
        try:
            chunk = os.read(master, 4096)
        except OSError:          # the terminal's other end closed
            break
        if not chunk:
            break
        data += chunk
    os.close(master)
    return proc.wait(timeout=60), data


def test_long_work_shows_progress_on_a_terminal_and_nothing_elsewhere(long_log, tmp_path):
    code, seen = _stderr_on_a_terminal("review", str(long_log))
    assert code == 0 and f"reading {long_log.name}".encode() in seen
    code, seen = _stderr_on_a_terminal("replay", str(long_log))
    assert code == 0 and b"replaying" in seen
    res = subprocess.run([*cli_command(), "review", str(long_log)], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0 and res.stderr == ""          # not a terminal: no bar
