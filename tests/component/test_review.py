"""``sma-hil review``: the summary against independent computations, truncated and bad files."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from mcap.writer import Writer
from scipy.stats import chi2  # type: ignore[import-untyped]
from support.logs import read_topics

from sma_hil import config
from sma_hil.control import profiles
from sma_hil.errors import InputError
from sma_hil.log import reader, review
from sma_hil.log.recorder import Recorder
from sma_hil.log.schema import TOPICS
from sma_hil.plant import model

STATES = ("theta_rad", "omega_rad_s", "sigma_MPa", "temp_C")


def _record_run(path, rng, cycles=4000, chunk_size=262144):
    """Record a run with random values; return what was handed over, as numpy arrays."""
    t = np.sort(rng.integers(0, 10**12, cycles)) + 10**15
    est = rng.normal(size=(cycles, 4)) * [0.5, 1.0, 50.0, 30.0] + [0.0, 0.0, 100.0, 50.0]
    var = rng.uniform(0.01, 2.0, size=(cycles, 4))
    nis = rng.chisquare(1, cycles) * rng.uniform(0.5, 2.0, cycles)
    nis[:3] = np.nan                                   # before the first update
    nis[10::97] = rng.uniform(30.0, 3000.0, len(nis[10::97]))    # gated glitches
    est[5, 2] = np.nan                                 # a diverged stress estimate
    # truth exists for a subset of samples, handed over in another order
    truth_seq = rng.permutation(np.arange(100, cycles + 300))[: cycles - 200]
    truth = rng.normal(size=(len(truth_seq), 4)) * [0.5, 1.0, 50.0, 30.0]
    latency = rng.lognormal(4.0, 0.6, cycles)
    latency[7] = np.nan
    miss = latency > 150.0
    late = miss & (rng.uniform(size=cycles) < 0.4)     # the misses that were the frame's
    dirs = rng.choice(["rx", "tx"], size=3 * cycles)
    kinds = rng.choice(["frame_rejected", "fault", "trip"], size=57)
    with Recorder(path, config_toml=config.dumps(config.Config()), bus="virtual:test",
                  chunk_size_bytes=chunk_size, blocking=True) as rec:
        for k in range(cycles):
            rec.encoder(int(t[k]), k, k, 0.0, k)
            rec.command(int(t[k]), k, 0.25, 6.0)
            rec.ekf(int(t[k]), k, (*est[k], *var[k], 0.0, nis[k]))
            rec.timing(int(t[k]), k, latency[k], 1000.0, bool(miss[k]), 2.0 * latency[k],
                       bool(late[k]))
            for d in dirs[3 * k:3 * k + 3]:
                rec.frame(int(t[k]), 0x100, b"\x00\x01", str(d))
        for i, seq in enumerate(truth_seq):
            rec.truth(int(t[0]) + i, int(seq), *truth[i], 0.5, 0.01)
        for i, kind in enumerate(kinds):
            rec.event(int(t[-1]) + i, "warning", str(kind), "x")
    return dict(t=t, est=est, nis=nis, truth_seq=truth_seq, truth=truth, latency=latency,
                miss=miss, late=late, dirs=dirs, kinds=kinds,
                last_event_t=int(t[-1]) + len(kinds) - 1)


def test_summary_equals_an_independent_computation(tmp_path):
    rng = np.random.default_rng(7)
    path = tmp_path / "run.mcap"
    h = _record_run(path, rng)
    s = review.summary(path)

    t_all = np.concatenate([h["t"], [int(h["t"][0]) + len(h["truth_seq"]) - 1],
                            [h["last_event_t"]]])
    assert s["duration_s"] == pytest.approx((t_all.max() - t_all.min()) / 1e9, rel=1e-12)
    assert s["cycles"] == len(h["t"])
    assert s["deadline_misses"] == int(h["miss"].sum())
    assert 0 < s["late_arrivals"] == int(h["late"].sum()) < s["deadline_misses"]
    lat = h["latency"][~np.isnan(h["latency"])]
    assert s["latency_us"]["max"] == lat.max()
    for key, q in (("p50", 0.5), ("p99", 0.99), ("p999", 0.999)):
        assert s["latency_us"][key] == pytest.approx(np.quantile(lat, q), rel=1e-12)
    assert s["frames"] == {"rx": int((h["dirs"] == "rx").sum()),
                           "tx": int((h["dirs"] == "tx").sum()),
                           "rejected": int((h["kinds"] == "frame_rejected").sum())}
    assert s["events"] == {k: int((h["kinds"] == k).sum()) for k in sorted(set(h["kinds"]))}

    # RMS over the samples with both an estimate and truth, paired by seq
    truth_by_seq = {int(q): h["truth"][i] for i, q in enumerate(h["truth_seq"])}
    for i, name in enumerate(STATES):
        errs = [h["est"][k, i] - truth_by_seq[k][i] for k in range(len(h["t"]))
                if k in truth_by_seq and math.isfinite(h["est"][k, i])]
        assert s["rms_error"][name] == pytest.approx(math.sqrt(sum(e * e for e in errs)
                                                               / len(errs)), rel=1e-12)
    # NIS over the samples the estimator used: the gated ones (above the run's gate) are not
    nis = h["nis"][3:]
    nis = nis[nis <= config.Config().estimator.gate_chi2]
    assert len(nis) < len(h["nis"]) - 3 - 30 and s["nis"]["accepted"] == len(nis)
    lo, hi = chi2.interval(0.95, 1)
    assert s["nis"]["band"] == pytest.approx([lo, hi], rel=1e-9)
    assert s["nis"]["mean"] == pytest.approx(nis.mean(), rel=1e-12)
    assert s["nis"]["within_95"] == pytest.approx(np.mean((nis > lo) & (nis < hi)), rel=1e-12)


def test_cli_json_and_table_show_the_summary(cli, tmp_path):
    path = tmp_path / "run.mcap"
    _record_run(path, np.random.default_rng(3), cycles=500)
    res = cli("review", str(path), "--json")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout) == review.summary(path)
    res = cli("review", str(path))
    assert res.returncode == 0, res.stderr
    figures = review.summary(path)
    assert str(figures["cycles"]) in res.stdout
    assert f"{figures['rms_error']['sigma_MPa']:.4g}" in res.stdout
    assert res.stderr == ""


def _chunk_ends(path):
    """(end offset, messages of the contract's topics: not the events' Foxglove twins) of
    every chunk of a complete file, from its index."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        out = []
        summary = reader.get_summary()
        contract = {c.id for c in summary.channels.values() if c.topic in TOPICS}
        for index in summary.chunk_indexes:
            fh.seek(index.chunk_start_offset + 9)
            chunk = Chunk.read(ReadDataStream(fh))
            n = sum(isinstance(r, Message) and r.channel_id in contract
                    for r in breakup_chunk(chunk))
            out.append((index.chunk_start_offset + index.chunk_length, n))
    return out


