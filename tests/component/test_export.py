"""``sma-hil export``: a log's CAN frames read back by python-can's readers (and asammdf for
MF4) frame for frame, its signals as CSV and Parquet column for column, and bad input.

What the log holds is read with the mcap library alone (independent of sma_hil's reader)."""

from __future__ import annotations

import csv
import json
import math
import signal
import subprocess

import can
import numpy as np
import pytest
from mcap.reader import make_reader
from support.harness import cli_command, wait_until

from sma_hil import cli, config
from sma_hil.log.export import SIGNAL_TOPICS, columns_of, table_columns
from sma_hil.log.recorder import Recorder
from sma_hil.runtime import session

#: How far a read-back timestamp may be from the log's, s: the writer's resolution (candump's
#: and ASC's microseconds, BLF's nanoseconds, MF4's float seconds from a start in us). ASC's
#: start time is in milliseconds, so ASC's absolute times are checked to that and its times
#: from the first frame to the microsecond.
RESOLUTION_S = {".log": 1e-6, ".asc": 1e-6, ".blf": 1e-9, ".mf4": 1e-6}


def _messages(path, topics):
    """(log time ns, message) per topic in ``topics``, in the file's order."""
    out: dict[str, list[tuple[int, dict]]] = {t: [] for t in topics}
    with open(path, "rb") as fh:
        for _s, channel, message in make_reader(fh).iter_messages(log_time_order=False):
            if channel.topic in out:
                out[channel.topic].append((message.log_time, json.loads(message.data)))
    return out


def _frames(path) -> list[tuple[int, dict]]:
    """The log's frames in time order (stable: the file's order within a time)."""
    return sorted(_messages(path, ["/can/frames"])["/can/frames"], key=lambda m: m[0])


@pytest.fixture(scope="module")
def lockstep_log(tmp_path_factory):
    """A lockstep run with frame faults: corrupt, duplicated and reordered frames on the bus."""
    path = tmp_path_factory.mktemp("export") / "lockstep.mcap"
    session.execute(config.Config(), session.RunOptions(
        log=str(path), lockstep=True, duration_s=1.0,
        faults="corrupt=0.02,duplicate=0.02,reorder=0.02,seed=5"))
    return path


@pytest.fixture(scope="module")
def random_log(tmp_path_factory):
    """Frames of every length 0-8, standard and extended ids, both directions, at nanosecond
    log times partly out of order (a received frame carries the bus's receive time)."""
    rng = np.random.default_rng(11)
    path = tmp_path_factory.mktemp("export") / "random.mcap"
    n = 3000
    t = 1_797_000_000_000_000_000 + np.cumsum(rng.integers(1, 400_000, n))
    t[::7] -= rng.integers(0, 900_000, len(t[::7]))          # some before their predecessor
    t[5:40:3] = t[4]                                        # and some at one time
    with Recorder(path, config_toml=config.dumps(config.Config()), bus="virtual:test",
                  blocking=True) as rec:
        for k in range(n):
            extended = rng.random() < 0.3
            frame_id = int(rng.integers(0x800, 1 << 29) if extended else rng.integers(0, 0x800))
            data = rng.integers(0, 256, int(rng.integers(0, 9)), dtype=np.uint8).tobytes()
            rec.frame(int(t[k]), frame_id, data, "rx" if rng.random() < 0.5 else "tx")
    return path


def _read_back(path, suffix):
    if suffix == ".asc":
        return list(can.ASCReader(path, relative_timestamp=False))
    return list(can.LogReader(path))


def _assert_frames_equal(got: list[can.Message], want: list[tuple[int, dict]], suffix: str):
    assert len(got) == len(want)
    t_log = np.array([t for t, _ in want], dtype=np.int64)
    t_got = np.array([m.timestamp for m in got])
    slack = 2 * np.spacing(t_got)                 # python-can's timestamps are float seconds
    if suffix == ".asc":
        assert np.all(np.abs(t_got - t_log / 1e9) <= 1e-3 + slack)
        rel_log = (t_log - t_log[0]) / 1e9
        assert np.all(np.abs((t_got - t_got[0]) - rel_log) <= RESOLUTION_S[suffix] + slack)
    else:
        assert np.all(np.abs(t_got - t_log / 1e9) <= RESOLUTION_S[suffix] + slack)
    for msg, (_t, frame) in zip(got, want, strict=True):
        assert (msg.arbitration_id, msg.dlc, bytes(msg.data).hex(), msg.is_rx) == (
            frame["id"], frame["dlc"], frame["data_hex"], frame["dir"] == "rx")
        assert msg.is_extended_id == (frame["id"] > 0x7FF)
        assert not (msg.is_error_frame or msg.is_remote_frame or msg.is_fd)


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".mf4"])
@pytest.mark.parametrize("which", ["lockstep_log", "random_log"])
def test_can_export_reads_back_frame_for_frame(request, tmp_path, which, suffix):
    log = request.getfixturevalue(which)
    out = tmp_path / f"frames{suffix}"
    assert cli.main(["export", str(log), "--to", str(out)]) == 0
    want = _frames(log)
    assert len(want) > 1000
    _assert_frames_equal(_read_back(out, suffix), want, suffix)


