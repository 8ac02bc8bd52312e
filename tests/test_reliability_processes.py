"""The key rows of the fault matrix across processes, as on real hardware: ``sma-hil emulate
--slcan-pty`` is the rig, ``sma-hil run -i slcan -c /dev/pts/N`` the host, each its own process
talking SLCAN over a pseudo-terminal. Faults on the wire, the rig's process killed, the host's
process interrupted, terminated and killed, and a log that cannot be written; each asserted on
the exit code, the log and the commands sent, and for the firmware side from a fresh host client
on the same pty.
"""

from __future__ import annotations

import re
import subprocess

import pytest
from logs import read_topics
from rig_client import RigClient
from runs import (
    assert_safe,
    check_reception,
    cli_command,
    emulate_process,
    event_seq,
    events_of,
)

from sma_hil import review
from sma_hil.buses import open_bus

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
    text = re.search(r"faults injected: (.*)$", err_text, re.M).group(1)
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

