"""Shared pieces of the reliability tests: a run in-process, the emulator as its own process, and
the checks every case makes on what a run sent and logged.

The commands are checked on the wire: every PWM_CMD the host put on the bus (its /can/frames
"tx" record) is decoded with cantools straight from the DBC, independently of sma_hil's codec.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TypeVar

import can
import cantools
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from sma_hil import config
from sma_hil.log import review
from sma_hil.rig import protocol
from sma_hil.rig.buses import virtual_channel
from sma_hil.runtime import session
from support import reception
from support.logs import read_topics

CFG = config.Config()


def _load_dbc() -> cantools.database.can.Database:
    """The rig's DBC as cantools reads it (a CAN database)."""
    db = cantools.database.load_file(str(protocol.proto_dir() / protocol.DBC_NAME))
    assert isinstance(db, cantools.database.can.Database)
    return db


DBC = _load_dbc()


def run(tmp_path: Path, cfg: config.Config = CFG, name: str = "run.mcap",
        **options) -> tuple[session.RunOutcome, dict]:
    """``session.execute`` with a log in ``tmp_path``; the outcome and the log by topic."""
    outcome = session.execute(cfg, session.RunOptions(log=str(tmp_path / name), **options))
    return outcome, read_topics(outcome.log_path)


def wire_commands(topics: dict) -> list[dict]:
    """Every PWM_CMD the host sent, decoded from the DBC: duty, enable, answers_seq."""
    return protocol.decode_logged(topics["/can/frames"], "PWM_CMD", "tx", DBC)


def assert_safe(topics: dict, cfg: config.Config = CFG, *, final_zero: bool = True) -> None:
    """No command outside [0, V_max] in the log or on the wire; the last one 0 V, disabled."""
    volts = [m["voltage_V"] for m in topics["/rig/command"]]
    assert volts and all(0.0 <= v <= cfg.safety.V_max_V for v in volts)
    duty_max = (cfg.safety.V_max_V / cfg.pwm.V_supply_V) ** 2
    wire = wire_commands(topics)
    assert len(wire) == len(volts), "a command on the wire is missing from /rig/command"
    # the DBC's duty resolution is 1/65535; a clamped command may round up by half of it
    assert all(0.0 <= c["duty"] <= duty_max + 1e-5 for c in wire)
    if final_zero:
        assert volts[-1] == 0.0, "the last command was not 0 V"
        assert wire[-1]["duty"] == 0.0 and wire[-1]["enable"] == 0


def events_of(topics: dict, kind: str) -> list[dict]:
    return [e for e in topics["/events"] if e["kind"] == kind]


def rejected_reasons(topics: dict) -> dict[str, int]:
    """frame_rejected events by reason (the event message starts with ``reason:``)."""
    out: dict[str, int] = {}
    for e in events_of(topics, "frame_rejected"):
        why = e["message"].split(":", 1)[0]
        out[why] = out.get(why, 0) + 1
    return out


