"""The host's side of the rig's protocol (firmware_proto/PROTOCOL.md): one session with a rig.

What a frame may be taken as (checksum and counter are the codec's; here the rolling counter's
verdict, the sample index from the rig's clock, the start window), the rig's status and faults,
the counters of what the host sends (PWM_CMD, RIG_CONTROL), the rate agreement before a run,
and the safe stop that ends every run at 0 V. Rejections are counted and logged, never acted
on. No waiting here: the loop receives and hands frames over.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import can

from ..config import Config
from ..errors import InputError
from ..plant import model
from ..rig import protocol
from ..rig.buses import Frame
from .sink import SignalSink
from .stats import CycleStats

#: After RIG_CONTROL start, the first ENCODER taken must be from the new sequence's first
#: 100 ms (PROTOCOL.md: frames of an earlier stream may still be in flight).
START_WINDOW_S = 0.1
#: Rig faults reported this soon after the first command may predate it (RIG_STATUS is 10 Hz);
#: counted in rig time, so a lockstep run trips on the same sample whatever the machine's speed.
FAULT_GRACE_S = 0.25


class HostLink:
    """The session's state: the rolling counters both ways, the rig's clock unwrapped, the
    latest sample taken (:attr:`last_seq`, -1 before any), the duty last commanded and the
    faults the rig reports. ``log_time_ns(seq)`` is the run's log clock."""

    def __init__(self, cfg: Config, bus: can.BusABC, codec: protocol.Codec,
                 recorder: SignalSink, stats: CycleStats, log_time_ns: Callable[[int], int],
                 lockstep: bool) -> None:
        self.cfg, self.bus, self.codec, self.rec, self.stats = cfg, bus, codec, recorder, stats
        self.log_time_ns = log_time_ns
        self.lockstep = lockstep
        self.p = model.Params.from_config(cfg)
        self.dt_s = 1.0 / cfg.loop.rate_Hz
        self._period_us = self.dt_s * 1e6
        c = codec
        self.encoder, self.command, self.control, self.status = (
            c["ENCODER"], c["PWM_CMD"], c["RIG_CONTROL"], c["RIG_STATUS"])
        self._enc_counter = self.encoder.counter_tracker()
        self._status_counter = self.status.counter_tracker()
        self._cmd_range, self._control_range = self.command.counter_range(), \
            self.control.counter_range()
        self._rig_clock = protocol.Unwrapper(self.encoder.bit_length("rig_time_us"))
        self._tx_counter = 0
        self._control_tx = 0
        self.last_seq = -1
        self.duty = 0.0
        self._first_cmd_seq = -1
        self._rig_faults = ""
        self._stopping = False

    def event(self, level: str, kind: str, message: str, seq: int | None = None) -> None:
        """An event at sample ``seq``'s log time (default: the latest sample's)."""
        self.rec.event(self.log_time_ns(self.last_seq if seq is None else seq), level, kind,
                       message)

    def reject(self, why: str, frame_id: int, data: bytes) -> None:
        """Count and log a frame the protocol does not let the host act on."""
        r = self.stats.rejected
        r[why] = r.get(why, 0) + 1
        self.event("warning", "frame_rejected", f"{why}: id 0x{frame_id:03X} {data.hex()}")

    # ---- what the host takes ----------------------------------------------------------------
    def take(self, values: dict, counter: int, data: bytes) -> tuple[int, int, int] | None:
        """The sample index, the unwrapped rig time (us) and the sample taken before it, of an
        ENCODER frame the protocol lets the host take (it becomes :attr:`last_seq`), or None
        for one it rejects (PROTOCOL.md's reception rules)."""
        last = self.last_seq
        if last < 0 and values["rig_time_us"] > START_WINDOW_S * 1e6:
            self.reject("before_start", self.encoder.frame_id, data)
            return None
        tracker = self._enc_counter
        reference = tracker.last, tracker.lost
        verdict = tracker.classify(counter)
        if verdict not in protocol.COUNTER_ACCEPTED:
            self.reject(f"counter_{verdict}", self.encoder.frame_id, data)
            return None
        rig_us = self._rig_clock.unwrap(values["rig_time_us"])
        seq = protocol.sample_index(rig_us, self._period_us)
        if seq <= last:
            # a rejected frame leaves the counter reference where it was (PROTOCOL.md)
            tracker.last, tracker.lost = reference
            self.reject("stale_seq", self.encoder.frame_id, data)
            return None
        self.last_seq = seq
        return seq, rig_us, last

    def on_status(self, values: dict, counter: int, data: bytes) -> None:
        """A RIG_STATUS frame: the faults the rig reports, logged as they change."""
        if self._status_counter.classify(counter) not in protocol.COUNTER_ACCEPTED:
            self.reject("status_counter", self.status.frame_id, data)
            return
        flags = [name for name in ("fault_watchdog", "fault_overcurrent", "fault_supply_low")
                 if values[name]]
        text = ", ".join(flags)
        if text != self._rig_faults:
            self._rig_faults = text
            if text:
                state = self.status.label("state", values["state"])
                self.event("warning", "rig_fault", f"rig reports {text}; state {state}")
            else:
                self.event("info", "rig_fault_clear", "rig reports no fault")

    def rig_fault(self, seq: int) -> str | None:
        """What the rig reports when the fault flag it set on sample ``seq`` counts: after the
        grace that lets a fault from before the run's first command clear; else None."""
        if self._first_cmd_seq >= 0 and \
                (seq - self._first_cmd_seq) * self.dt_s > FAULT_GRACE_S:
            return f"the rig reports a fault {self._rig_faults}".strip()
        return None

    # ---- meeting the rig ----------------------------------------------------------------------
    def meet(self, msg: can.Message) -> bool:
        """A frame received before the run: True once it is a RIG_STATUS that continues the
        rig's RIG_CONTROL counter sequence, its rate agreed. Raises InputError when the rig
        samples at another rate than this run."""
        if msg.arbitration_id != self.status.frame_id:
            return False
        decoded = self.status.decode(bytes(msg.data))
        if not isinstance(decoded, protocol.Decoded) or decoded.counter is None:
            return False
        self._control_tx = int(decoded.values["control_counter"])
        self._status_counter.classify(decoded.counter)
        self._agree_rate(int(decoded.values["sample_period_us"]))
        return True

    def _agree_rate(self, rig_period_us: int) -> None:
        """Refuse to start (InputError) when the rig samples at another rate than this run: its
        frames would all be misplaced in time. 0 is a rig that does not tell (a warning)."""
        ours = protocol.period_us(self.cfg.loop.rate_Hz)
        if rig_period_us == ours:
            return
        if rig_period_us == 0:
            self.event("warning", "rig_rate_unknown", "the rig does not report its sample "
                       f"period: assuming {ours} us ({self.cfg.loop.rate_Hz:g} Hz)", 0)
            return
        text = (f"rig: it samples every {rig_period_us} us ({1e6 / rig_period_us:g} Hz) "
                f"but this run is at {self.cfg.loop.rate_Hz:g} Hz ({ours} us): give the rig's "
                "rate with --rate (or loop.rate_Hz)")
        self.event("error", "rate_mismatch", text, 0)
        raise InputError(text)

    # ---- what the host sends ------------------------------------------------------------------
    def _send(self, codec: protocol.MessageCodec, data: bytes, seq: int) -> None:
        self.bus.send(Frame.standard(codec.frame_id, data))
        self.stats.frames_tx += 1
        self.rec.frame(self.log_time_ns(seq), codec.frame_id, data, "tx")

    def send_control(self, command: str) -> None:
        """Send RIG_CONTROL ``command`` (start, stop, clear_faults) in this run's mode."""
        self._control_tx = (self._control_tx + 1) % self._control_range
        ctl = self.control
        mode = ctl.choice("mode", "lockstep" if self.lockstep else "real_time")
        data = ctl.encode({"command": ctl.choice("command", command), "mode": mode},
                          counter=self._control_tx)
        self._send(ctl, data, max(self.last_seq, 0))

    def command_frame(self, seq: int, volts: float, enabled: bool) -> bytes:
        """The PWM_CMD payload answering ``seq`` at ``volts`` (already clamped), disabled unless
        ``enabled`` and not stopping; its duty is kept for the log (:attr:`duty`)."""
        duty = model.volts_to_duty(self.p, volts)
        enable = 1 if enabled and not self._stopping else 0
        self._tx_counter = (self._tx_counter + 1) % self._cmd_range
        self.duty = duty
        if self._first_cmd_seq < 0:
            self._first_cmd_seq = seq
        return self.command.encode({"duty": duty, "enable": enable, "answers_seq": seq},
                                   counter=self._tx_counter)

    def send_command(self, seq: int, volts: float) -> None:
        """Send and log PWM_CMD answering ``seq`` at ``volts`` (off the cycle: the final 0 V)."""
        data = self.command_frame(seq, volts, True)
        self._send(self.command, data, seq)
        self.rec.command(self.log_time_ns(seq), seq, self.duty, volts)

    def safe_stop(self, pump: Callable[[], float] | None = None) -> str:
        """Leave the rig at 0 V: a disabled 0 V command, then RIG_CONTROL stop (three tries;
        ``pump`` serves an embedded rig after the send); returns the outcome, in words."""
        self._stopping = True
        outcome = "0 V could not be sent"
        for attempt in range(3):
            try:
                self.send_command(max(self.last_seq, 0), 0.0)
                self.send_control("stop")
                if pump is not None:
                    pump()
                outcome = "0 V sent"
                break
            except can.CanError as exc:
                if attempt == 2:
                    self.event("error", "safe_stop_failed", f"could not send 0 V: {exc}")
                time.sleep(0.01)
        return outcome
