"""The whole system on real kernel SocketCAN: `sma-hil emulate` and `sma-hil run` as two
processes over vcan0 (vcan1 for the test that takes its interface down), with a third socket on
the same interface watching the traffic, as SocketCAN allows.

These need vcan0 and vcan1 (tools/vcan/vcan-up.sh); on a kernel without CAN they skip here and
`.ci/run` runs them inside a VM (tools/vcan/vcan-vm), where the CPU may be emulated: real-time runs
go at 100 Hz, a rate such a CPU sustains.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import struct
import subprocess
import threading
import time
from contextlib import contextmanager

import can
import pytest
from mcap.reader import make_reader
from support.harness import (
    ChildProcess,
    cli_command,
    events_of,
    interrupt,
    patient_timeouts,
    wait_until,
)
from support.harness import run as embedded_run
from support.logs import read_topics

from sma_hil import config, rt
from sma_hil.rig import buses, protocol

pytestmark = [pytest.mark.vcan, pytest.mark.slow]

CODEC = protocol.load()
ENCODER, PWM_CMD = CODEC["ENCODER"].frame_id, CODEC["PWM_CMD"].frame_id
FOREIGN_ID = 0x123                      # no message of the DBC: another node's traffic


def set_link(name: str, *, up: bool) -> None:
    """`ip link set NAME up|down`, by the SIOCSIFFLAGS ioctl (needs CAP_NET_ADMIN)."""
    siocgifflags, siocsifflags, iff_up = 0x8913, 0x8914, 0x1
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        req = struct.pack("16sH14x", name.encode(), 0)
        flags = struct.unpack_from("16sH", fcntl.ioctl(sock, siocgifflags, req))[1]
        flags = flags | iff_up if up else flags & ~iff_up
        fcntl.ioctl(sock, siocsifflags, struct.pack("16sH14x", name.encode(), flags))


@pytest.fixture
def vm_timeouts(tmp_path) -> str:
    """The real-time runs' timeouts (the host's encoder timeout, the rig's watchdog), 0.5 s: a
    VM's emulated CPU runs Python about 20 times slower than the machine under it, and its
    vCPUs wait for the machine's CPUs, so frames arrive in bursts 30-140 ms apart (measured);
    the shipped 50 ms are tested on the virtual bus and the SLCAN pty. These tests are about
    the bus layer."""
    return patient_timeouts(tmp_path)


def _off_the_cycle_cpu() -> None:
    """In the emulator's child process: stay off the CPU the host's pinned cycle takes (on a
    bench the rig is another machine)."""
    cpu = rt.cycle_cpu()
    if cpu is not None:
        os.sched_setaffinity(0, os.sched_getaffinity(0) - {cpu})


@contextmanager
def emulate_on(channel: str, *args: str):
    """`sma-hil emulate -i socketcan -c CHANNEL ARGS` as its own process, once it is on the bus;
    SIGINT at the end, its stderr in ``proc.err_text``."""
    proc = ChildProcess([*cli_command(), "emulate", "-i", "socketcan", "-c", channel, *args],
                        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                        preexec_fn=_off_the_cycle_cpu)
    try:
        assert proc.stderr is not None
        line = proc.stderr.readline()
        assert f"on socketcan {channel}" in line, line
        yield proc
    finally:
        interrupt(proc, 30)


def host_run(channel: str, log, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([*cli_command(), "run", "-i", "socketcan", "-c", channel, "-q",
                           "--log", str(log), *args], capture_output=True, text=True,
                          timeout=timeout)


def frames_with_log_time(path) -> list[tuple[int, dict]]:
    """The log's /can/frames records with their MCAP log_time (ns)."""
    with open(path, "rb") as fh:
        return [(m.log_time, json.loads(m.data)) for _, c, m in
                make_reader(fh).iter_messages(topics=["/can/frames"])]


class Sniffer:
    """A third socket on the interface: every frame with its kernel receive timestamp."""

    def __init__(self, channel: str):
        self.bus = can.Bus(interface="socketcan", channel=channel)
        self.frames: list[can.Message] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._drain, daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is not None:
                self.frames.append(msg)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.bus.shutdown()

    def data_of(self, frame_id: int) -> list[str]:
        return [m.data.hex() for m in self.frames if m.arbitration_id == frame_id]


def test_the_host_socket_accepts_only_the_rigs_frames():
    """The kernel filter on the host's socket lists exactly the ids the rig and the emulator
    send (the DBC's senders); the emulator's, exactly the host's."""
    rig_ids = sorted(CODEC.sent_by("RIG", "RIG_EMULATOR"))
    assert ENCODER in rig_ids and PWM_CMD not in rig_ids
    bus = buses.open_selected(config.Bus(interface="socketcan", channel="vcan0"), rig_ids)
    try:
        raw = bus.socket.getsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, 8 * 64)
    finally:
        bus.shutdown()
    pairs = [struct.unpack_from("=II", raw, i) for i in range(0, len(raw), 8)]
    assert sorted(can_id & socket.CAN_SFF_MASK for can_id, _ in pairs) == rig_ids
    assert all(mask & socket.CAN_SFF_MASK == 0x7FF for _, mask in pairs)