@pytest.mark.parametrize("ms", [0, 7, 83, 99, 100, 999])
def test_asc_keeps_the_start_when_it_falls_early_in_a_second(tmp_path, ms):
    """The ASC's start (its Begin Triggerblock time, to the millisecond) read back for a first
    frame in the first 100 ms of a second too: python-can alone writes 83 ms as ".83", read
    as 830 ms, and every frame came back that much late."""
    log = tmp_path / "early.mcap"
    t0 = 1_797_000_000_000_000_000 + ms * 1_000_000 + 456_789
    with Recorder(log, config_toml="", bus="virtual:test", blocking=True) as rec:
        for k in range(20):
            rec.frame(t0 + k * 1_000_000, 0x10 + k, bytes([k]), "rx")
    out = tmp_path / "early.asc"
    assert cli.main(["export", str(log), "--to", str(out)]) == 0
    _assert_frames_equal(_read_back(out, ".asc"), _frames(log), ".asc")


def test_mf4_reads_back_with_asammdf(random_log, tmp_path):
    """asammdf itself, not through python-can, sees the ASAM bus-logging channels."""
    from asammdf import MDF

    out = tmp_path / "frames.mf4"
    assert cli.main(["export", str(random_log), "--to", str(out)]) == 0
    want = _frames(random_log)
    mdf = MDF(out)
    try:
        ids = mdf.get("CAN_DataFrame.ID")
        dlc = mdf.get("CAN_DataFrame.DLC").samples
        data = mdf.get("CAN_DataFrame.DataBytes").samples
        direction = mdf.get("CAN_DataFrame.Dir").samples
        ide = mdf.get("CAN_DataFrame.IDE").samples
        start_s = mdf.header.start_time.timestamp()
    finally:
        mdf.close()
    t_log = np.array([t for t, _ in want])
    assert np.all(np.abs(ids.timestamps + start_s - t_log / 1e9) <= 1e-6 + 1e-6)
    for k, (_t, frame) in enumerate(want):
        assert int(ids.samples[k]) == frame["id"]
        assert int(dlc[k]) == frame["dlc"]
        assert bytes(data[k][:frame["dlc"]]).hex() == frame["data_hex"]
        assert int(direction[k]) == (0 if frame["dir"] == "rx" else 1)   # ASAM: 0 Rx, 1 Tx
        assert bool(ide[k]) == (frame["id"] > 0x7FF)


def _expected_columns(log) -> tuple[dict[str, list[tuple[int, dict]]], int]:
    got = _messages(log, [*SIGNAL_TOPICS, "/events"])
    start = min(t for msgs in got.values() for t, _ in msgs)
    return {topic: sorted(m, key=lambda m: m[0]) for topic, m in got.items()}, start


def _field_values(topic: str, message: dict) -> list:
    out: list = []
    for name, value in message.items():
        out.extend(value if name == "var" else [value])
    assert len(out) == len(columns_of(topic))
    return out


def _check_table(rows: list[dict], log, parse) -> None:
    """``rows`` (column -> cell) against the log: every message once, in time order, its
    topic's columns equal to its fields, every other column empty; ``parse`` reads a cell."""
    want, start = _expected_columns(log)
    times = [parse("log_time_ns", r["log_time_ns"]) for r in rows]
    assert times == sorted(times)
    assert len(rows) == sum(len(m) for m in want.values())
    by_topic: dict[str, list[dict]] = {}
    for r in rows:
        by_topic.setdefault(r["topic"], []).append(r)
    assert set(by_topic) == {t for t, m in want.items() if m}
    all_columns = table_columns()
    for topic, messages in want.items():
        mine = columns_of(topic) if topic != "/events" else [
            "/events/level", "/events/kind", "/events/message"]
        others = [c for c in all_columns if c not in mine and c.startswith("/")]
        # the table's order is log time's; within a time the file's (a stable sort)
        for r, (t, message) in zip(by_topic.get(topic, []), messages, strict=True):
            assert parse("log_time_ns", r["log_time_ns"]) == t
            assert parse("t_s", r["t_s"]) == (t - start) / 1e9
            values = _field_values(topic, message) if topic != "/events" else [
                message["level"], message["kind"], message["message"]]
            assert [parse(c, r[c]) for c in mine] == values
            assert all(parse(c, r[c]) is None for c in others)


def test_csv_columns_equal_the_log(lockstep_log, tmp_path):
    out = tmp_path / "signals.csv"
    assert cli.main(["export", str(lockstep_log), "--to", str(out)]) == 0
    with out.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        assert reader.fieldnames == table_columns()
        rows = list(reader)

    def parse(column: str, cell: str):
        if cell == "" and column.startswith("/"):
            return None
        if column in ("log_time_ns", "topic") or column.startswith("/events/"):
            return int(cell) if column == "log_time_ns" else cell
        if column.endswith(("deadline_miss", "late_arrival")):
            return {"True": True, "False": False}[cell]
        number = float(cell)
        return int(cell) if number.is_integer() and "." not in cell and "e" not in cell \
            else number

    _check_table(rows, lockstep_log, parse)
    # the log's nulls (the open loop's reference, the innovation before the first update)
    assert any(r["/rig/command/reference_rad"] == "" and r["topic"] == "/rig/command"
               for r in rows)


