"""``sma-hil run --live``: a real WebSocket client speaking the Foxglove protocol (the
``websockets`` package) on 127.0.0.1 during a lockstep run; what it receives against the run's
own log; where the server listens; bad addresses.

foxglove-sdk's server speaks the protocol under the subprotocol name ``foxglove.sdk.v1`` (the
same messages as the older ``foxglove.websocket.v1``, which it no longer accepts): the client
offers both, as Foxglove's app does, and must get the first."""

from __future__ import annotations

import asyncio
import json
import re
import signal
import socket
import struct
import subprocess
import threading
import time
from pathlib import Path

import jsonschema
import pytest
import websockets
from mcap.reader import make_reader
from support import REPO
from support.harness import HANG_S, cli_command
from websockets.typing import Subprotocol

from sma_hil import cli, config
from sma_hil.log.live import DEFAULT_ADDRESS, RIG_TOPICS, parse_address
from sma_hil.log.schema import (
    APPLIED_SCHEMA_NAME,
    APPLIED_TOPIC,
    LOG_SCHEMA_NAME,
    LOG_TOPIC,
    TOPICS,
    applied_schema,
    log_schema,
    schema_of,
)
from sma_hil.rig import protocol

SUBPROTOCOL = Subprotocol("foxglove.sdk.v1")
OLD_SUBPROTOCOL = Subprotocol("foxglove.websocket.v1")
MESSAGE_DATA = 0x01              # the protocol's binary opcode of a message
BANNER = re.compile(r"live view ws://([\d.]+):(\d+)")


