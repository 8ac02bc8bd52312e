"""The MCAP recorder, read back with the mcap library itself (CRC validation on)."""

from __future__ import annotations

import io
import json
import math
import os
import resource
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from support import DATA
from support.harness import gone, proc_state, stop, wait_until

import sma_hil
from sma_hil import config, kernel
from sma_hil.errors import InputError
from sma_hil.log import reader
from sma_hil.log.recorder import Recorder, RecorderState
from sma_hil.log.schema import LOG_TOPIC, TOPICS, encode_message, schema_of

CONFIG_TOML = config.dumps(config.Config())
#: Foxglove's published JSON schema of foxglove.Log (tests/data/foxglove/README.md).
FOXGLOVE_LOG = json.loads((DATA / "foxglove" / "Log.json").read_text())
DBC = b'VERSION "test"\n\nBO_ 256 ENCODER: 8 RIG\n'


def _random_run(rng: np.random.Generator, cycles: int) -> dict[str, list[tuple]]:
    """What a run hands over: per topic, the argument tuples of the hand-off calls."""
    out: dict[str, list[tuple]] = {t: [] for t in TOPICS}
    for k in range(cycles):
        t = 1_700_000_000_000_000_000 + k * 1_000_000 + int(rng.integers(0, 1000))
        f = rng.normal(size=16).tolist()
        out["/rig/encoder"].append((t, k, int(rng.integers(-4000, 4000)), f[0], k * 1000))
        out["/rig/command"].append((t, k, abs(f[1]) % 1.0, 12.0 * (abs(f[1]) % 1.0),
                                    f[2] if k % 2 else math.nan))
        out["/ekf/state"].append((t, k, tuple(f[2:12])))
        out["/plant/truth"].append((t, k, *f[12:16], 0.5, 0.01 * f[0]))
        miss = f[5] > 2.0
        out["/loop/timing"].append((t, k, 50.0 + abs(f[3]) * 10, 1000.0 + f[4], miss,
                                    abs(f[6]) * 100 if k % 3 else math.nan, miss and f[6] > 0))
        out["/can/frames"].append((t, 0x101, rng.bytes(8), "rx"))
        out["/can/frames"].append((t, 0x201, rng.bytes(4), "tx"))
        if k % 100 == 0:
            out["/events"].append((t, "info", "tick", f"cycle {k} \"quoted\" \u00e9"))
    return out


def _hand_over(rec: Recorder, run: dict[str, list[tuple]]) -> None:
    calls: dict[str, Callable[..., None]] = {
        "/rig/encoder": rec.encoder, "/rig/command": rec.command, "/ekf/state": rec.ekf,
        "/plant/truth": rec.truth, "/loop/timing": rec.timing, "/can/frames": rec.frame,
        "/events": rec.event}
    for topic, rows in run.items():
        for args in rows:
            calls[topic](*args)


def _expected_json(topic: str, args: tuple) -> dict:
    """The message an independent reading of docs/LOG.md's table expects for one hand-off."""
    t, *v = args
    names = list(TOPICS[topic][1])
    if topic == "/ekf/state":
        seq, snap = v
        s = [None if not math.isfinite(x) else x for x in snap]
        return dict(zip(names, [seq, *s[:4], s[4:8], s[8], s[9]], strict=True))
    if topic == "/can/frames":
        fid, data, direction = v
        return {"id": fid, "dlc": len(data), "data_hex": data.hex(), "dir": direction}
    v = [None if isinstance(x, float) and not math.isfinite(x) else x for x in v]
    return dict(zip(names, v, strict=True))


def _read_all(path) -> dict[str, list[tuple[int, dict]]]:
    out: dict[str, list[tuple[int, dict]]] = {t: [] for t in (*TOPICS, LOG_TOPIC)}
    with open(path, "rb") as fh:
        for _schema, channel, message in NonSeekingReader(fh, validate_crcs=True).iter_messages(
                log_time_order=False):
            out[channel.topic].append((message.log_time, json.loads(message.data)))
    return out


_OWN_KINDS = {"queue_overflow", "invalid_message", "recorder_input_lost"}


