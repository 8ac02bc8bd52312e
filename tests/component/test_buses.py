"""The embedded rig's in-process link (:class:`sma_hil.rig.buses.PairBus`): a python-can bus
that delivers what one end sends to the other, in order, blocks and wakes as a bus does, and
shuts down cleanly; and an embedded run on it logs exactly what the same run logs over
python-can's own virtual bus."""

from __future__ import annotations

import io
import threading
import time

import can
import pytest
from support.harness import CFG
from support.logs import read_topics

from sma_hil.rig import buses
from sma_hil.runtime import session


def _frame(i: int) -> can.Message:
    return can.Message(arbitration_id=0x100 + i, data=bytes([i, 255 - i]), is_extended_id=False)


def test_each_end_receives_what_the_other_sent_in_order_and_nothing_of_its_own():
    host, rig = buses.pair()
    try:
        before = time.time()
        for i in range(5):
            host.send(_frame(i))
        rig.send(_frame(9))
        got = [rig.recv(timeout=0) for _ in range(5)]
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == \
            [(0x100 + i, bytes([i, 255 - i])) for i in range(5)]
        assert all(before <= m.timestamp <= time.time() for m in got)
        assert rig.recv(timeout=0) is None               # its own frame never comes back
        assert host.recv(timeout=0).arbitration_id == 0x109
        assert host.recv(timeout=0) is None
    finally:
        host.shutdown()
        rig.shutdown()


def test_recv_waits_for_its_timeout_and_a_send_from_another_thread_wakes_it():
    host, rig = buses.pair()
    try:
        t0 = time.perf_counter()
        assert rig.recv(timeout=0.05) is None
        assert time.perf_counter() - t0 >= 0.05
        # the subject: a send while the receive blocks (any delay would do; 50 ms is not waited
        # for: the receive returns on the frame)
        sender = threading.Timer(0.05, host.send, args=(_frame(1),))
        t0 = time.perf_counter()
        sender.start()
        msg = rig.recv(timeout=5.0)
        took = time.perf_counter() - t0
        sender.join()
        assert msg is not None and msg.arbitration_id == 0x101
        assert 0.04 <= took < 2.0, took                  # woken by the send, not the timeout
    finally:
        host.shutdown()
        rig.shutdown()


def test_shutting_an_end_down_ends_its_blocked_recv_and_drops_frames_sent_to_it():
    host, rig = buses.pair()
    closer = threading.Timer(0.05, rig.shutdown)      # the subject: a shutdown while it blocks
    t0 = time.perf_counter()
    closer.start()
    with pytest.raises(can.CanOperationError):
        rig.recv(timeout=5.0)
    closer.join()
    assert time.perf_counter() - t0 < 2.0
    host.send(_frame(2))                                 # nobody on the other end: dropped
    with pytest.raises(can.CanOperationError):
        rig.send(_frame(3))                              # a shut end cannot send
    host.shutdown()


def test_filters_apply_as_on_any_python_can_bus():
    host, rig = buses.pair()
    try:
        buses.accept_only(rig, [0x101])
        for i in range(3):
            host.send(_frame(i))
        assert rig.recv(timeout=0).arbitration_id == 0x101
        assert rig.recv(timeout=0) is None
    finally:
        host.shutdown()
        rig.shutdown()


@pytest.mark.parametrize("options", [
    {},
    {"controller": "pid", "reference": "step:theta=0.2", "faults": "drop=0.05,corrupt=0.03,seed=3"},
])
def test_an_embedded_run_logs_exactly_what_it_logs_over_python_cans_virtual_bus(tmp_path,
                                                                              options):
    """The same lockstep run on the embedded link and on two ends of python-can's virtual
    bus: every message of the log contract's topics equal (lockstep log times are the
    samples'), but for the bus's name and the measured latencies."""
    logs = []
    for name in ("pair", "virtual"):
        opts = session.RunOptions(log=str(tmp_path / f"{name}.mcap"), lockstep=True,
                                  duration_s=1.0, **options)
        given = {}
        if name == "virtual":
            channel = buses.virtual_channel()
            given = {"host_bus": can.Bus(interface="virtual", channel=channel),
                     "rig_bus": can.Bus(interface="virtual", channel=channel)}
        with session.Run(CFG, opts, out=io.StringIO(), **given) as run:
            if name == "pair":
                assert isinstance(run.loop.bus, buses.PairBus)
            outcome = run.execute()
        assert outcome.exit_code == 0, outcome.reason
        logs.append(read_topics(outcome.log_path))
    pair, virtual = logs
    assert pair["/rig/encoder"][-1]["seq"] >= 990        # ran its second, faults and all
    assert pair.keys() == virtual.keys()
    for topic in ("/rig/encoder", "/rig/command", "/ekf/state", "/plant/truth", "/can/frames",
                  "/loop/timing", "/events"):
        if topic == "/events":              # the start event names the bus, which differs
            for log in logs:
                start = next(e for e in log[topic] if e["kind"] == "config")
                assert "; bus embedded emulated rig on " in start["message"]
                start["message"] = start["message"].split("; bus ")[0]
                log[topic].sort(key=repr)   # the end-of-run summaries are stamped with
                                            # the wall clock, so they fall elsewhere
        if topic == "/loop/timing":         # latencies are measured: only cycles compare
            for log in logs:
                log[topic] = [m["cycle"] for m in log[topic]]
        assert pair[topic] == virtual[topic], topic


@pytest.mark.parametrize("data", [b"", b"\x01", bytes(range(8))])
def test_a_standard_frame_is_what_can_message_makes(data):
    """Frame.standard sets every slot of can.Message as its own constructor does for a
    standard-id data frame (python-can's defaults, the data as a bytearray, its dlc)."""
    fast = buses.Frame.standard(0x123, data)
    made = can.Message(arbitration_id=0x123, data=data, is_extended_id=False)
    slots = [s for s in can.Message.__slots__ if s != "__weakref__"]
    assert {s: getattr(fast, s) for s in slots} == {s: getattr(made, s) for s in slots}
    assert type(fast.data) is bytearray and fast.equals(made)