def test_truncated_file_recovers_every_complete_chunk(cli, tmp_path):
    path = tmp_path / "run.mcap"
    _record_run(path, np.random.default_rng(5), cycles=3000, chunk_size=16384)
    data = path.read_bytes()
    ends = _chunk_ends(path)
    assert len(ends) > 10
    cut_file = tmp_path / "cut.mcap"
    for cut in (ends[2][0] + 1, (ends[5][0] + ends[6][0]) // 2, ends[-1][0] + 3,
                len(data) - 100, len(data) - 1):
        cut_file.write_bytes(data[:cut])
        log = reader.read_log(cut_file)
        complete = [n for end, n in ends if end <= cut]
        assert log.recovery is not None
        assert log.recovery.chunks == len(complete)
        assert log.messages == log.recovery.messages == sum(complete)
        enc = log.series["/rig/encoder"]["seq"]
        assert np.array_equal(enc, np.arange(len(enc)))       # a prefix, in order
    res = cli("review", str(cut_file), "--json")
    assert res.returncode == 0
    (line,) = res.stderr.strip().splitlines()
    assert "warning" in line and "truncated" in line
    assert json.loads(res.stdout)["cycles"] == 3000


def _foreign(path, *, metadata: bool, topics, message: bytes = b"{}"):
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start()
        if metadata:
            w.add_metadata("sma_hil", {"version": "0", "config": "", "bus": ""})
        for topic in topics:
            sid = w.register_schema(topic, "jsonschema", b"{}")
            cid = w.register_channel(topic, "json", sid)
            w.add_message(cid, 1, message, 1)
        w.finish()


