"""``sma-hil replay``: the online estimates reproduced exactly from a log's commands and
encoder samples, also through missing and gated samples."""

from __future__ import annotations

import numpy as np
import pytest
from support.logs import read_topics

from sma_hil import config
from sma_hil.log import reader, review
from sma_hil.log.replay import replay
from sma_hil.runtime import session


@pytest.fixture(scope="module")
def faulty_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "run.mcap"
    outcome = session.execute(config.Config(), session.RunOptions(
        lockstep=True, duration_s=8.0, log=str(path),
        faults="drop=0.05,corrupt=0.02,spike=0.01,seed=11"))
    assert outcome.exit_code == 0, outcome
    assert outcome.stats.missing_samples > 100 and outcome.stats.gated > 10
    truth_seqs = [m["seq"] for m in read_topics(path)["/plant/truth"]]
    assert truth_seqs == list(range(len(truth_seqs))), "truth paired with the wrong samples"
    return path


def test_replay_reproduces_online_estimates_exactly(faulty_log):
    log = reader.read_log(faulty_log)
    result = replay(log)
    online = read_topics(faulty_log)["/ekf/state"]
    assert len(online) == len(result.seq)
    for row, msg in zip(result.snapshots.tolist(), online, strict=True):
        assert row[:4] == [msg["theta_rad"], msg["omega_rad_s"], msg["sigma_MPa"],
                           msg["temp_C"]]
        assert row[4:8] == msg["var"]
    assert all(v == 0.0 for v in result.max_diff_online.values())
    assert result.rms_replay == result.rms_online


def test_replay_with_the_other_estimator_differs_and_writes_a_log(cli, faulty_log, tmp_path):
    out = tmp_path / "paper.mcap"
    res = cli("replay", str(faulty_log), "--estimator", "paper", "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert "paper estimator (online: coupled)" in " ".join(res.stdout.split())
    topics = read_topics(out)
    replayed = {m["seq"]: m["omega_rad_s"] for m in topics["/ekf/state"]}
    online = {m["seq"]: m["omega_rad_s"] for m in read_topics(faulty_log)["/ekf/state"]}
    assert replayed.keys() == online.keys()
    assert max(abs(replayed[s] - online[s]) for s in online) > 1e-3
    assert len(topics["/plant/truth"]) == len(read_topics(faulty_log)["/plant/truth"])
    figures = review.summary(out)
    assert figures["rms_error"]["omega_rad_s"] == pytest.approx(
        np.sqrt(np.mean([(replayed[m["seq"]] - m["omega_rad_s"]) ** 2
                         for m in topics["/plant/truth"] if m["seq"] in replayed])))


@pytest.mark.parametrize("content", [None, b"", b"not an mcap file at all", b"\x89MCAP0\r\n"])
def test_replay_bad_files_exit_2(cli, tmp_path, content):
    path = tmp_path / "bad.mcap"
    if content is not None:
        path.write_bytes(content)
    res = cli("replay", str(path))
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
