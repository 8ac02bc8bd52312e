"""The real-time loop end to end: closed-loop control, the estimator tracking the truth,
safety trips, signals, and the default run from the console script."""

from __future__ import annotations

import io
import math
import os
import re
import signal
import subprocess
import tempfile
import time

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support.harness import (
    HANG_S,
    cli_command,
    patient_timeouts,
    run,
    wait_for_cycles,
    wire_commands,
)
from support.logs import event_kinds, metadata, read_topics

from sma_hil import config, estimation
from sma_hil.control import Controller, OpenLoop
from sma_hil.control.safety import Supervisor
from sma_hil.plant import model
from sma_hil.rig import protocol
from sma_hil.rig.buses import virtual_channel
from sma_hil.runtime import session

CFG = config.Config()
V_MAX = CFG.safety.V_max_V
#: The documented closed-loop behaviour: a 0.2 rad step is reached within 0.02 rad by 10 s.
STEP_TOL_RAD, STEP_TIME_S = 0.02, 10.0


def by_seq(messages: list[dict], field: str) -> dict[int, float]:
    return {m["seq"]: m[field] for m in messages}


def assert_reaches_step(topics: dict, duration_s: float) -> None:
    truth = topics["/plant/truth"]
    dt = 1.0 / CFG.loop.rate_Hz
    late = [m["theta_rad"] for m in truth if m["seq"] * dt >= STEP_TIME_S]
    assert late and max(abs(t - 0.2) for t in late) < STEP_TOL_RAD
    est = by_seq(topics["/ekf/state"], "theta_rad")
    errors = [est[m["seq"]] - m["theta_rad"] for m in truth if m["seq"] in est]
    assert len(errors) > 0.99 * duration_s / dt
    assert math.sqrt(np.mean(np.square(errors))) < 5e-4


def assert_safe_commands(topics: dict) -> None:
    volts = [m["voltage_V"] for m in topics["/rig/command"]]
    assert volts and all(0.0 <= v <= V_MAX for v in volts)
    assert volts[-1] == 0.0, "the last command was not 0 V"


def test_pid_step_lockstep_virtual(tmp_path):
    outcome, topics = run(tmp_path, lockstep=True, controller="pid",
                          reference="step:theta=0.2", duration_s=15.0)
    assert outcome.exit_code == 0, outcome
    assert_reaches_step(topics, 15.0)
    assert_safe_commands(topics)
    assert outcome.stats.deadline_misses == 0


