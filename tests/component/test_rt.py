"""CPU pinning of the control cycle (sma_hil.rt) on this machine's real CPUs and processes."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading

import pytest
from support.harness import (
    HANG_S,
    cli_command,
    emulate_process,
    patient_timeouts,
    wait_for_cycles,
    wait_until,
)
from support.logs import read_topics

from sma_hil import rt

CPUS = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
needs_two = pytest.mark.skipif(len(CPUS) < 2, reason="needs two CPUs this process may run on "
                               f"(has {len(CPUS)})")


def _fifo_permitted() -> bool:
    with rt.fifo(1) as scheduling:
        return scheduling.startswith("SCHED_FIFO")


FIFO = _fifo_permitted()


def _allowed(pid: int, tid: int | None = None) -> set[int]:
    """The CPUs of a task, read back from /proc (independent of os.sched_getaffinity)."""
    path = f"/proc/{pid}/task/{tid or pid}/status"
    with open(path) as fh:
        m = re.search(r"^Cpus_allowed_list:\s*(\S+)", fh.read(), re.M)
    assert m is not None, path
    text = m.group(1)
    out: set[int] = set()
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.update(range(int(lo), int(hi or lo) + 1))
    return out


@needs_two
def test_cycle_cpu_picks_the_last_allowed_and_rejects_others():
    assert rt.cycle_cpu(-1) == CPUS[-1]
    assert rt.cycle_cpu(CPUS[0]) == CPUS[0]
    with pytest.raises(ValueError, match="not one this process may run on"):
        rt.cycle_cpu(max(CPUS) + 1000)


@needs_two
def test_pinned_holds_the_thread_on_one_cpu_and_restores_it():
    before = _allowed(os.getpid(), threading.get_native_id())
    seen: list[set[int]] = []
    with rt.pinned(CPUS[0]):
        seen.append(_allowed(os.getpid(), threading.get_native_id()))
        worker = threading.Thread(target=lambda: seen.append(
            _allowed(os.getpid(), threading.get_native_id())))
        worker.start()
        worker.join()
    assert seen == [{CPUS[0]}, {CPUS[0]}]          # a thread started inside inherits it
    assert _allowed(os.getpid(), threading.get_native_id()) == before


def test_pinned_none_changes_nothing():
    before = _allowed(os.getpid(), threading.get_native_id())
    with rt.pinned(None):
        assert _allowed(os.getpid(), threading.get_native_id()) == before


@needs_two
def test_keep_off_moves_a_process_off_the_cpu():
    # a child that lives until it is killed below (its sleep is its whole body, waited for by
    # nobody)
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        rt.keep_off(child.pid, CPUS[-1])
        assert _allowed(child.pid) == set(CPUS) - {CPUS[-1]}
    finally:
        child.kill()
        child.wait()
    rt.keep_off(child.pid, CPUS[-1])                # gone: nothing to do, no error


@needs_two
def test_keep_off_moves_the_threads_a_process_started_already():
    """The recorder's writer starts the live view's server threads before it is moved (the
    child's threads and itself sleep until it is killed: their sleeps are waited for by
    nobody; its printed line says they have started)."""
    child = subprocess.Popen(
        [sys.executable, "-c", "import threading, time; [threading.Thread(target=time.sleep, "
         "args=(30,), daemon=True).start() for _ in range(3)]; print(flush=True); "
         "time.sleep(30)"], stdout=subprocess.PIPE)
    try:
        assert child.stdout is not None and child.stdout.readline() == b"\n"
        threads = [int(t) for t in os.listdir(f"/proc/{child.pid}/task")]
        assert len(threads) == 4
        rt.keep_off(child.pid, CPUS[-1])
        assert [_allowed(child.pid, t) for t in threads] == [set(CPUS) - {CPUS[-1]}] * 4
    finally:
        child.kill()
        child.wait()


@needs_two
def test_a_real_run_puts_its_cycle_and_its_log_writer_on_different_cpus(tmp_path):
    """`sma-hil run` in real time: its main thread (the cycle) on loop.cpu alone and under
    SCHED_FIFO where permitted, the recorder's writer process on the other CPUs under normal
    scheduling, read from /proc while it runs; the log says what the cycle ran under."""
    log = tmp_path / "run.mcap"
    # the subject is where the cycle runs, not its timing: the patient timeouts keep a loaded
    # machine's stall from ending the run before it is looked at
    proc = subprocess.Popen([*cli_command(), "run", "--duration", "600", "-q",
                             "--config", patient_timeouts(tmp_path), "--log", str(log)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_cycles(log, 100, proc)           # the cycle runs: pinned, its writer moved

        def writer_pid() -> int | None:
            with open(f"/proc/{proc.pid}/task/{proc.pid}/children") as fh:
                kids = [int(k) for k in fh.read().split()]
            for kid in kids:
                with open(f"/proc/{kid}/cmdline", "rb") as fh:
                    if b"sma_hil.log.writer" in fh.read():
                        return kid
            return None

        writer = writer_pid()
        assert writer is not None, "no recorder writer process"
        assert _allowed(proc.pid) == {CPUS[-1]}
        assert _allowed(writer) == set(CPUS) - {CPUS[-1]}
        policy = os.sched_getscheduler(proc.pid)
        assert policy == (os.SCHED_FIFO if FIFO else os.SCHED_OTHER)
        assert os.sched_getscheduler(writer) == os.SCHED_OTHER
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=HANG_S)
    assert proc.returncode == 130, err
    (event,) = [e for e in read_topics(log)["/events"] if e["kind"] == "scheduling"]
    assert event["message"].startswith(f"cycle on CPU {CPUS[-1]}, ")
    assert ("SCHED_FIFO 50" in event["message"]) == FIFO


@pytest.mark.skipif(not FIFO, reason="SCHED_FIFO is not permitted to this process")
def test_fifo_runs_the_thread_under_sched_fifo_and_restores_it():
    before = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    with rt.fifo(20) as scheduling:
        assert scheduling == "SCHED_FIFO 20"
        assert os.sched_getscheduler(0) == os.SCHED_FIFO
        assert os.sched_getparam(0).sched_priority == 20
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before
    with rt.fifo(0) as scheduling:
        assert scheduling == "normal scheduling"
        assert os.sched_getscheduler(0) == before[0]


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0,
                    reason="needs root to drop to an unprivileged user")
def test_fifo_falls_back_to_normal_scheduling_where_not_permitted():
    """As an unprivileged user (nobody, RLIMIT_RTPRIO 0) the block runs, under normal
    scheduling, and says why."""
    code = ("import os, resource\n"
            "from sma_hil import rt\n"      # imported first: root's files are not nobody's
            "resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))\n"
            "os.setgid(65534); os.setuid(65534)\n"
            "with rt.fifo(50) as s:\n"
            "    print(os.sched_getscheduler(0) == os.SCHED_OTHER)\n"
            "    print(s)\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=30)
    assert res.returncode == 0, res.stderr
    other, line = res.stdout.splitlines()
    assert other == "True"
    assert line.startswith("normal scheduling: SCHED_FIFO 50 not permitted")


def test_unpinned_the_cycle_never_runs_under_sched_fifo(tmp_path):
    """Without a CPU of its own a real-time thread could starve the log writer: pin_cpu off
    means normal scheduling, whatever rt_priority says."""
    from sma_hil import config
    from sma_hil.runtime import session

    cfg = config.Config().replace(loop={"pin_cpu": False, "rt_priority": 50})
    outcome = session.execute(cfg, session.RunOptions(duration_s=0.3,
                                                      log=str(tmp_path / "run.mcap")))
    assert outcome.exit_code == 0
    (event,) = [e for e in read_topics(outcome.log_path)["/events"] if e["kind"] == "scheduling"]
    assert event["message"] == "cycle on any CPU, normal scheduling"


def test_the_emulated_rig_serves_under_sched_fifo_where_permitted():
    """`sma-hil emulate` in real time: the rig's thread (its main thread) under SCHED_FIFO at
    loop.rt_priority where permitted, as the host's cycle (a rig starved on a shared machine
    sends its samples late: docs/RELIABILITY.md), and its stderr says what it ran under; with
    --lockstep normal scheduling."""
    for lockstep in (False, True):
        with emulate_process(*(["--lockstep"] if lockstep else [])) as (proc, _device):
            want = os.SCHED_FIFO if FIFO and not lockstep else os.SCHED_OTHER
            wait_until(lambda pid=proc.pid, want=want: os.sched_getscheduler(pid) == want,
                       f"the rig's thread under policy {want}", proc)
        (line,) = [x for x in proc.err_text.splitlines() if "scheduling" in x]
        said = "SCHED_FIFO 50" if FIFO and not lockstep else "normal scheduling"
        assert line.startswith(f"sma-hil emulate: info: scheduling: the rig's thread under "
                               f"{said}"), line
