"""The emulated rig's firmware: its state machine and the plant it drives, pure of time.

As firmware_proto/PROTOCOL.md says: it checks every received frame (crc, rolling counter,
answers_seq), rejecting and counting what fails; applies each valid PWM_CMD (duty to V_eff on
the plant); starts and stops the sample stream on RIG_CONTROL (a start also resets the plant to
its initial state, so runs are reproducible); trips its watchdog; sets and clears the supply-low
fault with its hysteresis; samples the encoder (quantised counts, the sample's rig time, rolling
counter, crc) with the signal faults injected; and integrates the plant one sample at a time.

It owns no clock and no schedule. The caller says when each frame arrived and when the watchdog
is looked at (``now_s``: seconds on any one clock), and when sample k is taken (:meth:`sample`)
and the plant advanced to k+1 (:meth:`advance`): :mod:`.schedules` decides that, in lockstep or
in real time. Frames go out through ``send(frame_id, payload)``.

:class:`ObservedFirmware` is the same firmware telling a :class:`RigObserver` what it does
(samples, applied commands, every frame in and out): a live view of the rig. The plain
:class:`Firmware` has no observer to ask about, so an unobserved rig pays nothing for it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from ..config import Config
from ..kernel.stepper import TrueState, make_plant
from ..plant import model
from . import protocol
from .faults import FrameFaults

#: The level, kind and message of a firmware event.
EventSink = Callable[[str, str, str], None]
#: Puts one frame (its id and payload) on the bus.
Send = Callable[[int, bytes], None]
#: Takes the truth at sample k off the bus: (k, the plant's state at the sample tick).
TruthSink = Callable[[int, TrueState], None]



class RigObserver(Protocol):
    """Hears what the rig does, in the rig's own thread: each call must return at once (the
    rig's schedule waits for it)."""

    def sampled(self, k: int, counts: int, rig_time_us: int, truth: TrueState) -> None:
        """Sample ``k`` was taken: the ENCODER values it encoded (``counts`` with the signal
        faults in them, ``rig_time_us`` the rig's time in us; whether the frame fault
        injection then sent, dropped or garbled the frame, :meth:`frame` says) and the
        plant's true state at the sample's tick (SI, temperature in degC)."""

    def applied(self, k: int, duty: float, enable: bool, volts_V: float) -> None:
        """A valid PWM_CMD answering sample ``k`` was applied: its ``duty`` in [0, 1] and
        ``enable``, and the effective voltage (V) the PWM stage delivers from now on (0 unless
        RUNNING and enabled; a sagging supply's)."""

    def frame(self, sent: bool, frame_id: int, data: bytes) -> None:
        """A frame the rig put on the bus (``sent``) or received (before any check)."""


#: The firmware's supply-low fault (V): set below SUPPLY_LOW_V, cleared above SUPPLY_OK_V.
SUPPLY_LOW_V, SUPPLY_OK_V = 9.0, 9.5


@dataclass
class EmulatorStats:
    """What the emulated rig did, for its summary (counts of samples and frames)."""

    samples: int = 0
    encoder_sent: int = 0
    commands_applied: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    watchdog_trips: int = 0
    faults: dict[str, int] = field(default_factory=dict)