def injected(topics: dict) -> dict[str, int]:
    """The emulator's count per injected fault (the faults_injected event: ``k=v, ...``)."""
    (event,) = events_of(topics, "faults_injected")
    return {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", event["message"])}


def kernel_can_error() -> Exception | None:
    """Why this kernel cannot open a CAN socket (None when it can)."""
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (AttributeError, OSError) as exc:       # AttributeError: no AF_CAN on this OS
        return exc
    return None


def vcan_missing() -> str | None:
    """Why the kernel SocketCAN tests cannot run here (None when vcan0 and vcan1 are up)."""
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
            for name in ("vcan0", "vcan1"):
                sock.bind((name,))
    except (AttributeError, OSError) as exc:
        return (f"no kernel SocketCAN vcan0/vcan1 here ({exc}): tools/vcan/vcan-up.sh brings "
                "them up where the kernel has CAN; tools/vcan/vcan-vm -- python -m pytest -m vcan "
                "runs these tests in a VM where it has not")
    return None


def patient_timeouts(directory: Path, seconds: float = 0.5) -> str:
    """A configuration file giving the host's encoder timeout and the rig's watchdog
    ``seconds`` (the shipped 50 ms are for a bench machine: tests whose subject is not the
    timing run with these on a loaded or emulated CPU); its path."""
    path = directory / "patient.toml"
    path.write_text(f"[safety]\nencoder_timeout_s = {seconds}\n"
                    f"[emulator]\nwatchdog_s = {seconds}\n")
    return str(path)


def cli_command() -> list[str]:
    """How the tests start ``sma-hil``: the installed console script beside this Python (what
    a user runs), else ``python -m sma_hil``."""
    exe = shutil.which("sma-hil", path=os.path.dirname(sys.executable))
    return [exe] if exe else [sys.executable, "-m", "sma_hil"]


class ChildProcess(subprocess.Popen[str]):
    """A child process (text mode) whose stderr, once :func:`interrupt` ended it, is in
    ``err_text``."""

    err_text: str = ""


@contextmanager
def emulate_process(*args: str) -> Iterator[tuple[ChildProcess, str]]:
    """``sma-hil emulate --slcan-pty ARGS`` as its own process; yields (process, device).

    On exit the process gets SIGINT (if still alive) and its stderr is kept in ``proc.err_text``.
    """
    proc = ChildProcess([*cli_command(), "emulate", "--slcan-pty", *args],
                        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        match = re.search(r"/dev/pts/\d+", line)
        assert match, f"no pty path in {line!r}"
        yield proc, match.group(0)
    finally:
        interrupt(proc, 10)


def interrupt(proc: ChildProcess, timeout_s: float) -> None:
    """SIGINT ``proc`` if it still runs and wait for it (SIGKILL after ``timeout_s``); its
    stderr is kept in ``proc.err_text``."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        _, proc.err_text = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, proc.err_text = proc.communicate()


@contextmanager
def rig_thread(cfg: config.Config = CFG, **kwargs):
    """An Emulator serving in a thread on a fresh virtual channel; yields (emulator, channel)."""
    from sma_hil.rig.emulator import Emulator

    channel = virtual_channel()
    bus = can.Bus(interface="virtual", channel=channel)
    emulator = Emulator(cfg, bus, **kwargs)
    stop = threading.Event()
    thread = threading.Thread(target=emulator.serve, args=(stop,), daemon=True)
    thread.start()
    try:
        yield emulator, channel
    finally:
        stop.set()
        thread.join(5)
        bus.shutdown()


def timed(path: str | Path, topic: str) -> list[tuple[int, dict]]:
    """(log_time_ns, message) of every message on ``topic``, read with the mcap library."""
    with open(path, "rb") as fh:
        return [(m.log_time, json.loads(m.data)) for _, _, m in
                make_reader(fh).iter_messages(topics=[topic], log_time_order=True)]


def event_seq(path: str | Path, kind: str, cfg: config.Config = CFG) -> list[int]:
    """The samples the ``kind`` events of a lockstep run belong to: lockstep log times are
    sample 0's plus k * dt (docs/LOG.md), so k = (t - t0) * rate."""
    t0 = timed(path, "/rig/encoder")[0][0]
    return [round((t - t0) * cfg.loop.rate_Hz / 1e9) for t, e in timed(path, "/events")
            if e["kind"] == kind]


def _missing_samples(message: str) -> int:
    """The samples a ``sample_missing`` event's message counts ("N sample(s) missing ...")."""
    m = re.match(r"(\d+) sample", message)
    assert m is not None, message
    return int(m.group(1))


def check_reception(path: Path, topics: dict, spec: str, end_seq: int,
                    injected_counts: dict[str, int]) -> reception.Reception:
    """A run with frame faults ``spec`` took exactly the frames :mod:`reception` works out, logged
    one event per rejected frame (with its reason) and per gap, counted them in the summary and
    sent nothing unsafe; ``injected_counts`` is what the emulator says it injected."""
    want = reception.expected(spec, end_seq)
    assert [m["seq"] for m in topics["/rig/encoder"]] == want.taken
    assert rejected_reasons(topics) == dict(want.rejected)
    gaps = events_of(topics, "sample_missing")
    assert len(gaps) == want.gaps
    assert sum(_missing_samples(e["message"]) for e in gaps) == want.missing
    # the emulator injected what the replayed stream did, plus what it sent after the host's
    # last sample and before the host's stop reached it
    for kind, n in want.injected.items():
        assert n <= injected_counts[kind] <= n + 3, (kind, injected_counts)
    summary = review.summary(path)
    assert summary["frames"]["rejected"] == sum(want.rejected.values())
    assert summary["events"].get("sample_missing", 0) == want.gaps
    assert summary["events"].get("trip", 0) == 0
    assert summary["cycles"] == len(want.taken)
    assert_safe(topics)
    return want


T = TypeVar("T")

#: How long a test waits for a state before it calls the run hung: never the expected time of
#: anything (tests wait for events), only a bound on a hang, generous for a loaded machine.
HANG_S = 180.0


def wait_until(state: Callable[[], T], what: str, proc: subprocess.Popen | None = None,
               timeout_s: float = HANG_S, poll_s: float = 0.05) -> T:
    """Poll ``state()`` until it returns something true, and return it. If ``proc`` ends
    first, or ``timeout_s`` passes (a hang), fail with ``what`` and how ``proc`` ended and
    what it printed (killing it if it still runs)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = state()
        if value:
            return value
        if (proc is not None and proc.poll() is not None) or time.monotonic() > deadline:
            break
        time.sleep(poll_s)
    detail = ""
    if proc is not None:
        if proc.poll() is None:
            proc.kill()
        out, err = proc.communicate(timeout=30)
        detail = f" (exit code {proc.returncode}):\n{out}\n{err}"
    raise AssertionError(f"{what} did not happen{detail}")


def proc_state(pid: int, tid: int | None = None) -> str:
    """The state letter /proc gives process ``pid`` (its thread ``tid``): R running, S
    sleeping, T stopped, Z a zombie, ...; "" once it is gone."""
    try:
        with open(f"/proc/{pid}/task/{tid or pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return ""


def wait_stopped(pid: int) -> None:
    """Wait until process ``pid`` is stopped (its /proc state T): a SIGSTOP is delivered
    asynchronously, and a process not yet stopped still runs."""
    wait_until(lambda: proc_state(pid) in ("T", "t"), f"process {pid} stopping (/proc state T)",
               poll_s=0.01)


def stop(pid: int) -> None:
    """SIGSTOP process ``pid`` and wait until it is stopped."""
    os.kill(pid, signal.SIGSTOP)
    wait_stopped(pid)


def gone(pid: int, *, group: bool = False) -> bool:
    """No process ``pid`` exists, not even a zombie (signal 0 finds none); with ``group``, no
    process of the process group ``pid``."""
    try:
        (os.killpg if group else os.kill)(pid, 0)
    except ProcessLookupError:
        return True
    return False


def catches(pid: int, sig: int) -> bool:
    """Process ``pid`` has a handler of its own for ``sig`` (the SigCgt mask of
    /proc/PID/status); False once it is gone."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            status = fh.read()
    except (FileNotFoundError, ProcessLookupError):
        return False
    mask = next(line.split()[1] for line in status.splitlines() if line.startswith("SigCgt:"))
    return bool(int(mask, 16) & (1 << (sig - 1)))


def has_open(pid: int, path: str | Path) -> bool:
    """Process ``pid`` has ``path`` open (one of its /proc/PID/fd links leads to it)."""
    want = os.path.realpath(path)
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except (FileNotFoundError, ProcessLookupError):
        return False
    for fd in fds:
        try:
            if os.readlink(f"/proc/{pid}/fd/{fd}") == want:
                return True
        except OSError:                 # closed meanwhile
            continue
    return False


def then(state: Callable[[], object], what: str, action: Callable[[], object]) -> threading.Thread:
    """From a thread (daemon, started here): once ``state()`` is true (:func:`wait_until`), do
    ``action()``; the thread, to join."""
    thread = threading.Thread(target=lambda: (wait_until(state, what), action()), daemon=True,
                              name=f"then: {what}")
    thread.start()
    return thread


def logged_cycles(log: str | Path, at_least: int) -> bool:
    """Whether a run's log holds ``at_least`` cycles (/loop/timing messages) on disk so far
    (its writer flushes every ``log.flush_interval_s``): read with the mcap library's stream
    reader from the start, up to the ``at_least``-th, so a long log costs no more than its
    first ``at_least`` cycles; False while not even its head is written."""
    channels: dict[int, str] = {}
    count = 0
    try:
        with open(log, "rb") as fh:
            for record in StreamReader(fh).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message) and \
                        channels.get(record.channel_id) == "/loop/timing":
                    count += 1
                    if count >= at_least:
                        return True
    except Exception:   # the file ends where the writer is (or is not there yet)
        pass
    return False


def wait_for_cycles(log: str | Path, n: int, proc: subprocess.Popen,
                    timeout_s: float = HANG_S) -> None:
    """Wait until the run ``proc`` has logged ``n`` cycles on disk: its log is open, its
    stream has started and it handles signals (it installs its handlers before it opens the
    log); if it ends first, the failure shows how it ended and what it printed."""
    wait_until(lambda: logged_cycles(log, n), f"the run reaching {n} logged cycles", proc,
               timeout_s, poll_s=0.25)