def _bad_files(tmp_path):
    good = tmp_path / "good.mcap"
    _record_run(good, np.random.default_rng(1), cycles=300, chunk_size=8192)
    data = good.read_bytes()
    end, _ = _chunk_ends(good)[1]
    corrupt = bytearray(data)
    corrupt[end - 200] ^= 0x55               # inside the second chunk's compressed data
    corrupt[-300:-40] = bytes(260)           # and the index that would find the others
    text = tmp_path / "notes.mcap"
    text.write_text("not a log\n")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    (tmp_path / "corrupt.mcap").write_bytes(bytes(corrupt))
    (tmp_path / "head.mcap").write_bytes(data[:200])          # before the first chunk
    _foreign(tmp_path / "ros.mcap", metadata=False, topics=["/tf"])
    _foreign(tmp_path / "fields.mcap", metadata=True,
             topics=["/rig/encoder", "/rig/command", "/ekf/state", "/plant/truth",
                     "/loop/timing", "/can/frames", "/events"], message=b'{"seq": 1}')
    return {"missing": (tmp_path / "nope.mcap", "no such file"),
            "directory": (tmp_path, "cannot read"),
            "empty": (empty, "empty file"),
            "text": (text, "not an MCAP file"),
            "corrupt": (tmp_path / "corrupt.mcap", "corrupt MCAP file"),   # index gone too
            "head": (tmp_path / "head.mcap", "nothing to review"),
            "foreign": (tmp_path / "ros.mcap", "not an sma-hil log"),
            "bad fields": (tmp_path / "fields.mcap", "does not fit the log contract")}


def test_bad_files_are_one_line_and_exit_2(cli, tmp_path):
    for name, (path, words) in _bad_files(tmp_path).items():
        with pytest.raises(InputError) as info:
            reader.read_log(path)
        assert words in str(info.value), name
        res = cli("review", str(path))
        assert res.returncode == 2, (name, res.stderr)
        (line,) = res.stderr.strip().splitlines()
        assert words in line and "Traceback" not in res.stderr, name


def test_plot_draws_a_figure_for_a_run_and_for_a_simulation(cli, tmp_path):
    import matplotlib.image

    run = tmp_path / "run.mcap"
    _record_run(run, np.random.default_rng(2), cycles=800)
    sim = tmp_path / "sim.mcap"
    assert cli("simulate", "--duration", "3", "--out", str(sim)).returncode == 0
    for log in (run, sim):
        png = tmp_path / f"{log.stem}.png"
        res = cli("review", str(log), "--plot", str(png))
        assert res.returncode == 0, res.stderr
        image = matplotlib.image.imread(png)
        assert image.shape[:2] == (1200, 1800)
        assert image[..., :3].std() > 0.05          # not a blank page
    res = cli("review", str(run), "--plot", str(tmp_path / "x.jpg"))
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1


def test_simulate_mcap_holds_the_model_run(cli, tmp_path):
    out = tmp_path / "sim.mcap"
    res = cli("simulate", "--profile", "switching-step", "--duration", "2", "--dt", "0.002",
              "--out", str(out))
    assert res.returncode == 0, res.stderr
    cfg = config.Config()
    p = model.Params.from_config(cfg)
    rows = model.simulate(p, profiles.voltage_profile("switching-step"), 2.0, 0.002)
    log = reader.read_log(out)
    truth, cmd = log.series["/plant/truth"], log.series["/rig/command"]
    assert np.array_equal(truth["seq"], np.arange(len(rows)))
    assert np.array_equal(truth.log_time_ns, np.round(rows[:, 0] * 1e9).astype(np.int64))
    for col, name in enumerate(model.SIM_COLUMNS):
        if name in truth.fields:
            assert np.array_equal(truth[name], rows[:, col]), name
    assert np.array_equal(cmd["voltage_V"], rows[:, 1])
    assert np.allclose(cmd["duty"], [model.volts_to_duty(p, v) for v in rows[:, 1]])
    assert config.loads(log.metadata["config"]) == cfg
    s = review.summarize(log)
    assert s["cycles"] == len(rows) and s["duration_s"] == pytest.approx(2.0)
    assert set(s["rms_error"].values()) == {None} and s["nis"]["mean"] is None
    assert s["latency_us"]["p50"] is None and s["frames"]["rx"] is None
    assert s["events"] == {"start": 1, "stop": 1}


