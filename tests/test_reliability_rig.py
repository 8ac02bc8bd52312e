"""The emulated firmware's side of the fault matrix: what the rig does when the host misbehaves
or dies. Its watchdog and the rejection of corrupt, repeated and short commands are in
tests/test_emulator.py; these are the cases around them."""

from __future__ import annotations

import can
from rig_client import RigClient
from runs import CFG, rig_thread

from sma_hil import protocol

CODEC = protocol.load()
PERIOD_US = 1e6 / CFG.loop.rate_Hz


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
            next_counter = (client.cmd_counter + 1) & 0xF
            client.send_raw(cmd.frame_id, cmd.encode(
                {"duty": 1.0, "enable": 1, "answers_seq": (seq - 100) & 0xFFFF},
                counter=next_counter))
            client.command(seq + 1, 0.25, enable=False)       # the same counter, genuinely next
            assert client.cmd_counter == next_counter
            client.wait_status(1.0)
            client.wait_status(1.0)
            assert emulator.stats.rejected == {"command_stale_seq": 1}
            assert emulator.stats.commands_applied == 2
            assert emulator.last_answered == (seq + 1) & 0xFFFF
            assert emulator.duty == cmd.decode(cmd.encode(
                {"duty": 0.25, "enable": 0, "answers_seq": 0})).values["duty"]
            assert not emulator.enable
        finally:
            client.control("stop", lockstep=False)
            client.bus.shutdown()