def _readable(path) -> tuple[int, list[dict]]:
    """What a file holds, read record by record as far as its complete chunks go (CRCs
    checked): the messages handed over (the recorder's own events and the Log twins aside) and
    the recorder's own events."""
    handed, own = 0, []
    records = StreamReader(io.BytesIO(Path(path).read_bytes()), validate_crcs=True).records
    channels: dict[int, str] = {}
    try:
        for record in records:
            if isinstance(record, Channel):
                channels[record.id] = record.topic
            elif isinstance(record, Message):
                topic = channels[record.channel_id]
                if topic == LOG_TOPIC:
                    continue
                msg = json.loads(record.data)
                if topic == "/events" and msg["kind"] in _OWN_KINDS:
                    own.append(msg)
                else:
                    handed += 1
    except Exception:   # noqa: BLE001 (the end of what a killed or failed writer left)
        pass
    return handed, own


def test_recorded_file_holds_everything_handed_over(tmp_path):
    path = tmp_path / "run.mcap"
    run = _random_run(np.random.default_rng(1), 3000)
    with Recorder(path, config_toml=CONFIG_TOML, bus="virtual:test",
                  attachments={"sma_hil.dbc": DBC}, chunk_size_bytes=32768) as rec:
        _hand_over(rec, run)
    stats = rec.stats
    assert stats.dropped == 0 and stats.invalid == 0 and stats.error is None
    assert dict(stats.written) == {t: len(rows) for t, rows in run.items()}

    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {*TOPICS, LOG_TOPIC}     # the contract's and the events' twins
        for channel in topics.values():
            schema = summary.schemas[channel.schema_id]
            assert channel.message_encoding == "json"
            assert schema.encoding == "jsonschema"
            jsonschema.Draft202012Validator.check_schema(json.loads(schema.data))
        assert summary.statistics.chunk_count > 3
        counts = {summary.channels[c].topic: n
                  for c, n in summary.statistics.channel_message_counts.items()}
        assert counts == {**{t: len(rows) for t, rows in run.items()},
                          LOG_TOPIC: len(run["/events"])}
        (meta,) = list(reader.iter_metadata())
        assert meta.name == "sma_hil"
        assert meta.metadata["version"] == sma_hil.__version__
        assert meta.metadata["config"] == CONFIG_TOML
        assert config.loads(meta.metadata["config"]) == config.Config()
        assert meta.metadata["bus"] == "virtual:test"
        assert meta.metadata["backend"] == kernel.backend()
        (att,) = list(reader.iter_attachments())
        assert (att.name, att.data) == ("sma_hil.dbc", DBC)
        schemas = {t: json.loads(summary.schemas[c.schema_id].data) for t, c in topics.items()}

    got = _read_all(path)   # NonSeekingReader: chunk CRCs and the data-section CRC
    for topic, rows in run.items():
        validator = jsonschema.Draft202012Validator(schemas[topic])
        assert len(got[topic]) == len(rows)
        for (log_time, msg), args in zip(got[topic], rows, strict=True):
            validator.validate(msg)
            assert log_time == args[0]
            assert msg == _expected_json(topic, args)


@pytest.mark.parametrize("can_frames", [True, False])
def test_a_cycle_hand_off_writes_what_its_five_calls_write(tmp_path, can_frames):
    """Recorder.cycle (the loop's one call a cycle) against encoder, command, frame "tx", ekf
    and timing called one by one: the same messages, times and order, with frames on or off."""
    run = _random_run(np.random.default_rng(7), 700)    # past a batch, so sends interleave
    rows = zip(run["/rig/encoder"], run["/rig/command"], run["/can/frames"][1::2],
               run["/ekf/state"], run["/loop/timing"], strict=True)
    one, five = tmp_path / "one.mcap", tmp_path / "five.mcap"
    with Recorder(one, config_toml="", bus="none", can_frames=can_frames) as a, \
            Recorder(five, config_toml="", bus="none", can_frames=can_frames) as b:
        for enc, cmd, frame, est, tim in rows:
            t = enc[0]
            a.cycle(t, *enc[1:], *cmd[2:], *frame[1:3], est[2], *tim[1:])
            b.encoder(*enc)
            b.command(*cmd)
            b.frame(t, *frame[1:])
            b.ekf(*est)
            b.timing(*tim)

    def stream(path: Path) -> list[tuple[str, int, bytes]]:
        with open(path, "rb") as fh:
            return [(c.topic, m.log_time, m.data) for _s, c, m in
                    NonSeekingReader(fh, validate_crcs=True).iter_messages(log_time_order=False)]

    got = stream(one)
    assert got == stream(five)
    topics = {t for t, _, _ in got}
    assert topics == {"/rig/encoder", "/rig/command", "/ekf/state", "/loop/timing"} | (
        {"/can/frames"} if can_frames else set())
    assert len(got) == 700 * len(topics)