class Firmware:
    """The rig's firmware and plant at sample :attr:`k`.

    ``force_lockstep`` runs every stream in lockstep whatever a start's mode says;
    ``on_start`` is called on each accepted RIG_CONTROL start, after the stream is reset.
    """

    def __init__(self, cfg: Config, codec: protocol.Codec, faults: FrameFaults, send: Send, *,
                 force_lockstep: bool = False, on_event: EventSink | None = None,
                 on_start: Callable[[], None] | None = None) -> None:
        self.cfg = cfg
        self.codec = codec
        self.faults = faults
        self.on_event = on_event
        self.on_start = on_start
        self.force_lockstep = force_lockstep
        self.stats = EmulatorStats()
        self.p = model.Params.from_config(cfg)
        self.dt_s = 1.0 / cfg.loop.rate_Hz
        self.rad_per_count = 2 * math.pi / cfg.encoder.counts_per_rev
        self._send = send
        self._reported_period_us = protocol.period_us(cfg.loop.rate_Hz)
        self._enc, self._cmd, self._status = codec["ENCODER"], codec["PWM_CMD"], codec["RIG_STATUS"]
        self._truth_a, self._truth_b, self._control = (codec["EMU_TRUTH_A"], codec["EMU_TRUTH_B"],
                                                       codec["RIG_CONTROL"])
        self.STATE = {n: self._status.choice("state", n)
                      for n in ("boot", "idle", "running", "fault")}
        self._boot, self._idle, self._running, self._fault = self.STATE.values()
        self._start, self._stop, self._clear_faults = (
            self._control.choice("command", n) for n in ("start", "stop", "clear_faults"))
        self._mode_lockstep = self._control.choice("mode", "lockstep")
        self._seq_bits = self._cmd.bit_length("answers_seq")
        self._seq_modulus = 1 << self._seq_bits
        self._seq8_modulus = 1 << self._truth_a.bit_length("seq8")
        self._enc_range, self._status_range = (self._enc.counter_range(),
                                               self._status.counter_range())
        self._enc_counter = self._status_counter = 0
        self._cmd_counter = self._cmd.counter_tracker()
        self._control_counter = self._control.counter_tracker()
        self._status_every = max(1, round(cfg.loop.rate_Hz / cfg.emulator.status_rate_Hz))
        # the values encoded each sample, refilled in place (no dict per frame)
        self._enc_values: dict[str, float | int] = dict.fromkeys(
            ("counts", "rig_time_us", "pwm_active", "fault", "lockstep"), 0)
        self._truth_a_values: dict[str, float | int] = dict.fromkeys(
            ("seq8", "theta_rad", "omega_rad_s"), 0)
        self._truth_b_values: dict[str, float | int] = dict.fromkeys(
            ("seq8", "sigma_MPa", "temp_C", "xi"), 0)
        self.state = self._boot
        self.fault_overcurrent = False
        self.fault_supply_low = False
        self.streaming = False
        self.lockstep = force_lockstep
        self.stopped_dead = False
        #: Set to take each sample's truth off the bus (else the EMU_TRUTH_A/B frames carry it).
        self.truth_sink: TruthSink | None = None
        self._reset_stream(-math.inf)

    def _reset_stream(self, now_s: float) -> None:
        """Sample 0 of a new stream at ``now_s`` (s): the plant at rest, no command."""
        self._plant = make_plant(self.p)
        self.truth = self._plant.values()
        self.k = 0
        self.duty = 0.0
        self.enable = False
        self.fault_watchdog = False
        #: answers_seq of the last applied PWM_CMD (None before any in this stream).
        self.last_answered: int | None = None
        #: The newest sample a valid PWM_CMD answered while streaming (-1 before any).
        self.answered_k = -1
        #: When (s, the caller's clock) the last valid PWM_CMD or start arrived.
        self.last_command_s = now_s
        #: answers_seq of the last PWM_CMD the fault injection dropped (None before any in
        #: this stream): the emulator knows what its own injection kept from the firmware.
        self.dropped_answer: int | None = None
        self.last_counts = round(self.truth.theta_rad / self.rad_per_count)

    def _event(self, level: str, kind: str, message: str) -> None:
        if self.on_event is not None:
            self.on_event(level, kind, message)

    def _reject(self, why: str) -> None:
        self.stats.rejected[why] = self.stats.rejected.get(why, 0) + 1

    @property
    def watchdog_s(self) -> float:
        """The watchdog time (s) in the current mode: in lockstep it guards liveness only and
        takes the longer of the configured time and ``protocol.LOCKSTEP_TIMEOUT_S``."""
        if self.lockstep:
            return max(self.cfg.emulator.watchdog_s, protocol.LOCKSTEP_TIMEOUT_S)
        return self.cfg.emulator.watchdog_s

    @property
    def volts(self) -> float:
        """Effective voltage (V) the PWM stage delivers now."""
        if self.state != self._running or not self.enable:
            return 0.0
        supply = self.faults.supply_V(self.k * self.dt_s, self.p.V_supply_V)
        return supply * math.sqrt(min(max(self.duty, 0.0), 1.0))

    def _update_state(self) -> None:
        supply = self.faults.supply_V(self.k * self.dt_s, self.p.V_supply_V)
        low = supply < SUPPLY_LOW_V or (self.fault_supply_low and supply <= SUPPLY_OK_V)
        if low != self.fault_supply_low:
            self.fault_supply_low = low
            self._event("warning" if low else "info", "rig_supply_low" if low else "rig_supply_ok",
                        f"supply {supply:.2f} V at sample {self.k}")
        if self.fault_watchdog or self.fault_overcurrent or self.fault_supply_low:
            self.state = self._fault
        elif self.enable:
            self.state = self._running
        else:
            self.state = self._idle

    def check_watchdog(self, now_s: float) -> None:
        """In RUNNING, with no valid PWM_CMD for :attr:`watchdog_s` before ``now_s`` (s): 0 V,
        ``fault_watchdog`` set, FAULT."""
        if now_s - self.last_command_s > self.watchdog_s:
            self.trip_watchdog(f"no valid PWM_CMD for {self.watchdog_s * 1e3:.0f} ms")

    def trip_watchdog(self, why: str) -> None:
        """The watchdog passes (``why``, however the caller measured it): in RUNNING, 0 V,
        ``fault_watchdog`` set, FAULT; in any other state nothing."""
        if self.state == self._running:
            self.fault_watchdog = True
            self.stats.watchdog_trips += 1
            self._event("warning", "rig_watchdog", f"{why}: 0 V")
            self._update_state()

    def answer_lost(self, k: int) -> bool:
        """True when the fault injection dropped a PWM_CMD answering sample ``k``."""
        return self.dropped_answer == k % self._seq_modulus

    def finish_boot(self) -> None:
        """Initialisation done: BOOT becomes IDLE (no change in any other state)."""
        if self.state == self._boot:
            self.state = self._idle

    # ---- receiving --------------------------------------------------------------------------
    def receive(self, frame_id: int, data: bytes, now_s: float,
                is_extended_id: bool = False) -> None:
        """Check one frame that arrived at ``now_s`` (s) and act on it if valid (an extended
        id is never one of the protocol's: PROTOCOL.md's unknown_id)."""
        if self.stopped_dead:
            return
        decoded = self.codec.decode(frame_id, data, is_extended_id)
        if isinstance(decoded, protocol.Rejected):
            self._reject(decoded.check)
            return
        counter = decoded.counter
        if decoded.message == self._cmd.name:
            assert counter is not None      # PWM_CMD has a counter (the DBC)
            self._on_command(decoded.values, counter, now_s)
        elif decoded.message == self._control.name:
            assert counter is not None      # RIG_CONTROL has a counter (the DBC)
            if self._control_counter.classify(counter) not in protocol.COUNTER_ACCEPTED:
                self._reject("control_counter")
                return
            self._on_control(decoded.values, now_s)

    def _on_command(self, values: dict[str, float | int], counter: int, now_s: float) -> None:
        if self.faults.drop_command():
            self.dropped_answer = int(values["answers_seq"])
            return
        tracker = self._cmd_counter
        reference = tracker.last, tracker.lost
        verdict = tracker.classify(counter)
        if verdict not in protocol.COUNTER_ACCEPTED:
            self._reject(f"command_{verdict}")
            return
        answers = int(values["answers_seq"])
        if protocol.seq_is_stale(answers, self.last_answered, self._seq_bits):
            # a rejected frame leaves the counter reference where it was (PROTOCOL.md)
            tracker.last, tracker.lost = reference
            self._reject("command_stale_seq")
            return
        self.last_answered = answers
        self.duty = float(values["duty"])
        self.enable = bool(values["enable"])
        self.last_command_s = now_s
        self.stats.commands_applied += 1
        if self.fault_watchdog:
            self.fault_watchdog = False
            self._event("info", "rig_watchdog_clear", "valid PWM_CMD: watchdog fault cleared")
        self._update_state()
        if self.streaming and answers == self.k % self._seq_modulus:
            self.answered_k = self.k

    def _on_control(self, values: dict[str, float | int], now_s: float) -> None:
        command = int(values["command"])
        if command == self._start:
            self._reset_stream(now_s)
            self._cmd_counter.reset()
            self.lockstep = self.force_lockstep or int(values["mode"]) == self._mode_lockstep
            self.streaming = True
            self.state = self._idle
            if self.on_start is not None:
                self.on_start()
            self._event("info", "rig_start",
                        f"sample stream started ({'lockstep' if self.lockstep else 'real time'})")
        elif command == self._stop:
            self.streaming = False
            self.enable = False
            self.duty = 0.0
            self.fault_watchdog = False
            self._update_state()
            self._event("info", "rig_stop", f"sample stream stopped at sample {self.k}")
        elif command == self._clear_faults:
            self.fault_overcurrent = False
            self._update_state()

    # ---- sending ----------------------------------------------------------------------------
    def send_status(self) -> None:
        """Send RIG_STATUS: state, fault flags, supply, rejections, the control counter."""
        self._status_counter = (self._status_counter + 1) % self._status_range
        supply = self.faults.supply_V(self.k * self.dt_s, self.p.V_supply_V)
        rejected = sum(self.stats.rejected.values())
        data = self._status.encode({
            "state": self.state, "fault_watchdog": int(self.fault_watchdog),
            "fault_overcurrent": int(self.fault_overcurrent),
            "fault_supply_low": int(self.fault_supply_low), "supply_V": supply,
            "rejected_frames": rejected, "control_counter": self._control_counter.last or 0,
            "sample_period_us": self._reported_period_us},
            counter=self._status_counter)
        self._send(self._status.frame_id, data)

    def sample(self) -> bool:
        """Take and send sample k (ENCODER, the truth, RIG_STATUS when due at its rate in
        samples); True if its ENCODER frame went on the bus intact."""
        k, s, f = self.k, self.truth, self.faults
        t_s = k * self.dt_s
        t_prev_s = (k - 1) * self.dt_s
        counts = round(s.theta_rad / self.rad_per_count)
        if f.encoder_stuck(t_s, t_prev_s):
            counts = self.last_counts
        f.count_sag(t_s, t_prev_s)
        self.last_counts = counts
        counts += f.spike_counts() + f.slip(t_s)
        self._enc_counter = (self._enc_counter + 1) % self._enc_range
        v = self._enc_values
        v["counts"] = counts
        v["rig_time_us"] = round(t_s * 1e6)
        v["pwm_active"] = int(self.state == self._running and self.enable)
        v["fault"] = int(self.state == self._fault)
        v["lockstep"] = int(self.lockstep)
        payload = self._enc.encode(v, counter=self._enc_counter)
        frames = f.outgoing(k, payload)
        send, enc_id = self._send, self._enc.frame_id
        for data in frames:
            send(enc_id, data)
        self.stats.encoder_sent += len(frames)
        if self.truth_sink is not None:
            self.truth_sink(k, s)
        else:
            a, b = self._truth_a_values, self._truth_b_values
            a["seq8"] = b["seq8"] = k % self._seq8_modulus
            a["theta_rad"], a["omega_rad_s"] = s.theta_rad, s.omega_rad_s
            b["sigma_MPa"], b["temp_C"], b["xi"] = s.sigma_Pa * 1e-6, s.temp_C, s.xi
            send(self._truth_a.frame_id, self._truth_a.encode(a))
            send(self._truth_b.frame_id, self._truth_b.encode(b))
        if k % self._status_every == 0:
            self.send_status()
        self.stats.samples += 1
        return payload in frames  # also when a delayed frame went out first

    def advance(self) -> None:
        """Integrate the plant over one sample at the voltage in force, to sample k+1; the rig
        stops dead (no frame of any kind after) at the fault spec's ``stop_after``."""
        self._plant.step(self.volts, self.dt_s)
        self.truth = self._plant.values()
        self.k += 1
        self._update_state()
        if self.faults.spec.stop_after >= 0 and self.k >= self.faults.spec.stop_after:
            self.stopped_dead = True
            self._event("warning", "rig_stopped_dead", f"emulator stopped dead at sample {self.k}")