def test_pid_step_lockstep_across_processes_over_slcan(tmp_path):
    emu = subprocess.Popen([*cli_command(), "emulate", "--slcan-pty"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        device = re.search(r"/dev/pts/\d+", emu.stdout.readline()).group(0)
        log = tmp_path / "slcan.mcap"
        res = subprocess.run([*cli_command(), "run", "-i", "slcan", "-c", device,
                              "--lockstep", "--controller", "pid", "--reference",
                              "step:theta=0.2", "--duration", "15", "--log", str(log), "-q"],
                             capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stdout + res.stderr
    finally:
        emu.send_signal(signal.SIGINT)
        emu.communicate(timeout=10)
    topics = read_topics(log)
    assert_reaches_step(topics, 15.0)
    assert_safe_commands(topics)
    assert "slcan" in metadata(log)["sma_hil"]["bus"].lower()


def test_the_embedded_rigs_truth_is_exact_and_off_the_bus(tmp_path):
    """The embedded rig hands its truth to the loop, not to EMU_TRUTH frames: every sample's
    true state is logged exactly as an independent run of the plant model gives it under the
    commands the rig received (decoded from the logged PWM_CMD frames)."""
    outcome, topics = run(tmp_path, lockstep=True, duration_s=1.0, profile="constant:volts=9")
    codec = protocol.load()
    cmd, truth_ids = codec["PWM_CMD"], {codec["EMU_TRUTH_A"].frame_id,
                                        codec["EMU_TRUTH_B"].frame_id}
    assert not [f for f in topics["/can/frames"] if f["id"] in truth_ids]
    p = model.Params.from_config(CFG)
    volts = {}
    for f in topics["/can/frames"]:
        if f["dir"] == "tx" and f["id"] == cmd.frame_id:
            v = cmd.decode(bytes.fromhex(f["data_hex"])).values
            volts[v["answers_seq"]] = model.duty_to_volts(p, v["duty"]) if v["enable"] else 0.0
    truth = sorted(topics["/plant/truth"], key=lambda m: m["seq"])
    assert [m["seq"] for m in truth] == list(range(outcome.stats.cycles))
    s = model.initial_state(p)
    for m in truth:
        assert (m["theta_rad"], m["omega_rad_s"], m["sigma_MPa"], m["temp_C"], m["xi"]) == (
            s.theta_rad, s.omega_rad_s, s.sigma_Pa / 1e6, s.temp_C, s.xi), m["seq"]
        s = model.step(p, s, volts[m["seq"]], 1.0 / CFG.loop.rate_Hz)


def test_lockstep_runs_are_bit_for_bit_reproducible(tmp_path):
    _, a = run(tmp_path, name="a.mcap", lockstep=True, duration_s=3.0,
               profile="constant:volts=9")
    _, b = run(tmp_path, name="b.mcap", lockstep=True, duration_s=3.0,
               profile="constant:volts=9")
    for topic in ("/rig/encoder", "/rig/command", "/ekf/state", "/plant/truth"):
        assert a[topic] == b[topic], topic


@pytest.mark.parametrize("cause,cfg,options", [
    ("over_temperature", CFG.replace(safety={"T_max_C": 45.0}),
     {"profile": "constant:volts=9"}),
    ("encoder_timeout", CFG, {"faults": "stop_after=800"}),
    ("estimator_divergence", CFG, {"faults": "slip_at_s=1,slip_counts=50"}),
    ("rig_fault", CFG, {"faults": "sag_at_s=0.5,sag_for_s=5,sag_V=8"}),
])
@pytest.mark.parametrize("lockstep", [True, False])
def test_each_trip_fires_on_its_cause_and_ends_at_zero_volts(tmp_path, cause, cfg, options,
                                                            lockstep):
    outcome, topics = run(tmp_path, cfg, lockstep=lockstep, duration_s=4.0, **options)
    assert outcome.trip == cause, (outcome.trip, outcome.trip_detail)
    assert outcome.exit_code == session.EXIT_TRIPPED
    trips = [e for e in topics["/events"] if e["kind"] == "trip"]
    assert len(trips) == 1 and trips[0]["message"].startswith(cause)
    assert_safe_commands(topics)


class _Wild(Controller):
    """A controller that outputs whatever it is given, including nonsense."""

    name = "wild"

    def __init__(self, outputs: list[float]) -> None:
        self.outputs = outputs

    def output(self, t_s: float, theta_rad: float, omega_rad_s: float) -> float:
        return self.outputs[int(round(t_s * 1000)) % len(self.outputs)]


@settings(max_examples=15, deadline=None)
@given(st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                          st.floats(-1e3, 1e3)), min_size=1, max_size=50))
def test_no_command_outside_limits_for_any_controller_output(outputs):
    sup = Supervisor(CFG.safety)
    assert all(0.0 <= sup.clamp(v) <= V_MAX for v in outputs)
    with tempfile.TemporaryDirectory() as tmp, session.Run(
            CFG, session.RunOptions(log=f"{tmp}/wild.mcap", lockstep=True, duration_s=0.2),
            controller=_Wild(outputs), out=io.StringIO()) as wild:
        outcome = wild.execute()
        seen = [m["duty"] for m in wire_commands(read_topics(outcome.log_path))]
    max_duty = (V_MAX / CFG.pwm.V_supply_V) ** 2
    assert len(seen) >= 200
    assert all(0.0 <= d <= max_duty + 2e-5 for d in seen)
    assert seen[-1] == 0.0


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signals_send_zero_volts_and_close_a_valid_log(tmp_path, sig, code):
    log = tmp_path / "sig.mcap"
    # the subject is the signal, not the timing: the patient timeouts keep a loaded machine's
    # stall from tripping the run (the rig's 50 ms watchdog) before the signal comes
    proc = subprocess.Popen([*cli_command(), "run", "--duration", "600", "--config",
                             patient_timeouts(tmp_path), "--profile", "constant:volts=8",
                             "--log", str(log), "-q"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # the signal once the run is in its loop, whatever the machine's load: before, during
    # the interpreter's imports, it was a KeyboardInterrupt, a traceback and no log
    wait_for_cycles(log, 1001, proc)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=HANG_S)
    assert proc.returncode == code, out + err
    assert "Traceback" not in err
    topics = read_topics(log)  # CRCs validated
    assert_safe_commands(topics)
    kinds = event_kinds(topics)
    assert "start" in kinds and "stop" in kinds
    assert len(topics["/rig/encoder"]) > 1000
    assert "stopped by" in out


def test_default_run_from_the_console_script(cli, tmp_path):
    res = cli("run", "--duration", "3", cwd=tmp_path, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    logs = list((tmp_path / "runs").glob("*.mcap"))
    assert len(logs) == 1
    topics = read_topics(logs[0])
    assert len(topics["/rig/encoder"]) >= 2990
    assert len(topics["/plant/truth"]) >= 2990
    assert_safe_commands(topics)
    assert "rms" in res.stdout.lower()
    meta = metadata(logs[0])["sma_hil"]
    assert config.loads(meta["config"]).estimator.kind == "coupled"


@pytest.mark.parametrize("args", [
    ["--rate", "5000"], ["--profile", "bogus"], ["--estimator", "ukf"], ["-i", "nonsense"],
    ["-i", "slcan", "-c", "/dev/does-not-exist"], ["--log", "/proc/forbidden/x.mcap"],
    ["--faults", "drop=7"], ["--controller", "pid", "--reference", "ramp"],
])
def test_run_bad_input_exit_2(cli, args, tmp_path):
    res = cli("run", "--duration", "1", *args, cwd=tmp_path, timeout=60)
    assert res.returncode == 2, res.stdout + res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert not os.path.exists(tmp_path / "runs") or not list((tmp_path / "runs").glob("*.mcap"))


def test_an_extended_frame_is_never_taken_for_the_rigs():
    """An ENCODER payload under an extended id (another node's frame on a shared bus) is
    rejected as unknown_id, not taken as a sample (PROTOCOL.md: standard ids only)."""
    class Events:
        """The loop's signals, only the events kept."""

        def __init__(self) -> None:
            self.events: list[tuple[str, str]] = []

        def event(self, log_time_ns, level, kind, message):
            self.events.append((kind, message))

        def __getattr__(self, name):
            return lambda *args: None

    codec = protocol.load()
    bus = can.Bus(interface="virtual", channel=virtual_channel())
    sink = Events()
    loop = session.assemble(CFG, bus, estimator=estimation.make_estimator(CFG, 0.001),
                            controller=OpenLoop(lambda t: 0.0), recorder=sink, codec=codec)
    enc = codec["ENCODER"]
    data = enc.encode({"counts": 0, "rig_time_us": 0, "fault": 0, "pwm_active": 0,
                       "lockstep": 0}, counter=1)
    try:
        loop.handle(can.Message(arbitration_id=enc.frame_id, data=data, is_extended_id=True),
                    time.perf_counter())
        assert loop.stats.rejected == {"unknown_id": 1} and loop.last_seq == -1
        assert sink.events[0][0] == "frame_rejected"
    finally:
        bus.shutdown()