def _foxglove_levels() -> dict[str, int]:
    """Foxglove's LogLevel by name, from its published schema."""
    return {o["title"]: o["const"] for o in FOXGLOVE_LOG["properties"]["level"]["oneOf"]}


def test_every_event_has_a_foxglove_log_twin(tmp_path):
    """/events/log holds each /events message (the recorder's and the writer's own) in
    Foxglove's Log schema: valid against Foxglove's published JSON schema, at the same log
    time, with the level as Foxglove's enum, the message, and the kind as the name."""
    path = tmp_path / "events.mcap"
    rng = np.random.default_rng(3)
    levels = rng.choice(["info", "warning", "error"], 300)
    times = 1_700_000_000_000_000_000 + np.sort(rng.integers(0, 10**12, 300))
    times[5] = 7                                    # a time under a second: sec 0
    with Recorder(path, config_toml=CONFIG_TOML, bus="virtual:test", chunk_size_bytes=4096,
                  blocking=True) as rec:
        for k, (t, level) in enumerate(zip(times.tolist(), levels.tolist(), strict=True)):
            rec.event(t, level, f"kind_{k % 7}", f"event {k}: \"quoted\", \u00e9\nnext line")
            rec.encoder(t, k, k, 0.0, k)
        rec.event(int(times[-1]), "fatal", "x", "unknown level")   # the writer's own event
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    (channel,) = [c for c in summary.channels.values() if c.topic == LOG_TOPIC]
    schema = summary.schemas[channel.schema_id]
    assert (schema.name, schema.encoding, channel.message_encoding) == (
        "foxglove.Log", "jsonschema", "json")
    registered = json.loads(schema.data)
    jsonschema.Draft202012Validator.check_schema(registered)
    published = jsonschema.Draft202012Validator(FOXGLOVE_LOG)
    own = jsonschema.Draft202012Validator(registered)

    got = _read_all(path)
    events, twins = got["/events"], got[LOG_TOPIC]
    assert len(events) == 301 and len(twins) == len(events)
    assert events[-1][1]["kind"] == "invalid_message"
    levels_by_name = _foxglove_levels()
    for (t_event, event), (t_twin, twin) in zip(events, twins, strict=True):
        published.validate(twin)
        own.validate(twin)
        assert t_twin == t_event
        assert twin["timestamp"]["sec"] * 10**9 + twin["timestamp"]["nsec"] == t_event
        assert twin["level"] == levels_by_name[event["level"].upper()]
        assert (twin["message"], twin["name"]) == (event["message"], event["kind"])
    # the reader and the review take /events alone: the twins count nowhere
    log = reader.read_log(path)
    assert len(log.events) == 301 and log.messages == 301 + 300


def test_non_finite_numbers_are_null_and_valid(tmp_path):
    path = tmp_path / "nan.mcap"
    nan, inf = math.nan, math.inf
    with Recorder(path, config_toml="", bus="none") as rec:
        rec.encoder(1, 0, 0, nan, 0)
        rec.command(1, 0, inf, -inf)
        rec.ekf(1, 0, (nan, -inf, inf, 1.0, nan, 2.0, None, np.float64(nan), nan, nan))
        rec.truth(1, 0, nan, nan, nan, nan, nan, nan)
        rec.timing(1, 0, nan, inf, np.bool_(True))
    got = _read_all(path)
    assert got["/rig/encoder"][0][1]["theta_rad"] is None
    assert got["/rig/command"][0][1] == {"seq": 0, "duty": None, "voltage_V": None,
                                         "reference_rad": None}
    ekf = got["/ekf/state"][0][1]
    assert ekf["var"] == [None, 2.0, None, None] and ekf["temp_C"] == 1.0
    assert [ekf[k] for k in ("theta_rad", "omega_rad_s", "sigma_MPa")] == [None] * 3
    assert set(got["/plant/truth"][0][1].values()) == {0, None}
    assert got["/loop/timing"][0][1]["deadline_miss"] is True
    for topic in ("/rig/encoder", "/rig/command", "/ekf/state", "/plant/truth", "/loop/timing"):
        jsonschema.validate(got[topic][0][1], schema_of(topic))


