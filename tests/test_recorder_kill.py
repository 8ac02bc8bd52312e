"""A recording process killed with SIGKILL mid-way leaves a file review recovers, losing at most
about one flush interval (1 s) of the tail."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from sma_hil import review

RECORD_AT_1KHZ = r"""
import sys, time
from sma_hil.recorder import Recorder

rec = Recorder(sys.argv[1], config_toml="", bus="kill-test", flush_interval_s=1.0)
rec.start()
full = sys.argv[2] == "full"
t0 = time.monotonic()
k = 0
while True:
    dt = t0 + k * 0.001 - time.monotonic()
    if dt > 0:
        time.sleep(dt)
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


@pytest.mark.slow
@pytest.mark.parametrize("topics", ["full", "sparse"])
def test_sigkill_mid_run_loses_at_most_about_a_second(cli, tmp_path, topics):
    """"full": chunks fill (256 kB) before the flush interval; "sparse" (command and timing
    only, ~60 kB/s): only the 1 s flush interval closes chunks."""
    path = tmp_path / "killed.mcap"
    script = tmp_path / "record.py"
    script.write_text(RECORD_AT_1KHZ)
    proc = subprocess.Popen([sys.executable, str(script), str(path), topics],
                            stdout=subprocess.PIPE, text=True)
    try:
        for line in proc.stdout:
            handed = int(line)
            if handed >= 3500:          # 3.5 s into the run: mid-way through a flush interval
                break
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL

    log = review.read_log(path)
    assert log.recovery is not None and log.recovery.chunks >= 2
    recorded = ("/rig/encoder", "/rig/command", "/ekf/state", "/plant/truth") \
        if topics == "full" else ("/rig/command",)
    seqs = {t: log.series[t]["seq"] for t in recorded}
    seqs["/loop/timing"] = log.series["/loop/timing"]["cycle"]
    for topic, seq in seqs.items():
        assert np.array_equal(seq, np.arange(len(seq))), topic     # a gap-free prefix
        # lost: at most the open chunk (flush interval 1 s at 1 kHz) plus writer lag
        assert len(seq) >= handed - 1500, (topic, len(seq), handed)
    assert log.recovery.span_s >= (handed - 1500) / 1000.0

    res = cli("review", str(path), "--json")
    assert res.returncode == 0
    (warning,) = res.stderr.strip().splitlines()
    assert "warning" in warning and "truncated" in warning
    assert json.loads(res.stdout)["cycles"] == len(seqs["/loop/timing"])
