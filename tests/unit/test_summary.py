"""The run's summary from the writer's accumulators: the figures the recorder passes back at
close are those ``review`` reads from the file, to the bit, for real runs of every kind and for
hand-offs that test the edges (values the file holds differently, repeated and missing seqs,
drops, invalid messages, a final report longer than a pipe holds)."""

from __future__ import annotations

import io
import math
import os
import signal
from typing import Any

import numpy as np
import pytest
from support.harness import stop

from sma_hil import cli, config
from sma_hil.log import reader, review, simulation, summary
from sma_hil.log.recorder import Recorder, RecorderState
from sma_hil.log.summary import ExactSum, Figures, gate_of
from sma_hil.runtime import session

CFG = config.Config()
CONFIG_TOML = config.dumps(CFG)


def _review(path) -> dict:
    return review.summarize(reader.read_log(path))


# -- the exact sum ---------------------------------------------------------------------------

def test_exact_sum_is_the_correctly_rounded_sum_in_any_order_and_grouping():
    rng = np.random.default_rng(11)
    values = np.concatenate([
        rng.normal(size=3000) * 10.0 ** rng.integers(-30, 30, 3000),
        [5e-324, -5e-324, 2.5e-308, 1.7976931348623157e308, -1.7976931348623157e308, 0.0,
         -0.0, 1e16, 1.0, -1e16],
        rng.chisquare(1, 2000)])
    expected = math.fsum(values.tolist())           # Shewchuk: correctly rounded
    assert expected != float(np.sum(values))        # the plain float sum is not
    for seed in range(4):
        shuffled = np.random.default_rng(seed).permutation(values)
        s = ExactSum()
        for part in np.array_split(shuffled, 1 + 7 * seed):
            s.add(part)
        assert s.value() == expected


def test_exact_sum_of_non_finite_values_is_what_floating_point_gives():
    for values, expected in (([1.0, math.inf, 2.0], math.inf), ([-math.inf, 1.0], -math.inf),
                             ([math.inf, -math.inf], math.nan), ([math.nan, 1.0], math.nan),
                             ([1e308, 1e308], math.inf), ([], 0.0)):
        s = ExactSum()
        s.add(np.array(values[::-1]))
        got = s.value()
        assert got == expected or (math.isnan(expected) and math.isnan(got)), values


def test_gate_comes_from_the_configuration_or_the_default():
    assert gate_of(CONFIG_TOML) == CFG.estimator.gate_chi2
    assert gate_of('[estimator]\ngate_chi2 = 9.5\n') == 9.5
    for text in ("", "not toml [", "estimator = 3", '[estimator]\ngate_chi2 = "x"'):
        assert gate_of(text) == 25.0, text


# -- real runs -------------------------------------------------------------------------------

RUNS = {
    "lockstep, coupled EKF against truth": (CFG, dict(lockstep=True, duration_s=3)),
    "paper estimator": (CFG, dict(lockstep=True, duration_s=2, estimator="paper")),
    "pid controller": (CFG, dict(lockstep=True, duration_s=3, controller="pid",
                                 reference="step:theta=0.1,t=1")),
    "trip": (CFG, dict(lockstep=True, duration_s=2, faults="slip_at_s=0.5")),
    "frame faults": (CFG, dict(lockstep=True, duration_s=3,
                               faults="drop=0.03,corrupt=0.02,duplicate=0.02,reorder=0.02,"
                                      "replay=0.01,spike=0.002,seed=5")),
    "can frames off": (CFG.replace(log={"can_frames": False}),
                       dict(lockstep=True, duration_s=2)),
    "real time": (CFG, dict(duration_s=1.5)),
}


@pytest.mark.parametrize("name", list(RUNS))
def test_a_runs_figures_equal_the_review_of_its_file(tmp_path, name):
    cfg, options = RUNS[name]
    opts = session.RunOptions(log=str(tmp_path / "run.mcap"), **options)
    with session.Run(cfg, opts, out=io.StringIO()) as run:
        outcome = run.execute()
    rec = run.recorder
    assert rec.state is RecorderState.CLOSED and rec.stats.error is None
    figures = rec.figures
    assert figures is not None
    assert figures == _review(outcome.log_path)
    # each run shows what it was made to show
    if name == "pid controller":
        assert figures["tracking"]["rms_rad"] > 0
    elif name == "trip":
        assert outcome.exit_code == session.EXIT_TRIPPED
        assert figures["trip"]["cause"] == "estimator_divergence"
    elif name == "frame faults":
        assert figures["frames"]["rejected"] > 10 and figures["events"]["sample_missing"] > 10
    elif name == "can frames off":
        assert figures["frames"] == {"rx": None, "tx": None, "rejected": 0}
    elif name == "real time":
        assert figures["latency_us"]["p50"] > 0
    if name != "can frames off":
        assert figures["frames"]["rx"] > 0
    assert all(v is not None for v in figures["rms_error"].values())
    assert figures["nis"]["accepted"] > 0
    log = reader.read_log(outcome.log_path)
    assert _text(review.table(figures, outcome.log_path.name)) == \
        _text(review.table(review.summarize(log), log.path.name))