def test_encode_message_matches_what_is_written():
    snap = (0.1, 0.2, 98.0, 20.0, 1e-6, 1e-4, 1.0, 0.5, 1e-3, 0.7)
    assert json.loads(encode_message("/ekf/state", 3, snap)) == _expected_json(
        "/ekf/state", (0, 3, snap))


def test_queue_overflow_is_counted_and_reported(tmp_path):
    """The writer process stalls (SIGSTOP, as on a hung disk): its pipe fills, the hand-offs
    beyond the queue are dropped and counted, and once it runs again it logs the loss."""
    path = tmp_path / "overflow.mcap"
    handed = 100000                 # ~3.5 MB pickled: more than the pipe (at most 1 MiB) holds
    rec = Recorder(path, config_toml="", bus="none", queue_size=64)
    rec.start()
    stop(rec.writer_pid)
    try:
        for k in range(handed):
            rec.command(k, k, 0.5, 6.0)
    finally:
        os.kill(rec.writer_pid, signal.SIGCONT)
    stats = rec.close()
    assert stats.dropped > 0 and stats.error is None
    assert stats.written["/rig/command"] + stats.dropped == handed
    got = _read_all(path)
    assert len(got["/rig/command"]) == stats.written["/rig/command"]
    overflow = [m for _, m in got["/events"] if m["kind"] == "queue_overflow"]
    assert overflow and all(m["level"] == "warning" for m in overflow)
    reported = sum(int(m["message"].split("dropped ")[1].split()[0]) for m in overflow)
    assert reported == stats.dropped
    seqs = [m["seq"] for _, m in got["/rig/command"]]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


def test_blocking_recorder_never_drops(tmp_path):
    path = tmp_path / "blocking.mcap"
    with Recorder(path, config_toml="", bus="none", queue_size=16, blocking=True) as rec:
        for k in range(5000):
            rec.truth(k, k, 0.0, 0.0, 0.0, 20.0, 1.0, 0.0)
    assert rec.stats.dropped == 0
    assert [m["seq"] for _, m in _read_all(path)["/plant/truth"]] == list(range(5000))


def test_invalid_messages_are_counted_not_written(tmp_path):
    path = tmp_path / "invalid.mcap"
    with Recorder(path, config_toml="", bus="none") as rec:
        rec.ekf(5, 0, (1.0, 2.0))                       # wrong snapshot length
        rec.event(5, "fatal", "x", "unknown level")
        rec.frame(5, 0x10, b"\x00", "sideways")
        rec.command(-1, 0, 0.5, 6.0)                    # negative log time
        rec.command(math.nan, 0, 0.5, 6.0)              # not an integer time
        rec.command(5, 0, "0.5", 6.0)                   # a string is not a number
        rec.truth(5, 0, True, 0.0, 0.0, 20.0, 1.0, 0.0)  # nor is a bool
        rec.command(5, 0, lambda: 0.5, 6.0)             # cannot even be pickled
        rec.command(6, 1, 0.5, 6.0)
    stats = rec.stats
    assert stats.invalid == 8
    got = _read_all(path)
    assert [m for _, m in got["/rig/command"]] == [{"seq": 1, "duty": 0.5, "voltage_V": 6.0,
                                                    "reference_rad": None}]
    assert got["/ekf/state"] == [] and got["/plant/truth"] == [] and got["/can/frames"] == []
    (event,) = [m for _, m in got["/events"]]
    assert event["kind"] == "invalid_message" and event["level"] == "error"
    assert "8 in total" in event["message"]


def test_can_frames_off_ignores_frames(tmp_path):
    path = tmp_path / "noframes.mcap"
    with Recorder(path, config_toml="", bus="none", can_frames=False) as rec:
        rec.frame(1, 0x10, b"\x00", "rx")
        rec.command(1, 0, 0.5, 6.0)
    assert rec.stats.written["/can/frames"] == 0
    with open(path, "rb") as fh:
        (meta,) = list(make_reader(fh).iter_metadata())
    assert meta.metadata["can_frames"] == "false"


