"""The Vector ASC export's header and times, read back with python-can's ASCReader and checked
against the log's own frame times: absolute times to the microsecond whatever the first frame's
sub-millisecond part, and a date line that is the log's start, not the export's time. And why a
log has no frames to export, in the words of its kind."""

from __future__ import annotations

import datetime
import re

import can
import numpy as np
import pytest

from sma_hil import cli, config
from sma_hil.log.recorder import Recorder

BASE_NS = 1_797_000_000_000_000_000          # 2026-12-11, long before this test ran


def _log(path, t0_ns: int, n: int = 30) -> list[int]:
    """A log of ``n`` frames from ``t0_ns``, 1.000123 ms apart; their log times."""
    times = [t0_ns + k * 1_000_123 for k in range(n)]
    with Recorder(path, config_toml="", bus="virtual:test", blocking=True) as rec:
        for k, t in enumerate(times):
            rec.frame(t, 0x20 + k, bytes([k, 255 - k]), "tx" if k % 2 else "rx")
    return times


@pytest.mark.parametrize("sub_ms_us", [0, 1, 368, 500, 999])
@pytest.mark.parametrize("ms", [0, 83, 999])
def test_absolute_times_read_back_to_the_microsecond(tmp_path, ms, sub_ms_us):
    log, out = tmp_path / "f.mcap", tmp_path / "f.asc"
    times = _log(log, BASE_NS + ms * 1_000_000 + sub_ms_us * 1_000 + 250)
    assert cli.main(["export", str(log), "--to", str(out)]) == 0
    got = np.array([m.timestamp for m in can.ASCReader(out, relative_timestamp=False)])
    want = np.array(times) / 1e9
    assert len(got) == len(want)
    # the writer rounds to the microsecond; python-can's float seconds carry ~0.2 us here
    assert np.max(np.abs(got - want)) <= 1e-6 + 4 * np.spacing(want[0])


def test_the_date_line_is_the_logs_start(tmp_path):
    log, out = tmp_path / "f.mcap", tmp_path / "f.asc"
    times = _log(log, BASE_NS + 42_000_000 + 777_000)
    assert cli.main(["export", str(log), "--to", str(out)]) == 0
    head = out.read_text().splitlines()[:4]
    start = datetime.datetime.fromtimestamp(times[0] // 1_000_000 / 1e3)
    written = start.strftime("%a %b %d %H:%M:%S.") + f"{start.microsecond // 1000:03d}" + \
        start.strftime(" %Y")
    assert head[0] == f"date {written}"
    assert head[3] == f"Begin Triggerblock {written}"
    assert re.search(r"\.042 ", head[0])         # the millisecond of the log, three digits


def test_a_simulation_log_has_no_bus_to_export(tmp_path, capsys):
    log = tmp_path / "sim.mcap"
    assert cli.main(["simulate", "--duration", "0.05", "--out", str(log)]) == 0
    capsys.readouterr()
    assert cli.main(["export", str(log), "--to", str(tmp_path / "sim.asc")]) == 2
    err = capsys.readouterr().err.strip()
    assert "offline simulation" in err and "has no bus" in err
    assert "can_frames" not in err and "\n" not in err


def test_a_run_without_frames_says_it_did_not_record_them(tmp_path, capsys):
    from sma_hil.runtime import session

    log = tmp_path / "run.mcap"
    cfg = config.Config().replace(log={"can_frames": False})
    session.execute(cfg, session.RunOptions(log=str(log), lockstep=True, duration_s=0.05))
    assert cli.main(["export", str(log), "--to", str(tmp_path / "run.asc")]) == 2
    err = capsys.readouterr().err
    assert "log.can_frames = false" in err and "simulation" not in err
