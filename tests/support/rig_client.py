"""A minimal host for tests: speaks the rig protocol through the codec, nothing more.

It plays the host's side frame by frame so tests can check the emulated firmware's behaviour
(watchdog, rejection, lockstep) without the real-time loop in between.
"""

from __future__ import annotations

import math
import time

import can

from sma_hil.rig import protocol


def accepted(got: protocol.Decoded | protocol.Rejected) -> protocol.Decoded:
    """``got``, a frame the codec decoded, asserted to have passed every check."""
    assert isinstance(got, protocol.Decoded), got
    return got


class RigClient:
    """Host side of the protocol on ``bus``."""

    def __init__(self, bus: can.BusABC, codec: protocol.Codec | None = None) -> None:
        self.bus = bus
        self.codec = codec or protocol.load()
        self.enc, self.cmd, self.ctl = (self.codec["ENCODER"], self.codec["PWM_CMD"],
                                        self.codec["RIG_CONTROL"])
        self.cmd_counter = 0
        self.ctl_counter: int | None = None
        self.status: list[dict] = []
        self.truth: list[dict] = []

    def send_raw(self, frame_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))

    def control(self, command: str, lockstep: bool) -> None:
        """Send RIG_CONTROL, continuing the rig's counter from its RIG_STATUS."""
        if self.ctl_counter is None:
            self.ctl_counter = int(self.wait_status(2.0)["control_counter"])
        self.ctl_counter = (self.ctl_counter + 1) % self.ctl.counter_range()
        mode = self.ctl.choice("mode", "lockstep" if lockstep else "real_time")
        data = self.ctl.encode({"command": self.ctl.choice("command", command), "mode": mode},
                               counter=self.ctl_counter)
        self.send_raw(self.ctl.frame_id, data)

    def command(self, seq: int, duty: float, enable: bool = True) -> bytes:
        self.cmd_counter = (self.cmd_counter + 1) % self.cmd.counter_range()
        answers = seq % (1 << self.cmd.bit_length("answers_seq"))
        data = self.cmd.encode({"duty": duty, "enable": int(enable), "answers_seq": answers},
                               counter=self.cmd_counter)
        self.send_raw(self.cmd.frame_id, data)
        return data

    def recv(self, timeout: float) -> protocol.Decoded | None:
        """The next valid frame of any kind (status and truth are also collected)."""
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            msg = self.bus.recv(timeout=remaining)
            if msg is None:
                return None
            decoded = self.codec.decode(msg.arbitration_id, bytes(msg.data))
            if isinstance(decoded, protocol.Rejected):
                continue
            if decoded.message == "RIG_STATUS":
                self.status.append(decoded.values)
            elif decoded.message in ("EMU_TRUTH_A", "EMU_TRUTH_B"):
                self.truth.append({"message": decoded.message, **decoded.values})
            return decoded

    def freshest_encoder(self) -> dict:
        """The newest ENCODER frame: every frame already queued is read (a client that fell
        behind the rig catches up), then the next one is waited for if none was queued."""
        newest = None
        while (msg := self.bus.recv(timeout=0)) is not None:
            decoded = self.codec.decode(msg.arbitration_id, bytes(msg.data))
            if isinstance(decoded, protocol.Decoded) and decoded.message == "ENCODER":
                newest = decoded.values
        return newest if newest is not None else self.next_encoder()

    def wait_status(self, timeout: float) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            d = self.recv(deadline - time.monotonic())
            if d is not None and d.message == "RIG_STATUS":
                return d.values
        raise TimeoutError("no RIG_STATUS")

    def next_encoder(self, timeout: float = 2.0) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            d = self.recv(deadline - time.monotonic())
            if d is not None and d.message == "ENCODER":
                return d.values
        raise TimeoutError("no ENCODER frame")


def lockstep_exchange(client: RigClient, duties: list[float], period_us: float) -> list[dict]:
    """Start a lockstep stream and answer each sample k with ``duties[k]``; the ENCODER values."""
    client.control("start", lockstep=True)
    frames = []
    for k, duty in enumerate(duties):
        values = client.next_encoder()
        assert round(values["rig_time_us"] / period_us) == k
        frames.append(values)
        client.command(k, duty)
    frames.append(client.next_encoder())
    client.control("stop", lockstep=True)
    return frames


def counts_to_rad(counts: int, counts_per_rev: int) -> float:
    return counts * 2 * math.pi / counts_per_rev