def test_a_topic_without_messages_has_no_channel_and_reads_empty(tmp_path):
    """A channel is written with its first message: a run with no truth and no frames (a real
    rig's, frames off) has neither channel, and the reader reads both as empty while the
    topics that were handed over read back whole."""
    path = tmp_path / "partial.mcap"
    with Recorder(path, config_toml="", bus="none", can_frames=False) as rec:
        for k in range(50):
            rec.encoder(k * 1_000_000, k, 100 + k, 0.01 * k, 1000 * k)
            rec.command(k * 1_000_000, k, 0.5, 6.0)
        rec.event(0, "info", "start", "run started")
    with open(path, "rb") as fh:
        summary = make_reader(fh, validate_crcs=True).get_summary()
    assert {c.topic for c in summary.channels.values()} == {
        "/rig/encoder", "/rig/command", "/events", LOG_TOPIC}
    log = reader.read_log(path)
    assert list(log.series["/rig/encoder"]["counts"]) == [100 + k for k in range(50)]
    assert list(log.series["/rig/command"]["seq"]) == list(range(50))
    for topic in ("/ekf/state", "/plant/truth", "/loop/timing"):
        series = log.series[topic]
        assert len(series) == 0 and set(series.fields) == set(TOPICS[topic][1])
    assert log.frames == {"rx": 0, "tx": 0} and [e.kind for e in log.events] == ["start"]


def test_unwritable_path_is_one_line_input_error(tmp_path):
    rec = Recorder(tmp_path / "no" / "such" / "dir.mcap", config_toml="", bus="none")
    with pytest.raises(InputError) as info:
        rec.start()
    assert "cannot write" in str(info.value) and "\n" not in str(info.value)
    assert rec.close().total_written == 0


def test_close_is_idempotent_and_file_stays_valid(tmp_path):
    path = tmp_path / "twice.mcap"
    rec = Recorder(path, config_toml="", bus="none")
    assert rec.close().total_written == 0          # before start: nothing to do
    rec = Recorder(path, config_toml="", bus="none")
    rec.start()
    rec.command(1, 0, 0.5, 6.0)
    first = rec.close()
    rec.command(2, 1, 0.5, 6.0)                    # after close: ignored
    assert rec.close() == first
    assert len(_read_all(path)["/rig/command"]) == 1


def test_exception_inside_with_still_closes_a_valid_file(tmp_path):
    path = tmp_path / "exc.mcap"
    with pytest.raises(RuntimeError), Recorder(path, config_toml="", bus="none") as rec:
        rec.command(1, 0, 0.5, 6.0)
        raise RuntimeError("boom")
    assert len(_read_all(path)["/rig/command"]) == 1


def test_open_file_is_readable_up_to_the_last_flush(tmp_path):
    """While recording, every flush interval closes a chunk on disk: a reader of the file as
    it is (no summary yet) sees the messages up to the last flush."""
    path = tmp_path / "live.mcap"
    rec = Recorder(path, config_toml="", bus="none", flush_interval_s=0.1)
    rec.start()
    try:
        for k in range(200):
            rec.command(k, k, 0.5, 6.0)
        # the writer reports what it has written after each flush (fsync)
        wait_until(lambda: rec.stats.written["/rig/command"] == 200, "the flush of 200 commands")
        data = path.read_bytes()
    finally:
        rec.close()
    seqs = []
    records = StreamReader(io.BytesIO(data), validate_crcs=True).records
    with pytest.raises(EndOfFile):     # no footer yet: reading runs off the end of the data
        for record in records:
            if type(record).__name__ == "Message":
                seqs.append(json.loads(record.data)["seq"])
    assert seqs == list(range(200))


