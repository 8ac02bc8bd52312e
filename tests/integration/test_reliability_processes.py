"""The key rows of the fault matrix across processes, as on real hardware: ``sma-hil emulate
--slcan-pty`` is the rig, ``sma-hil run -i slcan -c /dev/pts/N`` the host, each its own process
talking SLCAN over a pseudo-terminal. Faults on the wire, the rig's process killed, the host's
process interrupted, terminated and killed, and a log that cannot be written; each asserted on
the exit code, the log and the commands sent, and for the firmware side from a fresh host client
on the same pty.
"""

from __future__ import annotations

import re
import resource
import signal
import subprocess

import pytest
from support.harness import (
    CFG,
    assert_safe,
    check_reception,
    cli_command,
    emulate_process,
    event_seq,
    events_of,
    patient_timeouts,
    timed,
    wait_for_cycles,
    wait_until,
)
from support.logs import read_topics
from support.rig_client import RigClient

from sma_hil.log import reader, review
from sma_hil.log.replay import replay
from sma_hil.rig.buses import open_bus

pytestmark = pytest.mark.slow
HOT_TOML = "[plant]\ntemp0_C = 70.0\n"
END_SEQ = 3000


def host(device: str, log, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """``sma-hil run -i slcan -c DEVICE --log LOG -q ARGS`` to its end."""
    return subprocess.run([*cli_command(), "run", "-i", "slcan", "-c", device, "--log", str(log),
                           "-q", *args], capture_output=True, text=True, timeout=timeout)


def host_process(device: str, log, *args: str) -> subprocess.Popen:
    return subprocess.Popen([*cli_command(), "run", "-i", "slcan", "-c", device, "--log",
                             str(log), "-q", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def emulator_injected(err_text: str) -> dict[str, int]:
    """The emulator process's closing line: ``faults injected: drop 300, corrupt 5``."""
    m = re.search(r"faults injected: (.*)$", err_text, re.M)
    assert m is not None, err_text
    text = m.group(1)
    return {k: int(v) for k, v in re.findall(r"(\w+) (\d+)", text)}


def fresh_client(device: str) -> RigClient:
    """A new host on the rig's pty, as after a restart of the host machine."""
    return RigClient(open_bus("slcan", device, 1_000_000))


@pytest.fixture
def hot(tmp_path):
    path = tmp_path / "hot.toml"
    path.write_text(HOT_TOML)
    return str(path)


@pytest.mark.parametrize("spec", ["drop=0.1,seed=2", "corrupt=0.05,seed=6"],
                         ids=["drop 10%", "corrupt 5%"])
def test_frame_faults_across_processes(tmp_path, hot, spec):
    log = tmp_path / "run.mcap"
    with emulate_process("--config", hot, "--faults", spec) as (rig, device):
        res = host(device, log, "--config", hot, "--lockstep", "--profile", "constant:volts=9",
                   "--duration", "3")
    assert res.returncode == 0, res.stdout + res.stderr
    topics = read_topics(log)
    check_reception(log, topics, spec, END_SEQ, emulator_injected(rig.err_text))


def test_spikes_are_gated_across_processes(tmp_path, hot):
    log = tmp_path / "run.mcap"
    with emulate_process("--config", hot, "--faults", "spike=0.01,seed=12") as (rig, device):
        res = host(device, log, "--config", hot, "--lockstep", "--profile", "constant:volts=9",
                   "--duration", "3")
    assert res.returncode == 0, res.stdout + res.stderr
    topics = read_topics(log)
    gated = [int(re.match(r"sample (\d+):", e["message"]).group(1))
             for e in events_of(topics, "sample_gated")]
    spikes = emulator_injected(rig.err_text)["spike"]
    assert len(gated) > 10 and len(gated) <= spikes <= len(gated) + 3
    assert review.summary(log)["events"]["sample_gated"] == len(gated)
    assert_safe(topics)


def test_supply_sag_trips_across_processes(tmp_path, hot):
    log = tmp_path / "run.mcap"
    with emulate_process("--config", hot, "--faults", "sag_at_s=1,sag_for_s=0.5,sag_V=8") as (
            rig, device):
        res = host(device, log, "--config", hot, "--lockstep", "--profile", "constant:volts=9",
                   "--duration", "3")
    assert res.returncode == 3, res.stdout + res.stderr
    assert "safety trip: rig_fault" in res.stdout
    topics = read_topics(log)
    assert event_seq(log, "trip") == [1000]
    assert [m["seq"] for m in topics["/rig/encoder"]][-1] == 1000
    assert "rig_supply_low: supply 8.00 V at sample 1000" in rig.err_text
    assert_safe(topics)


@pytest.mark.parametrize("lockstep", [False, True], ids=["real time", "lockstep"])
def test_the_rig_process_killed_mid_run_trips_within_the_timeout(tmp_path, lockstep):
    """SIGKILL the emulator mid-run: its pty closes and no frame comes, so the host trips
    encoder_timeout once the encoder timeout has passed (1 s in lockstep); or, when the kill
    catches it answering the rig's last frame, its write to the closed pty fails and it trips
    bus_error at once. Either way it exits 3 and closes a valid log; the final 0 V cannot be
    sent (the rig is gone): safe_stop_failed is logged."""
    log = tmp_path / "run.mcap"
    # in real time the timeouts at 0.5 s: a loaded machine's stall must not trip the run (the
    # rig's watchdog, the host's encoder timeout) before the kill
    patient = patient_timeouts(tmp_path)
    timeout_s = 1.0 if lockstep else 0.5
    with emulate_process("--config", patient) as (rig, device):
        run = host_process(device, log, "--profile", "constant:volts=8", "--duration", "600",
                           "--config", patient, *(["--lockstep"] if lockstep else []))
        wait_for_cycles(log, 1001, run)
        rig.kill()
        out, err = run.communicate(timeout=30)
    assert rig.returncode == -signal.SIGKILL
    assert run.returncode == 3, out + err
    assert "Traceback" not in err
    assert reader.read_log(log).recovery is None          # complete: footer and index
    topics = read_topics(log)
    (trip,) = events_of(topics, "trip")
    cause = trip["message"].split(":", 1)[0]
    assert f"safety trip: {cause}" in out
    assert "the final 0 V could not be sent: the rig's own watchdog drives 0 V" in \
        " ".join(out.split())
    if cause == "encoder_timeout":
        silent_ms = int(re.search(r"for (\d+) ms", trip["message"]).group(1))
        assert timeout_s * 1e3 <= silent_ms < timeout_s * 1e3 + 100
    else:
        assert trip["message"] == "bus_error: bus failed: Could not write to serial device"
    if not lockstep:                                         # wall-clock log times
        last_rx = timed(log, "/rig/encoder")[-1][0]
        trip_t = next(t for t, e in timed(log, "/events") if e["kind"] == "trip")
        assert (trip_t - last_rx) / 1e9 < timeout_s + 0.1
    assert len(topics["/rig/encoder"]) > 1000
    assert len(events_of(topics, "safe_stop_failed")) == 1
    assert "0 V could not be sent" in events_of(topics, "stop")[0]["message"]
    assert_safe(topics, final_zero=False)


def rig_after_watchdog(device: str) -> tuple[dict, list[dict], list[float]]:
    """From a fresh host client: the rig's first RIG_STATUS with its watchdog fault (waited
    for, however long the loaded machine takes; any other status first fails at once), then
    its next 300 ENCODER frames and the true wire temperature the emulator sent with them, all
    sent after the fault."""
    client = fresh_client(device)
    try:
        def faulted() -> dict | None:
            d = client.recv(0.1)
            if d is not None and d.message == "RIG_STATUS" and d.values["state"] != 2:
                return d.values
            return None
        status = wait_until(faulted, "a RIG_STATUS after the host's kill")
        assert status is not None
        client.truth.clear()
        frames: list[dict] = []

        def collected() -> bool:
            d = client.recv(0.1)
            if d is not None and d.message == "ENCODER":
                frames.append(d.values)
            return len(frames) >= 300

        wait_until(collected, "300 ENCODER frames after the rig's fault", poll_s=0.0)
        temps = [t["temp_C"] for t in client.truth if t["message"] == "EMU_TRUTH_B"]
        return status, frames, temps
    finally:
        client.bus.shutdown()


def test_the_runtime_killed_leaves_the_rig_to_its_watchdog(tmp_path):
    """SIGKILL the host mid-run (real time, 8 V on the wire): the emulated firmware hears no
    command for its watchdog time and drives 0 V by itself. A fresh host client on the same pty
    finds it in FAULT with fault_watchdog set, the PWM stage off, the wire cooling; the killed
    run's log is recoverable by review."""
    log = tmp_path / "run.mcap"
    # Both timeouts at 0.5 s: a stall of this shared machine must not end the run before the
    # kill (the rig's watchdog at its shipped 50 ms is timed in-process by test_reliability's
    # bus-shut-down case; here the subject is that a separate firmware acts on its own).
    patient = patient_timeouts(tmp_path)
    with emulate_process("--config", patient) as (rig, device):
        run = host_process(device, log, "--profile", "constant:volts=8", "--duration", "60",
                           "--config", patient)
        wait_for_cycles(log, 2000, run)
        run.kill()
        run.wait(10)
        assert run.returncode == -signal.SIGKILL
        status, frames, temps = rig_after_watchdog(device)
    state = {v: k for k, v in {"boot": 0, "idle": 1, "running": 2, "fault": 3}.items()}
    recovered = reader.read_log(log)
    # a rig found idle means the run stopped it before the kill: its events say why
    why = [f"{e.kind}: {e.message}" for e in recovered.events if e.level != "info"]
    assert state[status["state"]] == "fault" and status["fault_watchdog"] == 1, why
    assert all(f["pwm_active"] == 0 and f["fault"] == 1 for f in frames)
    assert temps[-1] < temps[0], "the wire is still heated"
    assert "rig_watchdog: no valid PWM_CMD for 500 ms: 0 V" in rig.err_text
    assert "watchdog trips 1" in rig.err_text
    # The recorder's writer process outlives the killed run: it sees its input end, logs that
    # and finishes the file (a truncated file, were it killed too, is recovered by review:
    # tests/test_recorder_kill.py).
    assert recovered.recovery is None
    assert [e.kind for e in recovered.events][-1] == "recorder_input_lost"
    assert len(recovered.series["/loop/timing"]) >= 2000       # what was handed over
    res = subprocess.run([*cli_command(), "review", str(log), "--json"], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0 and res.stderr == ""
    volts = recovered.series["/rig/command"]["voltage_V"]
    assert ((volts >= 0) & (volts <= CFG.safety.V_max_V)).all()
    # what was recovered is whole: the online estimates replay to the bit from it
    assert all(d == 0.0 for d in replay(recovered).max_diff_online.values())


@pytest.mark.parametrize("sig,code,lockstep", [(signal.SIGTERM, 143, False),
                                               (signal.SIGINT, 130, True)],
                         ids=["SIGTERM real time", "SIGINT lockstep"])
def test_the_runtime_stopped_by_a_signal_leaves_the_rig_idle(tmp_path, sig, code, lockstep):
    """SIGINT or SIGTERM of the host over the pty: the run sends its 0 V command and
    RIG_CONTROL stop, exits 128 + the signal and closes a valid log; a fresh client finds the
    rig IDLE, no fault flag, the PWM stage off."""
    log = tmp_path / "run.mcap"
    # the subject is the signal, not the timing: a 2-core CI machine under load may stall a
    # process for tens of ms, which the default 50 ms timeouts would rightly trip on
    patient = patient_timeouts(tmp_path)
    with emulate_process("--config", patient) as (rig, device):
        run = host_process(device, log, "--config", patient, "--profile",
                           "constant:volts=8", "--duration", "600",
                           *(["--lockstep"] if lockstep else []))
        wait_for_cycles(log, 2000, run)
        run.send_signal(sig)
        out, err = run.communicate(timeout=30)
        assert run.returncode == code, out + err
        client = fresh_client(device)
        try:
            status = client.wait_status(2.0)
            with pytest.raises(TimeoutError):   # stopped: the rig streams no ENCODER frames
                client.next_encoder(timeout=0.3)
        finally:
            client.bus.shutdown()
    assert "Traceback" not in err and "stopped by" in out
    assert status["state"] == 1 and not (status["fault_watchdog"] or status["fault_supply_low"])
    assert reader.read_log(log).recovery is None
    topics = read_topics(log)
    assert_safe(topics)
    assert "0 V sent" in events_of(topics, "stop")[0]["message"]
    assert "rig_stop" in rig.err_text and "watchdog trips 0" in rig.err_text


def test_a_log_that_cannot_be_written_is_exit_2_before_anything_is_sent(tmp_path):
    """Every way the log's path can fail at the start (its directory cannot be made, the file
    cannot be created, the path is a directory, the disk is full at the first write) is one
    line and exit code 2, and the rig on the other end of the pty never hears a frame."""
    (tmp_path / "taken.mcap").mkdir()
    (tmp_path / "full.mcap").symlink_to("/dev/full")
    logs = {"/proc/forbidden/x.mcap": "the directory /proc/forbidden does not exist",
            "/proc/self/x.mcap": "cannot write",
            str(tmp_path / "taken.mcap"): "is a directory",
            str(tmp_path / "full.mcap"): "No space left on device"}
    with emulate_process() as (rig, device):
        for log, words in logs.items():
            res = host(device, log, "--duration", "5", "--force")
            assert res.returncode == 2, (log, res.stdout, res.stderr)
            (line,) = res.stderr.strip().splitlines()
            assert words in line and res.stdout == "", (log, line)
    assert " 0 samples, 0 ENCODER frames sent, 0 commands applied" in rig.err_text
    assert "rig_start" not in rig.err_text and "rejected: none" in rig.err_text


def _file_size_limit(limit_bytes: int):
    def apply() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)      # writes fail with EFBIG instead
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))
    return apply


@pytest.mark.parametrize("limit_bytes", [300_000, 20_000], ids=["after chunks", "before any"])
def test_the_disk_filling_mid_run_is_reported_and_the_run_ends_at_zero_volts(tmp_path,
                                                                            limit_bytes):
    """The log stops growing at a file size limit (the disk is full), after some chunks or
    before the first. The run carries on to its end at 0 V (the control does not depend on the
    log), then says the log is incomplete and exits 4; what was written is recoverable."""
    log = tmp_path / "run.mcap"
    with emulate_process() as (rig, device):
        res = subprocess.run([*cli_command(), "run", "-i", "slcan", "-c", device, "--lockstep",
                              "--duration", "5", "--log", str(log), "-q"], capture_output=True,
                             text=True, timeout=120, preexec_fn=_file_size_limit(limit_bytes))
    assert res.returncode == 4, res.stdout + res.stderr
    # the rig applied all 5001 cycles' commands and the final 0 V, then took the stop
    assert "5002 commands applied, watchdog trips 0" in rig.err_text
    assert re.search(r"rig_stop: sample stream stopped at sample 500[01]\n", rig.err_text)
    # stderr: only the run's opening line, what it drives
    assert re.fullmatch(r"sma-hil run: slcan /dev/pts/\d+; profile switching-step; V_max 10 V; "
                        r"5 s in lockstep; log \S+\n", res.stderr), res.stderr
    text = " ".join(res.stdout.split())
    assert "sma-hil run completed after 5001 cycles" in text
    assert re.search(r"the log is incomplete: the recorder stopped \(OSError: \[Errno 27\] File "
                     r"too large; \d+ messages not written\)", text)
    assert log.stat().st_size == limit_bytes
    if limit_bytes == 20_000:
        assert "no review:" in text and "truncated before the first complete chunk" in text
        return
    recovered = reader.read_log(log)
    assert recovered.recovery is not None
    assert 100 < len(recovered.series["/loop/timing"]) < 5001
    volts = recovered.series["/rig/command"]["voltage_V"]
    assert ((volts >= 0) & (volts <= CFG.safety.V_max_V)).all()
