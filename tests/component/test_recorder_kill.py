"""A recording process killed with SIGKILL mid-way: its writer process still finishes a valid
file, losing only what the recorder had not yet passed on (at most about 50 ms); if the writer
is killed too, the file is truncated and review recovers it, losing at most about one flush
interval (1 s) of the tail."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from support.harness import gone, wait_until
from support.logs import event_kinds, read_topics

from sma_hil.log import reader

RECORD_AT_1KHZ = r"""
import sys, time
from sma_hil.log.recorder import Recorder

rec = Recorder(sys.argv[1], config_toml="", bus="kill-test", flush_interval_s=1.0)
rec.start()
print("writer", rec.writer_pid, flush=True)
full = sys.argv[2] == "full"
t0 = time.monotonic()
k = 0
while True:
    dt = t0 + k * 0.001 - time.monotonic()
    if dt > 0:
        time.sleep(dt)          # the subject: a recorder fed at 1 kHz, as a run feeds it
    t = time.time_ns()
    if full:
        rec.frame(t, 0x101, b"\x00" * 8, "rx")
        rec.encoder(t, k, k, 1e-3 * k, k * 1000)
        rec.ekf(t, k, (1e-3 * k, 1.0, 100.0, 20.0, 1e-6, 1e-4, 1.0, 1.0, 0.0, 1.0))
        rec.frame(t, 0x201, b"\x00" * 4, "tx")
        rec.truth(t, k, 1e-3 * k, 1.0, 100.0, 20.0, 1.0, 0.05)
    rec.command(t, k, 0.25, 6.0)
    rec.timing(t, k, 50.0, 1000.0, False)
    if k % 100 == 0:
        print(k, flush=True)
    k += 1
"""


def _record_and_kill(tmp_path, topics: str, victims: str) -> tuple[object, int]:
    """Record at 1 kHz, SIGKILL 3.5 s in (mid-way through a flush interval): the recording
    process, or the writer process and then the recording process. Returns (path, cycles
    handed over before the kill)."""
    path = tmp_path / "killed.mcap"
    script = tmp_path / "record.py"
    script.write_text(RECORD_AT_1KHZ)
    proc = subprocess.Popen([sys.executable, str(script), str(path), topics],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    try:
        writer_pid = int(proc.stdout.readline().split()[1])
        for line in proc.stdout:
            handed = int(line)
            if handed >= 3500:
                break
        if victims == "both":
            os.kill(writer_pid, signal.SIGKILL)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    if victims == "parent":         # the writer finishes the file on its own
        wait_until(lambda: gone(writer_pid),
                   "the writer process finishing after its recorder was killed")
    return path, handed


def _seqs(log: reader.Log, topics: str) -> dict[str, np.ndarray]:
    recorded = ("/rig/encoder", "/rig/command", "/ekf/state", "/plant/truth") \
        if topics == "full" else ("/rig/command",)
    seqs = {t: log.series[t]["seq"] for t in recorded}
    seqs["/loop/timing"] = log.series["/loop/timing"]["cycle"]
    return seqs


@pytest.mark.slow
@pytest.mark.parametrize("topics", ["full", "sparse"])
def test_sigkill_of_writer_and_recorder_loses_at_most_about_a_second(cli, tmp_path, topics):
    """"full": chunks fill (256 kB) before the flush interval; "sparse" (command and timing
    only, ~60 kB/s): only the 1 s flush interval closes chunks."""
    path, handed = _record_and_kill(tmp_path, topics, "both")
    log = reader.read_log(path)
    assert log.recovery is not None and log.recovery.chunks >= 2
    seqs = _seqs(log, topics)
    for topic, seq in seqs.items():
        assert np.array_equal(seq, np.arange(len(seq))), topic     # a gap-free prefix
        # lost: at most the open chunk (flush interval 1 s at 1 kHz) plus hand-off lag
        assert len(seq) >= handed - 1500, (topic, len(seq), handed)
    assert log.recovery.span_s >= (handed - 1500) / 1000.0

    res = cli("review", str(path), "--json")
    assert res.returncode == 0
    (warning,) = res.stderr.strip().splitlines()
    assert "warning" in warning and "truncated" in warning
    assert json.loads(res.stdout)["cycles"] == len(seqs["/loop/timing"])


@pytest.mark.slow
def test_sigkill_of_recorder_leaves_a_complete_file(cli, tmp_path):
    """The writer sees its input end and finishes the file (summary, index, CRCs), with an
    event saying the recorder's process ended; lost: only what was held, at most about 50 ms
    (300 ms allowed on a loaded machine)."""
    path, handed = _record_and_kill(tmp_path, "full", "parent")
    topics = read_topics(path)              # make_reader with CRC validation: a complete file
    assert event_kinds(topics) == ["recorder_input_lost"]
    log = reader.read_log(path)
    assert log.recovery is None
    for topic, seq in _seqs(log, "full").items():
        assert np.array_equal(seq, np.arange(len(seq))), topic
        assert len(seq) >= handed - 300, (topic, len(seq), handed)
        assert len(seq) == len(topics[topic])
    res = cli("review", str(path), "--json")
    assert res.returncode == 0 and res.stderr.strip() == ""
    assert json.loads(res.stdout)["cycles"] == len(log.series["/loop/timing"]["cycle"])