class ObservedFirmware(Firmware):
    """:class:`Firmware` telling ``observer`` each sample, each applied command and every
    frame it sends and receives (the rest as :class:`Firmware`'s arguments)."""

    def __init__(self, cfg: Config, codec: protocol.Codec, faults: FrameFaults, send: Send,
                 observer: RigObserver, *, force_lockstep: bool = False,
                 on_event: EventSink | None = None,
                 on_start: Callable[[], None] | None = None) -> None:
        self.observer = observer

        def send_observed(frame_id: int, data: bytes) -> None:
            send(frame_id, data)
            observer.frame(True, frame_id, data)

        super().__init__(cfg, codec, faults, send_observed, force_lockstep=force_lockstep,
                         on_event=on_event, on_start=on_start)

    def receive(self, frame_id: int, data: bytes, now_s: float,
                is_extended_id: bool = False) -> None:
        """As :meth:`Firmware.receive`, the frame told to the observer first."""
        self.observer.frame(False, frame_id, data)
        super().receive(frame_id, data, now_s, is_extended_id)

    def sample(self) -> bool:
        """As :meth:`Firmware.sample`, the sample then told to the observer."""
        k, truth = self.k, self.truth
        intact = super().sample()
        v = self._enc_values
        self.observer.sampled(k, int(v["counts"]), int(v["rig_time_us"]), truth)
        return intact

    def _on_command(self, values: dict[str, float | int], counter: int, now_s: float) -> None:
        applied = self.stats.commands_applied
        super()._on_command(values, counter, now_s)
        if self.stats.commands_applied != applied and self.last_answered is not None:
            # the sample answered: the latest at or before k with the frame's answers_seq
            k = self.k - (self.k - self.last_answered) % self._seq_modulus
            self.observer.applied(k, self.duty, self.enable, self.volts)