def _start_run(tmp_path: Path, live: str, duration_s: float) -> tuple[subprocess.Popen, str]:
    """``sma-hil run --lockstep --live ...`` as a subprocess, up to its banner (returned)."""
    proc = subprocess.Popen(
        [*cli_command(), "run", "--lockstep", "--duration", str(duration_s), "-q",
         "--log", str(tmp_path / "run.mcap"), "--live", *([live] if live else [])],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    for line in proc.stderr:
        if line.startswith("sma-hil run: ") and "; log " in line:
            return proc, line
    proc.wait(30)
    pytest.fail(f"no banner; exit code {proc.returncode}")


async def _watch(port: int, ready: threading.Event | None = None,
                 flowing: threading.Event | None = None,
                 ) -> tuple[list[dict], dict[int, list[tuple[int, bytes]]]]:
    """Connect, subscribe to every advertised channel and take messages until the server
    goes away (the run ended): the channels and, per channel id, (log time, payload).
    ``ready`` is set once the first subscription is sent, ``flowing`` once the first message
    came (the server has taken the subscriptions)."""
    channels: list[dict] = []
    got: dict[int, list[tuple[int, bytes]]] = {}
    subscribed: dict[int, int] = {}            # subscription id -> channel id
    async with websockets.connect(f"ws://127.0.0.1:{port}", max_size=None,
                                  subprotocols=[SUBPROTOCOL, OLD_SUBPROTOCOL]) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        try:
            async for frame in ws:
                if isinstance(frame, str):
                    op = json.loads(frame)
                    if op["op"] == "advertise":
                        new = [c for c in op["channels"] if c["id"] not in subscribed.values()]
                        channels.extend(new)
                        subs = [{"id": len(subscribed) + i, "channelId": c["id"]}
                                for i, c in enumerate(new)]
                        subscribed.update({s["id"]: s["channelId"] for s in subs})
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                        if ready is not None:
                            ready.set()
                    continue
                assert frame[0] == MESSAGE_DATA
                if flowing is not None:
                    flowing.set()
                sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                got.setdefault(subscribed[sub_id], []).append((log_time, bytes(frame[13:])))
        except websockets.ConnectionClosed:
            pass
    return channels, got


def _file_messages(path: Path) -> dict[str, list[tuple[int, dict]]]:
    out: dict[str, list[tuple[int, dict]]] = {}
    with path.open("rb") as fh:
        for _s, channel, m in make_reader(fh).iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((m.log_time, json.loads(m.data)))
    return out


@pytest.mark.slow
def test_a_client_receives_the_channels_schemas_and_messages_of_a_run(tmp_path):
    proc, banner = _start_run(tmp_path, "127.0.0.1:0", 10.0)
    try:
        host, port = BANNER.search(banner).groups()
        assert host == "127.0.0.1"
        channels, got = asyncio.run(asyncio.wait_for(_watch(int(port)), 120))
    finally:
        out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, out + err

    by_topic = {c["topic"]: c for c in channels}
    assert set(by_topic) == {*TOPICS, LOG_TOPIC}      # the log's topics, twins included
    file = _file_messages(tmp_path / "run.mcap")
    with (tmp_path / "run.mcap").open("rb") as fh:
        summary = make_reader(fh).get_summary()
    file_schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    for topic, channel in by_topic.items():
        # the same schema as the file's, and the messages decode and validate against it
        assert channel["encoding"] == "json" and channel["schemaEncoding"] == "jsonschema"
        assert channel["schemaName"] == file_schemas[topic].name
        assert json.loads(channel["schema"]) == json.loads(file_schemas[topic].data)
        validator = jsonschema.Draft202012Validator(json.loads(channel["schema"]))
        received = [(t, json.loads(data)) for t, data in got.get(channel["id"], [])]
        for _t, message in received:
            validator.validate(message)
        # what came is what the file holds: a run of its messages, in order, at their times
        if received:
            start = file[topic].index(received[0])
            assert file[topic][start:start + len(received)] == received
    assert by_topic[LOG_TOPIC]["schemaName"] == LOG_SCHEMA_NAME
    for topic in ("/rig/encoder", "/rig/command", "/ekf/state", "/plant/truth",
                  "/loop/timing", "/can/frames"):
        assert len(got.get(by_topic[topic]["id"], [])) > 1000, topic
    kinds = [json.loads(d)["kind"] for _t, d in got[by_topic["/events"]["id"]]]
    names = [json.loads(d)["name"] for _t, d in got[by_topic[LOG_TOPIC]["id"]]]
    assert "stop" in kinds and names == kinds          # each event and its Foxglove twin


def _listening(pid: int) -> list[tuple[str, int]]:
    """The TCP sockets process ``pid`` listens on: (address, port) each."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        target = fd.readlink().as_posix() if fd.is_symlink() else ""
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = []
    for table, size in (("tcp", 4), ("tcp6", 16)):
        for row in Path(f"/proc/net/{table}").read_text().splitlines()[1:]:
            cols = row.split()
            local, state, inode = cols[1], cols[3], cols[9]
            if state == "0A" and inode in inodes:              # LISTEN
                addr_hex, port_hex = local.split(":")
                raw = bytes.fromhex(addr_hex)
                if size == 4:
                    addr = socket.inet_ntop(socket.AF_INET, raw[::-1])
                else:
                    addr = socket.inet_ntop(socket.AF_INET6, b"".join(
                        raw[i:i + 4][::-1] for i in range(0, 16, 4)))
                out.append((addr, int(port_hex, 16)))
    return out


def _children(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        out.extend(int(p) for p in (task / "children").read_text().split())
    return out


@pytest.mark.slow
def test_by_default_it_listens_on_loopback_only(tmp_path):
    assert parse_address(DEFAULT_ADDRESS) == ("127.0.0.1", 8765)
    assert cli.build_parser().parse_args(["run", "--live"]).live_view == DEFAULT_ADDRESS
    assert cli.build_parser().parse_args(["run"]).live_view is None
    proc, banner = _start_run(tmp_path, "", 10.0)
    try:
        assert "live view ws://127.0.0.1:8765" in banner
        sockets = [s for pid in (proc.pid, *_children(proc.pid)) for s in _listening(pid)]
    finally:
        proc.communicate(timeout=120)
    assert proc.returncode == 0
    assert sockets == [("127.0.0.1", 8765)]            # one server, on loopback alone


def test_a_run_without_live_listens_nowhere(tmp_path):
    proc = subprocess.Popen([*cli_command(), "run", "--lockstep", "--duration", "10", "-q",
                             "--log", str(tmp_path / "run.mcap")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stderr is not None
        assert "; log " in proc.stderr.readline()
        assert [s for pid in (proc.pid, *_children(proc.pid)) for s in _listening(pid)] == []
    finally:
        proc.communicate(timeout=120)
    assert proc.returncode == 0


@pytest.mark.parametrize("address, needle", [
    ("127.0.0.1:x", "the port is not a number"), ("127.0.0.1:70000", "0-65535"),
    ("::1", "[ADDR]:PORT"), ("[::1", "not HOST:PORT")])
def test_a_bad_address_is_one_line_and_exit_2(tmp_path, capsys, address, needle):
    log = tmp_path / "run.mcap"
    assert cli.main(["run", "--lockstep", "--duration", "1", "-q", "--log", str(log),
                     "--live", address]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err
    assert not log.exists()


def test_an_address_in_use_is_one_line_and_exit_2(tmp_path, capsys):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        log = tmp_path / "run.mcap"
        assert cli.main(["run", "--lockstep", "--duration", "1", "-q", "--log", str(log),
                         "--live", f"127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"cannot listen on 127.0.0.1:{port}" in err, err
    assert not log.exists()                            # no log: nothing was run


def test_addresses_parse():
    assert parse_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_address(":9000") == ("127.0.0.1", 9000)
    assert parse_address("192.168.1.5") == ("192.168.1.5", 8765)
    assert parse_address("[::1]:9001") == ("::1", 9001)
    assert parse_address("9000") == ("127.0.0.1", 9000)     # digits alone: a port, not a host


LAYOUT = REPO / "docs" / "foxglove-layout.json"


def test_the_shipped_layout_plots_what_the_log_holds():
    """Every plotted path of docs/foxglove-layout.json is a field of a log topic or of its
    two-sigma script's output (whose inputs and the fields it reads are the log's), the Log
    panel shows /events/log, and every panel of the mosaic is configured."""
    layout = json.loads(LAYOUT.read_text())
    (node,) = layout["userNodes"].values()
    source = node["sourceCode"]
    output = re.search(r'export const output = "([^"]+)"', source).group(1)
    inputs = json.loads(re.search(r"export const inputs = (\[[^\]]*\])", source).group(1))
    assert inputs == ["/ekf/state"]
    read = set(re.findall(r"\bm\.(\w+)", source))
    assert read and read <= set(TOPICS["/ekf/state"][1])
    returned = set(re.findall(r"(\w+): m\.", source))
    band_type = re.search(r"type Band = \{([^}]*)\}", source).group(1)
    assert returned == set(re.findall(r"(\w+): number", band_type))  # what its type says

    fields = {topic: set(props) for topic, (_name, props) in TOPICS.items()}
    fields[output] = returned
    plotted = set()
    for panel_id, panel in layout["configById"].items():
        if panel_id.startswith("Plot!"):
            for p in panel["paths"]:
                topic, _, field = p["value"].partition(".")
                assert field in fields[topic], p["value"]
                plotted.add(p["value"])
        else:
            assert panel_id.startswith("RosOut!") and panel["topicToRender"] == LOG_TOPIC
    for state in ("theta_rad", "sigma_MPa", "temp_C"):
        assert {f"/ekf/state.{state}", f"/plant/truth.{state}"} <= plotted
    assert {"/rig/command.voltage_V", "/loop/timing.latency_us"} <= plotted
    assert len([p for p in plotted if p.startswith(output)]) == 6     # 3 bands, 2 edges each

    def leaves(tree):
        return [tree] if isinstance(tree, str) else leaves(tree["first"]) + leaves(
            tree["second"])

    assert sorted(leaves(layout["layout"])) == sorted(layout["configById"])


# ---- sma-hil emulate --live: the emulated rig as its own process, served ------------------

EMULATE_BANNER = re.compile(r"^sma-hil emulate: live view ws://([\d.]+):(\d+)$")


def _start_emulate(*args: str) -> tuple[subprocess.Popen, str, str]:
    """``sma-hil emulate --slcan-pty ARGS`` up to its pty's path: (process, device, the first
    line of its stderr)."""
    proc = subprocess.Popen([*cli_command(), "emulate", "--slcan-pty", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stderr is not None
    line = proc.stdout.readline()
    match = re.search(r"/dev/pts/\d+", line)
    if match is None:
        proc.kill()
        pytest.fail(f"no pty path in {line!r}: {proc.communicate()[1]}")
    return proc, match.group(0), proc.stderr.readline()


def _refused(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) != 0


@pytest.mark.slow
def test_emulate_serves_the_rig_it_runs_to_a_client(tmp_path):
    """A real ``sma-hil emulate --slcan-pty --live 127.0.0.1:0`` process, a real ``sma-hil run
    -i slcan`` heating the wire at 9 V against it, and a WebSocket client subscribed to the
    rig's channels throughout: each channel's schema, every message valid against it, the
    rig's encoder samples those the run logged, its exact truth heating up and matching the
    run's (from the EMU_TRUTH frames), its applied commands 9 V, its frames in both
    directions, its events twice; SIGINT then stops the rig and its server."""
    t_start = time.time_ns()
    emu, device, banner = _start_emulate("--live", "127.0.0.1:0")
    try:
        match = EMULATE_BANNER.match(banner.strip())
        assert match, banner
        host, port = match.group(1), int(match.group(2))
        assert host == "127.0.0.1"
        assert _listening(emu.pid) == [("127.0.0.1", port)]
        ready, flowing, watched = threading.Event(), threading.Event(), []
        watcher = threading.Thread(target=lambda: watched.append(
            asyncio.run(asyncio.wait_for(_watch(port, ready, flowing), 240))))
        watcher.start()
        assert ready.wait(HANG_S), "the client never subscribed"
        # the idle rig's RIG_STATUS frames reach /can/frames: the server has taken the
        # subscriptions once the first of them arrives
        assert flowing.wait(HANG_S), "no message reached the subscribed client"
        run = subprocess.run(
            [*cli_command(), "run", "-i", "slcan", "-c", device, "--lockstep", "--duration",
             "3", "-q", "--profile", "constant:volts=9", "--log", str(tmp_path / "run.mcap")],
            capture_output=True, text=True, timeout=180)
        assert run.returncode == 0, run.stdout + run.stderr
        emu.send_signal(signal.SIGINT)
        out, err = emu.communicate(timeout=60)
        watcher.join(60)
    finally:
        if emu.poll() is None:
            emu.kill()
            emu.communicate()
    t_end = time.time_ns()
    assert emu.returncode == 128 + signal.SIGINT and "Traceback" not in err, err
    assert "commands applied, watchdog trips 0" in err      # its statistics, at the end
    assert _refused(port)                                  # the server stopped with the rig
    ((channels, got),) = watched                           # the client saw the server go

    by_topic = {c["topic"]: c for c in channels}
    assert sorted(by_topic) == sorted(RIG_TOPICS)
    expected = {t: (TOPICS[t][0], schema_of(t)) for t in RIG_TOPICS if t in TOPICS}
    expected[APPLIED_TOPIC] = (APPLIED_SCHEMA_NAME, applied_schema())
    expected[LOG_TOPIC] = (LOG_SCHEMA_NAME, log_schema())
    received: dict[str, list[dict]] = {}
    for topic, channel in by_topic.items():
        assert channel["encoding"] == "json" and channel["schemaEncoding"] == "jsonschema"
        assert (channel["schemaName"], json.loads(channel["schema"])) == expected[topic]
        validator = jsonschema.Draft202012Validator(json.loads(channel["schema"]))
        messages = got.get(channel["id"], [])
        for t, _data in messages:                          # stamped by the wall clock
            assert t_start <= t <= t_end
        received[topic] = [json.loads(data) for _t, data in messages]
        for message in received[topic]:
            validator.validate(message)

    file = {topic: [m for _t, m in ms] for topic, ms in _file_messages(tmp_path /
                                                                        "run.mcap").items()}
    # the samples the rig encoded are those the run took, to the bit (lockstep, no faults)
    encoder = received["/rig/encoder"]
    taken = {m["seq"]: m for m in file["/rig/encoder"]}
    assert len(encoder) > 1000
    assert all(taken[m["seq"]] == m for m in encoder if m["seq"] in taken)
    assert len([m for m in encoder if m["seq"] in taken]) > 1000
    # the truth is the rig's exact state: the wire heats from 20 degC under 9 V, and the run's
    # truth (the EMU_TRUTH frames' rounded values) is the same state
    truth = received["/plant/truth"]
    assert len(truth) > 1000
    t0_C = config.Config().plant.temp0_C
    assert truth[0]["seq"] != 0 or truth[0]["temp_C"] == t0_C   # (a slow client loses the oldest)
    applied = received[APPLIED_TOPIC]
    volts_after = {m["seq"]: m["voltage_V"] for m in applied}   # the last applied for a sample
    temp = {m["seq"]: m["temp_C"] for m in truth}
    heated = [k for k in temp if k - 1 in temp and abs(volts_after.get(k - 1, 0.0) - 9.0) < 0.01]
    assert len(heated) > 1000 and all(temp[k] > temp[k - 1] for k in heated)
    assert max(temp.values()) > t0_C + 20
    logged = {m["seq"]: m for m in file["/plant/truth"]}
    for m in truth:
        if m["seq"] in logged:
            assert abs(m["temp_C"] - logged[m["seq"]]["temp_C"]) < 0.01
            assert abs(m["theta_rad"] - logged[m["seq"]]["theta_rad"]) < 1e-5
    # every command applied answered a sample the run commanded; 9 V, then the final 0 V
    commanded = {m["seq"] for m in file["/rig/command"]}
    assert len(applied) > 1000 and {m["seq"] for m in applied} <= commanded
    assert all(abs(m["voltage_V"] - 9.0) < 0.01 and m["enable"] for m in applied[1:-1])
    assert applied[-1] == {**applied[-1], "duty": 0.0, "enable": False, "voltage_V": 0.0}
    # the frames both ways, read from the host's side
    codec = protocol.load()
    frames = received["/can/frames"]
    rx = {f["id"] for f in frames if f["dir"] == "rx"}
    tx = {f["id"] for f in frames if f["dir"] == "tx"}
    assert {codec[n].frame_id for n in ("ENCODER", "EMU_TRUTH_A", "RIG_STATUS")} <= rx
    assert {codec[n].frame_id for n in ("PWM_CMD", "RIG_CONTROL")} == tx
    # the emulator's events, each with its Foxglove twin: what its rig's thread runs under,
    # then the firmware's
    kinds = [m["kind"] for m in received["/events"]]
    assert kinds[:2] == ["scheduling", "rig_start"] and "rig_stop" in kinds
    assert [m["name"] for m in received[LOG_TOPIC]] == kinds


@pytest.mark.slow
def test_emulate_live_listens_on_loopback_only_and_sigterm_stops_it():
    assert cli.build_parser().parse_args(["emulate", "--live"]).live_view == DEFAULT_ADDRESS
    assert cli.build_parser().parse_args(["emulate"]).live_view is None
    emu, _device, banner = _start_emulate("--live", ":0")
    try:
        match = EMULATE_BANNER.match(banner.strip())
        assert match and match.group(1) == "127.0.0.1", banner
        port = int(match.group(2))
        assert _listening(emu.pid) == [("127.0.0.1", port)]
        emu.send_signal(signal.SIGTERM)
        _out, err = emu.communicate(timeout=60)
    finally:
        if emu.poll() is None:
            emu.kill()
            emu.communicate()
    assert emu.returncode == 128 + signal.SIGTERM and "Traceback" not in err, err
    assert "0 samples" in err and _refused(port)


@pytest.mark.slow
def test_emulate_without_live_listens_nowhere():
    emu, _device, _line = _start_emulate()
    try:
        assert _listening(emu.pid) == []
    finally:
        emu.send_signal(signal.SIGINT)
        emu.communicate(timeout=60)
    assert emu.returncode == 128 + signal.SIGINT


@pytest.mark.parametrize("address, needle", [
    ("127.0.0.1:x", "the port is not a number"), ("127.0.0.1:70000", "0-65535"),
    ("::1", "[ADDR]:PORT"), ("busy", "cannot listen on 127.0.0.1:")])
def test_emulate_with_a_bad_or_busy_address_is_one_line_and_exit_2(address, needle):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        if address == "busy":
            address = f"127.0.0.1:{taken.getsockname()[1]}"
        proc = subprocess.run([*cli_command(), "emulate", "--slcan-pty",
                               "--live", address], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and needle in proc.stderr, proc.stderr
    assert proc.stdout == ""                      # no pty was opened