def test_hand_offs_from_several_threads_are_each_written_once(tmp_path):
    """Four threads hand over at once (the loop and the emulator thread do): every message is
    written exactly once, none dropped, whichever thread happens to pass a batch on."""
    path = tmp_path / "threads.mcap"
    per_thread, threads = 20000, 4
    rec = Recorder(path, config_toml="", bus="none", queue_size=10**6)
    rec.start()

    def produce(j: int) -> None:
        for k in range(j * per_thread, (j + 1) * per_thread):
            rec.command(k, k, 0.5, 6.0)
            if k % 50 == 0:
                rec.event(k, "info", "tick", str(k))

    workers = [threading.Thread(target=produce, args=(j,)) for j in range(threads)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    stats = rec.close()
    assert stats.dropped == 0 and stats.invalid == 0 and stats.error is None
    got = _read_all(path)
    seqs = sorted(m["seq"] for _, m in got["/rig/command"])
    assert seqs == list(range(threads * per_thread))
    ticks = sorted(int(m["message"]) for _, m in got["/events"])
    assert ticks == list(range(0, threads * per_thread, 50))


def _wait_until_exited(pid: int) -> None:
    """Until ``pid`` (a child of this process) has exited, leaving it to be reaped."""
    os.waitid(os.P_PID, pid, os.WEXITED | os.WNOWAIT)


def test_writer_process_death_is_reported_with_the_loss(tmp_path):
    """The writer is killed mid-run: hand-offs go on without blocking, close says what
    happened and how many messages were not written; the file keeps what was flushed."""
    path = tmp_path / "dead.mcap"
    rec = Recorder(path, config_toml="", bus="none", flush_interval_s=0.1)
    rec.start()
    for k in range(1000):
        rec.command(k, k, 0.5, 6.0)
    # passed on by the flusher, flushed by the writer
    wait_until(lambda: rec.stats.written["/rig/command"] == 1000, "the flush of 1000 commands")
    pid = rec.writer_pid
    os.kill(pid, signal.SIGKILL)
    _wait_until_exited(pid)
    for k in range(1000, 3000):
        rec.command(k, k, 0.5, 6.0)
    assert rec.state is RecorderState.FAILED
    t0 = time.monotonic()
    stats = rec.close()
    assert time.monotonic() - t0 < 5.0
    assert stats.error is not None and "exit code -9" in stats.error
    assert stats.error.endswith("; 2000 messages not written")
    assert rec.state is RecorderState.CLOSED and rec.figures is None
    assert rec.close() == stats
    log = reader.read_log(path)
    assert log.recovery is not None
    assert list(log.series["/rig/command"]["seq"]) == list(range(1000))


def test_states_and_figures_of_a_recorder_that_finishes(tmp_path):
    rec = Recorder(tmp_path / "ok.mcap", config_toml="", bus="none")
    assert rec.state is RecorderState.NEW and rec.figures is None
    rec.start()
    assert rec.state is RecorderState.RUNNING
    rec.command(5, 0, 0.5, 6.0)
    assert rec.figures is None                      # not before close
    rec.close()
    assert rec.state is RecorderState.CLOSED
    assert rec.figures["cycles"] == 1 and rec.figures["bus"] == "none"
    unwritable = Recorder(tmp_path / "no" / "dir.mcap", config_toml="", bus="none")
    with pytest.raises(InputError):
        unwritable.start()
    assert unwritable.state is RecorderState.CLOSED and unwritable.figures is None


@pytest.mark.parametrize("backlog", ["pipe with room", "pipe full"])
def test_close_kills_a_writer_that_does_not_finish_in_time(tmp_path, backlog):
    """The writer is stopped (SIGSTOP: a hung disk, a debugger): close waits its timeout,
    kills it and says so; the hand-offs it could not pass on are counted."""
    path = tmp_path / "stopped.mcap"
    rec = Recorder(path, config_toml="", bus="none", queue_size=1000)
    rec.start()
    pid = rec.writer_pid
    stop(pid)
    for k in range(1000 if backlog == "pipe with room" else 100000):
        rec.command(k, k, 0.5, 6.0)
    t0 = time.monotonic()
    stats = rec.close(timeout_s=1.0)
    elapsed = time.monotonic() - t0
    assert 1.0 <= elapsed < 5.0
    assert stats.error.startswith("the writer process did not finish the file within 1 s "
                                  "and was killed")
    if backlog == "pipe full":
        assert stats.dropped > 0 and stats.error.endswith(" messages not written")
    assert rec.state is RecorderState.CLOSED and rec.figures is None
    assert gone(pid)
    assert rec.close() == stats


def _in_pipe_write(tid: int) -> bool:
    """Thread ``tid`` of this process sleeps in a write to a pipe."""
    if proc_state(os.getpid(), tid) != "S":
        return False
    with open(f"/proc/self/task/{tid}/wchan") as fh:
        return "pipe_write" in fh.read()


def test_close_frees_a_sender_stuck_in_a_blocking_write(tmp_path):
    """A blocking recorder whose writer stops: the producing thread blocks in its write with
    the pipe full. close() still returns at its timeout (the writer killed, the stuck write
    broken), and the producer comes back."""
    path = tmp_path / "stuck.mcap"
    rec = Recorder(path, config_toml="", bus="none", blocking=True)
    rec.start()
    pid = rec.writer_pid
    stop(pid)

    def produce() -> None:
        for k in range(200000):
            rec.command(k, k, 0.5, 6.0)

    producer = threading.Thread(target=produce, daemon=True)
    producer.start()
    wait_until(lambda: producer.native_id is not None and _in_pipe_write(producer.native_id),
           "the producer blocked writing to the full pipe")
    t0 = time.monotonic()
    stats = rec.close(timeout_s=1.0)
    assert time.monotonic() - t0 < 5.0
    producer.join(10.0)
    assert not producer.is_alive()
    assert "did not finish the file within 1 s and was killed" in stats.error
    assert rec.figures is None and gone(pid)


_ENDINGS = ["normal close", "normal close after drops", "stalled writer killed, pipe with room",
            "stalled writer killed, pipe full", "writer death", "disk full"]


@pytest.mark.parametrize("ending", _ENDINGS)
def test_every_message_handed_over_is_accounted_for(tmp_path, ending):
    """However the recording ends, every message handed over is written, dropped (the queue
    full), invalid or counted as not written, in the recorder's stats and in the close's
    error; the file holds at least what is counted written (what a killed or failed writer
    left past its last flush is counted not written), and no more than what was not dropped.
    When the file is finished its own events say what was dropped, and its review summary
    counts them."""
    path = tmp_path / "loss.mcap"
    handed = 100000 if ending in ("stalled writer killed, pipe full", "normal close after drops",
                                  "disk full") else 1000
    rec = Recorder(path, config_toml="", bus="none", queue_size=1000, chunk_size_bytes=16384,
                   flush_interval_s=0.1)
    rec.start()
    pid = rec.writer_pid
    timeout_s = 60.0
    if ending in ("normal close after drops", "stalled writer killed, pipe with room",
                  "stalled writer killed, pipe full"):
        stop(pid)
    if ending == "disk full":
        limit = path.stat().st_size + 40000      # room for a few chunks, then EFBIG
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (limit, limit))
    for k in range(handed // 2):
        rec.command(k, k, 0.5, 6.0)
    if ending == "writer death":
        wait_until(lambda: rec.stats.written["/rig/command"] == handed // 2, "a flush")
        os.kill(pid, signal.SIGKILL)
        _wait_until_exited(pid)
    for k in range(handed // 2, handed):
        rec.command(k, k, 0.5, 6.0)
    if ending == "normal close after drops":
        os.kill(pid, signal.SIGCONT)
    if ending.startswith("stalled"):
        timeout_s = 1.0
    stats = rec.close(timeout_s=timeout_s)

    assert stats.handed == handed
    assert stats.hand_offs_written + stats.dropped + stats.invalid + stats.not_written == handed
    assert stats.invalid == 0
    in_file, own = _readable(path)
    assert stats.hand_offs_written <= in_file <= handed - stats.dropped
    if stats.not_written:
        assert stats.error is not None
        assert stats.error.endswith(f"; {stats.not_written} messages not written")
    if ending.startswith("normal"):
        assert stats.error is None and stats.not_written == 0
        assert in_file == stats.hand_offs_written
        assert len(own) == stats.own_events
        reported = sum(int(m["message"].split("dropped ")[1].split()[0])
                       for m in own if m["kind"] == "queue_overflow")
        assert reported == stats.dropped
        assert (stats.dropped > 0) == (ending == "normal close after drops")
        assert rec.figures["events"].get("queue_overflow", 0) == len(own)
    else:
        assert stats.error is not None and stats.not_written > 0 and rec.figures is None
    if ending == "stalled writer killed, pipe with room":
        assert stats.dropped == 0 and stats.not_written == handed   # all still in the pipe
    if ending == "writer death":
        assert stats.hand_offs_written == handed // 2 and stats.dropped == 0
    if ending == "disk full":
        assert "File too large" in stats.error