@pytest.mark.parametrize("damage", ["flipped bits", "5 kB zeroed"])
def test_a_damaged_chunk_costs_only_its_messages(cli, tmp_path, damage):
    """A finished log with a damaged chunk in the middle: review and replay read every other
    chunk through the file's index, say how many messages were lost, and exit 0."""
    path = tmp_path / "run.mcap"
    _record_run(path, np.random.default_rng(4), cycles=3000, chunk_size=16384)
    whole = reader.read_log(path)
    ends = _chunk_ends(path)
    assert len(ends) > 6
    data = bytearray(path.read_bytes())
    end, _ = ends[len(ends) // 2]
    if damage == "flipped bits":
        for k in range(40, 400, 37):
            data[end - k] ^= 0x5A
    else:
        data[end - 5000:end] = bytes(5000)
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    log = reader.read_log(damaged)
    assert log.recovery is not None and log.recovery.damaged
    lost = whole.messages - log.messages
    assert 0 < lost < whole.messages / 5
    assert log.recovery.lost_messages == lost and log.recovery.lost_chunks >= 1
    assert log.metadata == whole.metadata and log.attachments == whole.attachments
    res = cli("review", str(damaged), "--json")
    assert res.returncode == 0, res.stderr
    (warning,) = res.stderr.strip().splitlines()
    assert f"{lost} messages in" in warning and "chunks lost" in warning
    assert json.loads(res.stdout)["cycles"] < json.loads(cli("review", str(path),
                                                             "--json").stdout)["cycles"]


def test_review_names_the_trip_the_bus_and_the_version(cli, tmp_path):
    log = tmp_path / "slip.mcap"
    res = cli("run", "--lockstep", "--duration", "2", "--faults", "slip_at_s=0.5",
              "--log", str(log), "-q")
    assert res.returncode == 3, res.stderr
    s = json.loads(cli("review", str(log), "--json").stdout)
    meta = reader.read_log(log).metadata
    assert s["version"] == meta["version"] and s["bus"] == meta["bus"]
    trip = s["trip"]
    assert trip["cause"] == "estimator_divergence" and "50 consecutive" in trip["detail"]
    fails = 50
    assert trip["time_s"] == pytest.approx(0.5 + (fails - 1) * 1e-3, abs=2e-3)
    table = cli("review", str(log)).stdout
    assert f"estimator_divergence at {trip['time_s']:.3f} s" in " ".join(table.split())


def test_a_pid_run_logs_its_reference_and_review_its_tracking_error(cli, tmp_path):
    log = tmp_path / "pid.mcap"
    res = cli("run", "--lockstep", "--duration", "3", "--controller", "pid", "--reference",
              "step:theta=0.1,t=1", "--log", str(log), "-q")
    assert res.returncode == 0, res.stderr
    topics = read_topics(log)
    enc = {m["seq"]: m["theta_rad"] for m in topics["/rig/encoder"]}
    theta0 = config.Config().plant.theta0_rad
    errors = []
    *cycles, stop = topics["/rig/command"]
    assert stop["voltage_V"] == 0.0 and stop["reference_rad"] is None   # the final 0 V
    for m in cycles:
        expected = 0.1 if m["seq"] * 1e-3 >= 1.0 else theta0
        assert m["reference_rad"] == pytest.approx(expected, abs=1e-12), m
        errors.append(m["reference_rad"] - enc[m["seq"]])
    s = json.loads(cli("review", str(log), "--json").stdout)
    assert s["tracking"]["rms_rad"] == pytest.approx(np.sqrt(np.mean(np.square(errors))),
                                                     rel=1e-9)
    assert s["tracking"]["max_abs_rad"] == pytest.approx(np.max(np.abs(errors)), rel=1e-9)
    # open loop: no reference, no tracking figure
    sim = tmp_path / "open.mcap"
    assert cli("run", "--lockstep", "--duration", "0.3", "--log", str(sim), "-q").returncode == 0
    assert all(m["reference_rad"] is None for m in read_topics(sim)["/rig/command"])
    assert json.loads(cli("review", str(sim), "--json").stdout)["tracking"] is None


def test_a_log_before_format_4_cannot_tell_its_misses_apart(tmp_path):
    """A log whose metadata says format 3 (no arrival_us, no late_arrival) has its misses and no
    count of late arrivals (null), and the table says it cannot tell; a log of format 4 says
    how many of each kind."""
    path = tmp_path / "run.mcap"
    h = _record_run(path, np.random.default_rng(3), cycles=500)
    log = reader.read_log(path)
    assert log.metadata["log_format"] == "4"
    misses, late = int(h["miss"].sum()), int(h["late"].sum())
    assert review.misses_text(misses, late) == (
        f"{misses}: {misses - late} host misses (the host answered late), {late} late "
        "arrivals (the rig's frame came late)")
    log.metadata["log_format"] = "3"
    s = review.summarize(log)
    assert s["deadline_misses"] == misses and s["late_arrivals"] is None
    assert review.misses_text(misses, None) == (
        f"{misses} (this log's format cannot tell host misses from late arrivals)")
    assert review.misses_text(0, 0) == "0" and review.misses_text(None, None) == "-"