def test_parquet_columns_equal_the_log(lockstep_log, tmp_path):
    import pyarrow.parquet as pq

    out = tmp_path / "signals.parquet"
    assert cli.main(["export", str(lockstep_log), "--to", str(out)]) == 0
    table = pq.read_table(out)
    assert table.column_names == table_columns()
    assert str(table.schema.field("/rig/encoder/seq").type) == "int64"
    assert str(table.schema.field("/loop/timing/deadline_miss").type) == "bool"
    assert str(table.schema.field("/loop/timing/late_arrival").type) == "bool"
    rows = table.to_pylist()

    def parse(column: str, cell):
        assert not (isinstance(cell, float) and math.isnan(cell)), "a null is null, not NaN"
        return cell

    _check_table(rows, lockstep_log, parse)


def test_the_command_line_writes_the_file(lockstep_log, tmp_path, cli):
    out = tmp_path / "frames.blf"
    res = cli("export", str(lockstep_log), "--to", str(out))
    assert res.returncode == 0, res.stderr
    n = len(_frames(lockstep_log))
    assert res.stderr == f"wrote {n} CAN frames to {out}\n"
    assert len(list(can.BLFReader(out))) == n


def _one_line_error(capsys, argv, needle) -> None:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("sma-hil export: ") and needle in err, err


def test_bad_input_is_one_line_and_exit_2(lockstep_log, tmp_path, capsys):
    log = str(lockstep_log)
    _one_line_error(capsys, ["export", log, "--to", str(tmp_path / "x.txt")],
                    "unknown format '.txt'")
    _one_line_error(capsys, ["export", log, "--to", str(tmp_path / "x")], "unknown format")
    _one_line_error(capsys, ["export", str(tmp_path / "missing.mcap"), "--to",
                             str(tmp_path / "x.asc")], "no such file")
    text = tmp_path / "notes.mcap"
    text.write_text("not a log\n")
    _one_line_error(capsys, ["export", str(text), "--to", str(tmp_path / "x.asc")],
                    "not an MCAP file")
    _one_line_error(capsys, ["export", log, "--to", str(tmp_path / "no" / "x.csv")],
                    "does not exist")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.mcap"]   # nothing written


def test_an_output_is_never_overwritten_without_force(lockstep_log, tmp_path, capsys):
    out = tmp_path / "frames.asc"
    out.write_text("keep me\n")
    _one_line_error(capsys, ["export", str(lockstep_log), "--to", str(out)], "--force")
    assert out.read_text() == "keep me\n"
    assert cli.main(["export", str(lockstep_log), "--to", str(out), "--force"]) == 0
    assert len(list(can.ASCReader(out))) == len(_frames(lockstep_log))
    assert [p.name for p in tmp_path.iterdir()] == ["frames.asc"]     # no partial file left


def test_a_log_without_frames_has_nothing_to_export(tmp_path, capsys):
    log = tmp_path / "quiet.mcap"
    with Recorder(log, config_toml=config.dumps(config.Config()), bus="virtual:test",
                  can_frames=False, blocking=True) as rec:
        rec.frame(1, 0x10, b"\x01", "tx")           # ignored: frames are off
        rec.encoder(1, 0, 0, 0.0, 0)
    _one_line_error(capsys, ["export", str(log), "--to", str(tmp_path / "x.blf")],
                    "did not record its CAN frames")
    assert cli.main(["export", str(log), "--to", str(tmp_path / "x.csv")]) == 0


@pytest.mark.slow
def test_an_interrupted_export_leaves_no_file(tmp_path):
    """SIGINT while the table is being written: one line, exit 130, neither the output nor its
    partial file left (and an existing output kept as it was)."""
    log = tmp_path / "long.mcap"
    with Recorder(log, config_toml=config.dumps(config.Config()), bus="virtual:test",
                  blocking=True) as rec:
        for k in range(30000):
            t = 10**18 + k * 10**6
            rec.encoder(t, k, k, 0.001 * k, k)
            rec.command(t, k, 0.5, 7.0)
            rec.ekf(t, k, (0.1, 0.2, 100.0, 40.0, 1e-4, 1e-3, 4.0, 1.0, 0.0, 0.5))
            rec.timing(t, k, 80.0, 1000.0, False)
    out = tmp_path / "signals.csv"
    out.write_text("the old table\n")
    proc = subprocess.Popen([*cli_command(), "export", str(log), "--to", str(out), "--force"],
                            stderr=subprocess.PIPE, text=True)
    wait_until(lambda: list(tmp_path.glob(".signals.partial-*")), "the export's partial file",
               proc, poll_s=0.001)
    proc.send_signal(signal.SIGINT)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert err == "sma-hil export: interrupted by SIGINT\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["long.mcap", "signals.csv"]
    assert out.read_text() == "the old table\n"
