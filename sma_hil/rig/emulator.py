"""The plant emulator: behaves like the rig's firmware on any python-can bus.

It integrates the plant model (truth), samples the encoder (quantised counts, the rig's
timestamp, rolling counter, checksum) once a sample period, applies each valid PWM_CMD (duty to
V_eff on the model), sends RIG_STATUS at its rate and the ground truth frames every sample,
runs the firmware's own watchdog, and rejects and counts invalid frames, as
firmware_proto/PROTOCOL.md says.

Timing: in real time samples are taken on absolute deadlines ``t0 + k * dt`` (no drift); in
lockstep the emulator sends sample k and advances to k+1 only when the valid PWM_CMD answering
k arrives, or when the liveness watchdog (the longer of the watchdog time and
``protocol.LOCKSTEP_TIMEOUT_S``) passes in wall-clock time (then at 0 V with the fault flag).
A sample whose ENCODER frame the emulator's own fault injection kept off the bus (drop, delay,
reorder, corrupt) cannot be answered, so lockstep advances past it at once, as if its command
had been lost too.

The rig streams ENCODER and truth frames only between a RIG_CONTROL start (which, in this
emulator, also resets the plant to its initial state so runs are reproducible) and a stop;
RIG_STATUS flows always. An emulator in the host's own process (the embedded rig of a run)
hands each sample's truth to :attr:`Emulator.truth_sink` instead of the EMU_TRUTH_A/B
frames: exact, where the frames round it to their resolution, and two frames a sample fewer
to encode, send, receive and decode (a fifth of a lockstep cycle's cost).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from .. import model, rt
from ..config import Config
from . import protocol
from .buses import Frame
from .faults import FaultSpec, FrameFaults

EventSink = Callable[[str, str, str], None]

#: The firmware's supply-low fault: set below SUPPLY_LOW_V, cleared above SUPPLY_OK_V.
SUPPLY_LOW_V, SUPPLY_OK_V = 9.0, 9.5


@dataclass
class EmulatorStats:
    """What the emulator did, for its summary."""

    samples: int = 0
    encoder_sent: int = 0
    commands_applied: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    watchdog_trips: int = 0
    faults: dict[str, int] = field(default_factory=dict)


class Emulator:
    """The emulated rig on ``bus``: :meth:`serve` runs it in a thread of its own until ``stop``
    is set; :meth:`pump` serves it from a caller's loop."""

    def __init__(self, cfg: Config, bus: can.BusABC, *, codec: protocol.Codec | None = None,
                 lockstep: bool = False, faults: FaultSpec | None = None,
                 on_event: EventSink | None = None) -> None:
        self.cfg = cfg
        self.bus = bus
        self.codec = codec or protocol.load()
        self.p = model.Params.from_config(cfg)
        self.dt_s = 1.0 / cfg.loop.rate_Hz
        self._reported_period_us = protocol.period_us(cfg.loop.rate_Hz)
        self.force_lockstep = lockstep
        self.faults = FrameFaults(faults or FaultSpec(seed=cfg.emulator.seed))
        self.on_event = on_event
        self.stats = EmulatorStats()
        self.rad_per_count = 2 * math.pi / cfg.encoder.counts_per_rev
        c = self.codec
        self._enc, self._cmd, self._status = c["ENCODER"], c["PWM_CMD"], c["RIG_STATUS"]
        self._truth_a, self._truth_b, self._control = (c["EMU_TRUTH_A"], c["EMU_TRUTH_B"],
                                                       c["RIG_CONTROL"])
        self.STATE = {n: self._status.choice("state", n)
                      for n in ("boot", "idle", "running", "fault")}
        self.CMD = {n: self._control.choice("command", n)
                    for n in ("none", "start", "stop", "clear_faults")}
        self.MODE_LOCKSTEP = self._control.choice("mode", "lockstep")
        self._seq_bits = self._cmd.bit_length("answers_seq")
        self._seq_modulus = 1 << self._seq_bits
        self._seq8_modulus = 1 << self._truth_a.bit_length("seq8")
        self._enc_range, self._status_range = self._enc.counter_range(), \
            self._status.counter_range()
        self._cmd_counter = self._cmd.counter_tracker()
        self._control_counter = self._control.counter_tracker()
        self._tx_counters = {"ENCODER": 0, "RIG_STATUS": 0}
        self._status_every = max(1, round(cfg.loop.rate_Hz / cfg.emulator.status_rate_Hz))
        self.state = self.STATE["boot"]
        self.fault_overcurrent = False
        self.fault_supply_low = False
        self.streaming = False
        self.lockstep = lockstep
        self._reset_plant()
        self._last_status_wall = -1.0
        #: Set to a callable (sample k, true state) to take the truth off the bus.
        self.truth_sink: Callable[[int, model.PlantState], None] | None = None

    # ---- firmware state -------------------------------------------------------------------
    def _reset_plant(self) -> None:
        self.plant = model.initial_state(self.p)
        self.k = 0
        self.duty = 0.0
        self.enable = False
        self.fault_watchdog = False
        self.last_answered: int | None = None
        self.answered_k = -1
        self._awaiting: int | None = None
        self._awaiting_since = 0.0
        self._rt_t0: float | None = None
        self._rt_sent = False
        self.last_cmd_wall = time.perf_counter()
        self.last_counts = round(self.plant.theta_rad / self.rad_per_count)
        self.stopped_dead = False

    def _event(self, level: str, kind: str, message: str) -> None:
        if self.on_event is not None:
            self.on_event(level, kind, message)

    def _reject(self, why: str) -> None:
        self.stats.rejected[why] = self.stats.rejected.get(why, 0) + 1

    @property
    def watchdog_s(self) -> float:
        """The firmware watchdog time (wall clock) in the current mode."""
        if self.lockstep:
            return max(self.cfg.emulator.watchdog_s, protocol.LOCKSTEP_TIMEOUT_S)
        return self.cfg.emulator.watchdog_s

    @property
    def volts(self) -> float:
        """Effective voltage the PWM stage delivers now."""
        if self.state != self.STATE["running"] or not self.enable:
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
            self.state = self.STATE["fault"]
        elif self.enable:
            self.state = self.STATE["running"]
        else:
            self.state = self.STATE["idle"]

    def _check_watchdog(self, now: float) -> None:
        if self.state == self.STATE["running"] and now - self.last_cmd_wall > self.watchdog_s:
            self.fault_watchdog = True
            self.stats.watchdog_trips += 1
            self._event("warning", "rig_watchdog",
                        f"no valid PWM_CMD for {self.watchdog_s * 1e3:.0f} ms: 0 V")
            self._update_state()

    # ---- receiving --------------------------------------------------------------------------
    def handle(self, msg: can.Message) -> None:
        """Validate and apply one received frame."""
        if self.stopped_dead:
            return
        decoded = self.codec.decode(msg.arbitration_id, bytes(msg.data))
        if decoded.check != protocol.CHECK_OK:
            self._reject(decoded.check)
            return
        if decoded.message == self._cmd.name:
            self._on_command(decoded.values, decoded.counter)
        elif decoded.message == self._control.name:
            if self._control_counter.classify(decoded.counter) not in protocol.COUNTER_ACCEPTED:
                self._reject("control_counter")
                return
            self._on_control(decoded.values)

    def _on_command(self, values: dict, counter: int) -> None:
        if self.faults.drop_command():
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
        self.last_cmd_wall = time.perf_counter()
        self.stats.commands_applied += 1
        if self.fault_watchdog:
            self.fault_watchdog = False
            self._event("info", "rig_watchdog_clear", "valid PWM_CMD: watchdog fault cleared")
        self._update_state()
        if self.streaming and answers == self.k % self._seq_modulus:
            self.answered_k = self.k

    def _on_control(self, values: dict) -> None:
        command = int(values["command"])
        if command == self.CMD["start"]:
            self._reset_plant()
            self._cmd_counter.reset()
            self.lockstep = self.force_lockstep or int(values["mode"]) == self.MODE_LOCKSTEP
            self.streaming = True
            self.state = self.STATE["idle"]
            self._event("info", "rig_start",
                        f"sample stream started ({'lockstep' if self.lockstep else 'real time'})")
        elif command == self.CMD["stop"]:
            self.streaming = False
            self._rt_t0 = None
            self._rt_sent = False
            self.enable = False
            self.duty = 0.0
            self.fault_watchdog = False
            self._update_state()
            self._event("info", "rig_stop", f"sample stream stopped at sample {self.k}")
        elif command == self.CMD["clear_faults"]:
            self.fault_overcurrent = False
            self._update_state()

    # ---- sending ----------------------------------------------------------------------------
    def _send(self, frame_id: int, data: bytes) -> None:
        self.bus.send(Frame(arbitration_id=frame_id, data=data, is_extended_id=False))

    def _send_status(self) -> None:
        self._tx_counters["RIG_STATUS"] = ((self._tx_counters["RIG_STATUS"] + 1)
                                           % self._status_range)
        supply = self.faults.supply_V(self.k * self.dt_s, self.p.V_supply_V)
        rejected = sum(self.stats.rejected.values())
        data = self._status.encode({
            "state": self.state, "fault_watchdog": int(self.fault_watchdog),
            "fault_overcurrent": int(self.fault_overcurrent),
            "fault_supply_low": int(self.fault_supply_low), "supply_V": supply,
            "rejected_frames": rejected, "control_counter": self._control_counter.last or 0,
            "sample_period_us": self._reported_period_us},
            counter=self._tx_counters["RIG_STATUS"])
        self._send(self._status.frame_id, data)

    def _sample(self) -> bool:
        """Take and send sample k; True if its ENCODER frame went on the bus intact."""
        k, s = self.k, self.plant
        f = self.faults
        t_s = k * self.dt_s
        counts = round(s.theta_rad / self.rad_per_count)
        t_prev = (k - 1) * self.dt_s        # not t_s - dt: that can round below the window
        if f.stuck(t_s):
            if f.counts["stuck"] == 0 or not f.stuck(t_prev):
                f.counts["stuck"] += 1
            counts = self.last_counts
        if f.sagging(t_s) and (f.counts["sag"] == 0 or not f.sagging(t_prev)):
            f.counts["sag"] += 1
        self.last_counts = counts
        counts += f.spike_counts() + f.slip(t_s)
        self._tx_counters["ENCODER"] = ((self._tx_counters["ENCODER"] + 1)
                                        % self._enc_range)
        running = self.state == self.STATE["running"] and self.enable
        payload = self._enc.encode({
            "counts": counts, "rig_time_us": round(t_s * 1e6), "pwm_active": int(running),
            "fault": int(self.state == self.STATE["fault"]), "lockstep": int(self.lockstep)},
            counter=self._tx_counters["ENCODER"])
        frames = f.outgoing(k, payload)
        for data in frames:
            self._send(self._enc.frame_id, data)
        self.stats.encoder_sent += len(frames)
        if self.truth_sink is not None:
            self.truth_sink(k, s)
        else:
            seq8 = k % self._seq8_modulus
            self._send(self._truth_a.frame_id, self._truth_a.encode(
                {"seq8": seq8, "theta_rad": s.theta_rad, "omega_rad_s": s.omega_rad_s}))
            self._send(self._truth_b.frame_id, self._truth_b.encode(
                {"seq8": seq8, "sigma_MPa": s.sigma_Pa * 1e-6, "temp_C": s.temp_C, "xi": s.xi}))
        if k % self._status_every == 0:
            self._send_status()
        self.stats.samples += 1
        return payload in frames  # also when a delayed frame went out first

    def _advance(self) -> None:
        """Integrate the plant over one sample at the voltage in force, to sample k+1."""
        self.plant = model.step(self.p, self.plant, self.volts, self.dt_s)
        self.k += 1
        self._update_state()
        if self.faults.spec.stop_after >= 0 and self.k >= self.faults.spec.stop_after:
            self.stopped_dead = True
            self._event("warning", "rig_stopped_dead", f"emulator stopped dead at sample {self.k}")

    # ---- serving ----------------------------------------------------------------------------
    def _receive(self, timeout: float) -> None:
        msg = self.bus.recv(timeout=timeout)
        if msg is not None:
            self.handle(msg)

    def _status_due(self, now: float) -> float:
        """Not streaming: RIG_STATUS at its rate; returns when the next one is due."""
        period = 1.0 / self.cfg.emulator.status_rate_Hz
        if now - self._last_status_wall >= period:
            self._last_status_wall = now
            if self.state == self.STATE["boot"]:
                self.state = self.STATE["idle"]
            self._send_status()
        return self._last_status_wall + period

    def _lockstep_service(self, now: float) -> float:
        """Take the lockstep step that is due, if any; returns when the next one is due:
        now, or when the liveness watchdog would pass."""
        if self._awaiting is None:
            self._awaiting_since = now
            if self._sample():
                self._awaiting = self.k
                return now + self.watchdog_s
            self._advance()
            return now
        if self.answered_k == self._awaiting or now - self._awaiting_since >= self.watchdog_s:
            self._check_watchdog(now)
            self._awaiting = None
            self._advance()
            return now
        return self._awaiting_since + self.watchdog_s

    def _realtime_service(self, now: float) -> float:
        """Send sample k at its deadline t0 + k dt, then advance the plant to k+1 at the next;
        returns when the next step is due. Deadlines are absolute: a late call catches up
        with a burst, the schedule never drifts."""
        if self._rt_t0 is None:
            self._rt_t0 = now - self.k * self.dt_s
        deadline = self._rt_t0 + self.k * self.dt_s
        if not self._rt_sent:
            if now < deadline:
                return deadline
            self._check_watchdog(now)
            self._sample()
            self._rt_sent = True
        following = deadline + self.dt_s
        if now < following:
            return following
        self._advance()
        self._rt_sent = False
        return now

    def pump(self) -> float:
        """Serve the rig in the caller's thread, never blocking: handle every pending frame,
        then take every step that is due. Returns when the next step is due (perf_counter
        seconds). The embedded rig of a run is driven this way, host and rig sharing one
        thread: in lockstep a run is then deterministic to the bit, in real time no thread
        switch or GIL hand-off sits between the rig's frame and the cycle."""
        while (msg := self.bus.recv(timeout=0)) is not None:
            self.handle(msg)
        now = time.perf_counter()
        if self.stopped_dead:
            return now + 0.01
        if not self.streaming:
            return self._status_due(now)
        service = self._lockstep_service if self.lockstep else self._realtime_service
        due = service(now)
        while due <= now and self.streaming and not self.stopped_dead:
            if self.lockstep and self._awaiting is not None:
                break
            due = service(now)
        return due

    def serve(self, stop: threading.Event) -> EmulatorStats:
        """Run the rig in this thread until ``stop`` is set; returns the statistics."""
        rt.tighten_timer_slack()
        clock = time.perf_counter
        while not stop.is_set():
            due = self.pump()
            wait = due - clock()
            if wait > rt.SPIN_S:
                self._receive(wait - rt.SPIN_S)
            elif wait > 0:
                rt.wait_until(due, clock)
        self.stats.faults = {k: v for k, v in self.faults.counts.items() if v}
        return self.stats