def test_two_processes_over_vcan_give_the_embedded_estimates_to_the_bit(tmp_path):
    with emulate_on("vcan0", "--lockstep") as emu:
        res = host_run("vcan0", tmp_path / "vcan.mcap", "--lockstep", "--duration", "1.0")
    assert res.returncode == 0, res.stderr + emu.err_text
    outcome, embedded = embedded_run(tmp_path, name="embedded.mcap", lockstep=True,
                                     duration_s=1.0)
    assert outcome.exit_code == 0
    over_vcan = read_topics(tmp_path / "vcan.mcap")
    assert len(over_vcan["/ekf/state"]) == len(embedded["/ekf/state"]) >= 1000
    assert over_vcan["/ekf/state"] == embedded["/ekf/state"]
    assert over_vcan["/rig/command"] == embedded["/rig/command"]
    assert over_vcan["/rig/encoder"] == embedded["/rig/encoder"]


def test_real_time_over_vcan_seen_by_a_third_socket_with_kernel_timestamps(tmp_path,
                                                                           vm_timeouts):
    """100 Hz real time for 3 s: no trip; a third socket sees every ENCODER and PWM_CMD the
    log holds, in the same order, and no other; the log's receive times are the kernel's (the
    third socket's timestamps of the same frames); another node's frames never reach the host
    or the rig."""
    sniffer = Sniffer("vcan0")
    foreign_sent = 0
    try:
        with emulate_on("vcan0", "--rate", "100", "--config", vm_timeouts) as emu:
            proc = subprocess.Popen(
                [*cli_command(), "run", "-i", "socketcan", "-c", "vcan0", "-q", "--rate", "100",
                 "--config", vm_timeouts, "--duration", "3", "--log", str(tmp_path / "rt.mcap")],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            while proc.poll() is None:
                sniffer.bus.send(can.Message(arbitration_id=FOREIGN_ID, data=bytes(8),
                                             is_extended_id=False))
                foreign_sent += 1
                time.sleep(0.02)        # the subject: another node's traffic, at 50 Hz
            out, err = proc.communicate()
        topics = read_topics(tmp_path / "rt.mcap")
        frames = frames_with_log_time(tmp_path / "rt.mcap")
        logged = {fid: sum(f["dir"] == way and f["id"] == fid for _, f in frames)
                  for fid, way in ((ENCODER, "rx"), (PWM_CMD, "tx"))}
        # the sniffer has seen at least every frame the log holds (its socket's queue drained)
        wait_until(lambda: all(len(sniffer.data_of(fid)) >= n for fid, n in logged.items()),
                   "the third socket seeing the logged frames")
    finally:
        sniffer.close()
    assert proc.returncode == 0, (err + emu.err_text, [e for e in topics["/events"]
                                                       if e["level"] != "info"])
    assert len(topics["/rig/encoder"]) >= 280
    logged_rx = [(t, f["data_hex"]) for t, f in frames if f["dir"] == "rx" and f["id"] == ENCODER]
    logged_tx = [f["data_hex"] for _, f in frames if f["dir"] == "tx" and f["id"] == PWM_CMD]
    # the rig streams until the stop reaches it: the frames after the host's last find it gone
    # (many, when a loaded VM's host ran behind its socket's queue)
    seen_rx = sniffer.data_of(ENCODER)
    assert [d for _, d in logged_rx] == seen_rx[:len(logged_rx)]
    assert logged_tx == sniffer.data_of(PWM_CMD)
    kernel_s = {m.data.hex(): m.timestamp for m in sniffer.frames
                if m.arbitration_id == ENCODER}
    worst_us = max(abs(t * 1e-9 - kernel_s[d]) * 1e6 for t, d in logged_rx)
    assert worst_us < 2.0, f"rx log times differ from the kernel's by up to {worst_us:.1f} us"
    assert foreign_sent > 50
    assert all(f["id"] != FOREIGN_ID for _, f in frames)
    assert not events_of(topics, "frame_rejected")
    assert "rejected: none" in emu.err_text, emu.err_text
    latencies = [t["latency_us"] for t in topics["/loop/timing"]]
    assert min(latencies) > 0.0


def test_the_interface_going_down_mid_run_trips_with_exit_3_and_a_closed_log(tmp_path,
                                                                            vm_timeouts):
    log = tmp_path / "down.mcap"
    try:
        with emulate_on("vcan1", "--rate", "100", "--config", vm_timeouts):
            proc = subprocess.Popen(
                [*cli_command(), "run", "-i", "socketcan", "-c", "vcan1", "-q", "--rate", "100",
                 "--config", vm_timeouts, "--duration", "60", "--log", str(log)],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            watcher = can.Bus(interface="socketcan", channel="vcan1",
                              can_filters=[{"can_id": ENCODER, "can_mask": 0x7FF}])
            try:
                seen = 0

                def streamed() -> bool:         # a second of streaming
                    nonlocal seen
                    seen += watcher.recv(1.0) is not None
                    return seen >= 100

                wait_until(streamed, "the run streaming 100 samples", proc, poll_s=0)
            finally:
                watcher.shutdown()
            set_link("vcan1", up=False)
            try:
                out, err = proc.communicate(timeout=120)
            except subprocess.TimeoutExpired:
                proc.kill()
                raise
    finally:
        set_link("vcan1", up=True)
    assert proc.returncode == 3, err
    topics = read_topics(log)             # readable to the end, CRCs checked: closed
    trips = events_of(topics, "trip")
    assert len(trips) == 1 and trips[0]["message"].startswith("bus_error")
    assert events_of(topics, "stop")
    assert len(topics["/rig/encoder"]) >= 50