def _text(table) -> str:
    from rich.console import Console

    text = io.StringIO()
    Console(file=text, width=120).print(table)
    return text.getvalue()


class _Kept(Recorder):
    """A recorder that remembers itself (for a command that makes its own)."""

    made: list[Recorder] = []

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        _Kept.made.append(self)


def test_a_simulations_figures_equal_the_review_of_its_file(tmp_path, monkeypatch):
    monkeypatch.setattr(simulation, "Recorder", _Kept)     # the simulation's own recorder
    _Kept.made.clear()
    out = tmp_path / "sim.mcap"
    assert cli.main(["simulate", "--duration", "2", "--out", str(out)]) == 0
    (rec,) = _Kept.made
    figures = rec.figures
    assert figures == _review(out)
    assert figures["cycles"] > 0 and figures["latency_us"]["p50"] is None


# -- hand-offs at the edges ------------------------------------------------------------------

def _hand_over(rec: Recorder, rng: np.random.Generator, cycles: int, t0: int = 10**15) -> None:
    """Cycles as the loop hands them over, with the values a file holds differently: None,
    infinities, numpy scalars (float32 is written as its text); missing samples, a truth
    that comes before its estimate, a trip before the start event."""
    rec.event(t0, "error", "trip", "over_temperature: an early one")
    for k in range(cycles):
        t = t0 + 1000 + k * 1_000_000 + int(rng.integers(0, 500))
        f = rng.normal(size=12)
        seq: Any = np.int64(k) if k % 7 == 0 else k        # a numpy scalar now and then
        if k % 50 == 3:
            continue                                       # a sample that never came
        truth = f[0:4].tolist()
        if k % 2:
            rec.truth(t, seq, truth[0], truth[1], truth[2], truth[3], 0.5, 0.01)
        theta: Any = np.float32(f[4]) if k % 5 == 0 else float(f[4])
        rec.encoder(t, seq, int(f[5] * 1000), theta, k * 1000)
        ref = math.nan if k < cycles // 3 else (math.inf if k % 97 == 0 else 0.1 + f[6])
        rec.command(t, seq, 0.25, 6.0, ref)
        snap = [*f[:4] + 0.01 * f[4:8], 1e-6, 1e-4, 1.0, 1.0, f[8], abs(f[9]) * 3]
        if k % 11 == 0:
            snap[9] = None
        if k % 13 == 0:
            snap[2] = math.inf
        rec.ekf(t, seq, tuple(snap))
        if k % 2 == 0:
            rec.truth(t, seq, truth[0], truth[1], truth[2], truth[3], 0.5, 0.01)
        latency_us: Any = float(rng.lognormal(4, 0.5)) if k % 17 else None     # null in a file
        rec.timing(t, k, latency_us, 1000.0, k % 23 == 0)
        rec.frame(t, 0x101, b"\x01" * 8, "rx")
        rec.frame(t, 0x201, b"\x02" * 4, "tx")
        if k % 40 == 0:
            rec.event(t, "warning", "frame_rejected", f"stale_seq: {k}")
        if k == 5:
            rec.event(t, "info", "start", "the run's start")
    rec.event(t0 + 10**10, "error", "trip", "bus_error: a later one")
    rec.ekf(t0, cycles, (1.0, 2.0))                       # invalid: not written, not counted


def test_recorder_figures_equal_review_for_hand_offs_at_the_edges(tmp_path):
    path = tmp_path / "edges.mcap"
    with Recorder(path, config_toml=CONFIG_TOML, bus="virtual:edges", blocking=True,
                  chunk_size_bytes=16384) as rec:
        _hand_over(rec, np.random.default_rng(3), 6000)
    assert rec.stats.invalid == 1 and rec.stats.error is None
    figures = rec.figures
    assert figures == _review(path)
    assert figures["trip"]["cause"] == "over_temperature" and figures["trip"]["time_s"] < 0
    assert figures["tracking"] is not None and figures["events"]["invalid_message"] == 1


