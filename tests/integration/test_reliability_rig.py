"""The emulated firmware's side of the fault matrix: what the rig does when the host misbehaves
or dies. Its watchdog and the rejection of corrupt, repeated and short commands are in
tests/test_emulator.py; these are the cases around them."""

from __future__ import annotations

import can
import pytest
from support.harness import CFG, rig_thread
from support.rig_client import RigClient

from sma_hil.rig import faults, protocol
from sma_hil.rig.buses import virtual_channel
from sma_hil.rig.emulator import Emulator

CODEC = protocol.load()
PERIOD_US = 1e6 / CFG.loop.rate_Hz


#: The range of PWM_CMD's answers_seq, from the DBC.
SEQ_RANGE = 1 << CODEC["PWM_CMD"].bit_length("answers_seq")


def _seq(values: dict) -> int:
    return round(values["rig_time_us"] / PERIOD_US)


def test_a_stale_command_leaves_the_counter_reference_where_it_was():
    """A PWM_CMD whose counter is in order but whose answers_seq is older than the last applied
    one is rejected (check 5) and must not move the counter reference (PROTOCOL.md): the next
    genuine command, carrying that same counter, is applied."""
    with rig_thread(codec=CODEC) as (emulator, channel):
        client = RigClient(can.Bus(interface="virtual", channel=channel), CODEC)
        try:
            client.control("start", lockstep=False)
            seq = _seq(client.next_encoder())
            client.command(seq, 0.0, enable=False)
            cmd = CODEC["PWM_CMD"]
            next_counter = (client.cmd_counter + 1) % cmd.counter_range()
            client.send_raw(cmd.frame_id, cmd.encode(
                {"duty": 1.0, "enable": 1, "answers_seq": (seq - 100) % SEQ_RANGE},
                counter=next_counter))
            client.command(seq + 1, 0.25, enable=False)       # the same counter, genuinely next
            assert client.cmd_counter == next_counter
            client.wait_status(1.0)
            client.wait_status(1.0)
            assert emulator.stats.rejected == {"command_stale_seq": 1}
            assert emulator.stats.commands_applied == 2
            assert emulator.last_answered == (seq + 1) % SEQ_RANGE
            assert emulator.duty == cmd.decode(cmd.encode(
                {"duty": 0.25, "enable": 0, "answers_seq": 0})).values["duty"]
            assert not emulator.enable
        finally:
            client.control("stop", lockstep=False)
            client.bus.shutdown()


def test_lockstep_waits_for_the_answer_to_a_frame_sent_after_a_delayed_one():
    """PROTOCOL.md: in lockstep the rig advances past sample k only on the command answering k,
    unless its own fault injection kept k's frame off the bus. A delayed frame of an earlier
    sample sent just before k's does not make k unanswerable."""
    spec = faults.parse("delay=0.2,delay_periods=2,seed=21")
    with rig_thread(codec=CODEC, lockstep=True, faults=spec) as (emulator, channel):
        client = RigClient(can.Bus(interface="virtual", channel=channel), CODEC)
        try:
            client.control("start", lockstep=True)
            newest, previous_late, checked = -1, False, 0
            while newest < 300:
                seq = _seq(client.next_encoder())
                if seq <= newest:                      # a delayed frame: never answered
                    previous_late = True
                    continue
                newest = seq
                if previous_late:                      # k's frame came right after a late one
                    early = []
                    while (d := client.recv(0.03)) is not None:
                        if d.message == "ENCODER":
                            early.append(_seq(d.values))
                    assert early == [], f"sample {seq} not awaited: the rig sent {early}"
                    checked += 1
                previous_late = False
                client.command(seq, 0.0)
            assert checked >= 10
        finally:
            client.control("stop", lockstep=True)
            client.bus.shutdown()


@pytest.mark.parametrize("window", ["stuck_at_s=5.985,stuck_for_s=0.1",
                                    "sag_at_s=5.985,sag_for_s=0.1,sag_V=10"])
def test_a_fault_window_is_counted_once(window):
    """A stuck or sag window is one injected fault, also where k * dt - dt rounds below the
    window's start while (k - 1) * dt does not (5.985 s at 1 kHz)."""
    rig = Emulator(CFG, can.Bus(interface="virtual", channel=virtual_channel()), codec=CODEC,
                   faults=faults.parse(window))
    try:
        for _ in range(6200):
            rig.firmware.sample()
            rig.firmware.advance()
    finally:
        rig.bus.shutdown()
    kind = window.split("_", 1)[0]
    assert rig.faults.counts[kind] == 1