def test_figures_count_the_drops_the_file_reports(tmp_path):
    """The writer stalls (SIGSTOP): hand-offs beyond the queue are dropped; the figures are
    those of the file, with its queue_overflow events and without the dropped messages."""
    path = tmp_path / "overflow.mcap"
    rec = Recorder(path, config_toml=CONFIG_TOML, bus="none", queue_size=64)
    rec.start()
    stop(rec.writer_pid)                # SIGSTOP, and wait until it is stopped
    try:
        _hand_over(rec, np.random.default_rng(4), 15000)
    finally:
        os.kill(rec.writer_pid, signal.SIGCONT)
    stats = rec.close()
    assert stats.dropped > 0 and stats.error is None
    figures = rec.figures
    assert figures == _review(path)
    assert figures["events"]["queue_overflow"] >= 1


def test_a_final_report_longer_than_the_pipe_arrives_whole(tmp_path):
    """Thousands of event kinds make the final report (its events table) several times the
    64 kB a pipe holds: it is read to its end."""
    path = tmp_path / "kinds.mcap"
    with Recorder(path, config_toml="", bus="none", blocking=True) as rec:
        for k in range(6000):
            rec.event(k, "info", f"kind_{k:05d}_{'x' * 20}", "m")
    figures = rec.figures
    assert len(figures["events"]) == 6000
    assert figures == _review(path)


@pytest.mark.parametrize("n", [3000, 30000])
def test_seqs_that_go_back_across_batches_give_no_figures(tmp_path, n):
    """Truth handed over after every estimate, in another order (no loop does that): within
    one of the writer's batches for the figures (16384 hand-offs) it pairs as the file does;
    across them the writer cannot pair it as it goes and says so (no figures), and the file
    reviews as usual."""
    path = tmp_path / "shuffled.mcap"
    rng = np.random.default_rng(5)
    with Recorder(path, config_toml="", bus="none", blocking=True) as rec:
        for k in range(n):
            rec.ekf(k, k, (0.0, 0.0, 100.0, 20.0, 1.0, 1.0, 1.0, 1.0, 0.0, 1.0))
        for k in rng.permutation(n).tolist():
            rec.truth(k, k, 0.1, 0.0, 100.0, 20.0, 0.5, 0.0)
    assert rec.stats.error is None
    summary = _review(path)
    assert summary["rms_error"]["theta_rad"] == pytest.approx(0.1)
    assert rec.figures == (summary if n == 3000 else None)


def test_figures_fed_in_batches_equal_figures_fed_at_once():
    """The join keeps only what can still pair; fed 1 to 5000 messages a batch (a bound on
    what it keeps that no truth comes too late for), it gives the figures of the whole."""
    rng = np.random.default_rng(6)
    n = 20000
    seq = np.arange(n) + 7
    est = rng.normal(size=(n, 4))
    truth_seq = np.sort(rng.choice(np.arange(-50, n + 50), n - 2000, replace=False))
    truth_seq = np.sort(np.concatenate([truth_seq, truth_seq[::97]]))  # repeats: first counts
    truth = rng.normal(size=(len(truth_seq), 4))
    nis = rng.chisquare(1, n) * 2
    ref = np.where(rng.random(n) < 0.5, np.nan, rng.normal(size=n))

    def fed(size: int | None, pending: int | None) -> dict | None:
        f = Figures(version="v", bus="b", gate=5.0, can_frames=True, pending=pending)
        step = size or n
        for a in range(0, n, step):
            b = a + step
            f.encoder(seq[a:b], est[a:b, 0] + 0.01)
            f.ekf(seq[a:b], est[a:b], nis[a:b])
            f.command(seq[a:b], ref[a:b])
            t = (truth_seq >= (seq[a] if a else -10**9)) & \
                (truth_seq < (seq[b] if b < n else 10**9))
            f.truth(truth_seq[t], truth[t])
            f.span(a, min(b, n))
        return f.summary()

    whole = fed(None, None)
    for size in (1, 37, 5000):
        assert fed(size, 12000) == whole, size
    assert whole["tracking"] is not None and whole["rms_error"]["temp_C"] is not None


@pytest.mark.parametrize("dof", [1, 2, 3, 7, 30, 99, 100, 1001, 30000, 10**6])
def test_the_chi_square_quantile_matches_scipys(dof):
    """The summary's chi-square quantile (no scipy on the command line's path) against scipy's
    own, both tails, to the approximation's stated 1e-3."""
    from scipy.stats import chi2  # type: ignore[import-untyped]

    for p in (0.025, 0.5, 0.975):
        assert summary.chi2_quantile(p, dof) == pytest.approx(float(chi2.ppf(p, dof)), rel=1e-3)
