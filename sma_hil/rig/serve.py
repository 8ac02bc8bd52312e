"""``sma-hil emulate``: the emulated rig as its own process, like real hardware.

On a named bus (python-can conventions), or with ``--slcan-pty`` on a new pseudo-terminal that
speaks SLCAN, whose path it prints on stdout (``slcan-pty /dev/pts/N``) so that
``sma-hil run -i slcan -c /dev/pts/N`` talks to it across processes. It serves until SIGINT or
SIGTERM, printing the firmware's events on stderr, then its statistics; exit code 128 + the
signal that stopped it (130 for SIGINT, 143 for SIGTERM), as every command's.

``sma-hil emulate --live`` passes a live view (:class:`sma_hil.log.live.RigView`) as the
emulator's observer and a second sink of its events: the command line wires the two, this
package imports nothing of the log.
"""

from __future__ import annotations

import sys
import threading

import can

from .. import rt
from ..config import Config
from ..errors import InputError
from . import buses, faults, protocol
from .emulator import Emulator
from .firmware import EventSink, RigObserver
from .slcan import SlcanPtyBus


def serve_forever(cfg: Config, *, interface: str | None = None, channel: str | None = None,
                  bitrate: int | None = None, slcan_pty: bool = False, lockstep: bool = False,
                  faults_spec: str | None = None, rate_Hz: float | None = None,
                  can_config: bool = False, stop: threading.Event | None = None,
                  observer: RigObserver | None = None,
                  events: EventSink | None = None) -> int:
    """Serve the emulated rig until stopped; returns the exit code: 128 + the signal that
    ended it (130 SIGINT, 143 SIGTERM), 0 when ``stop`` was set. ``observer`` hears the rig's
    samples, applied commands and frames, ``events`` its events too (both in the rig's
    thread)."""
    if rate_Hz is not None:
        cfg = cfg.replace(loop={"rate_Hz": rate_Hz})
    if bitrate is not None:         # validated as `run` validates it
        cfg = cfg.replace(bus={"bitrate": bitrate})
    codec = protocol.load()
    spec = faults.parse(faults_spec if faults_spec is not None else cfg.emulator.faults,
                        cfg.emulator.seed)
    stop = stop or threading.Event()
    with rt.StopOnSignals(stop) as signals:     # from here a signal ends the serving cleanly
        bus = _open(cfg, codec, interface, channel, slcan_pty, can_config)
        try:
            def on_event(level: str, kind: str, message: str) -> None:
                print(f"sma-hil emulate: {level}: {kind}: {message}", file=sys.stderr,
                      flush=True)
                if events is not None:
                    events(level, kind, message)

            emulator = Emulator(cfg, bus, codec=codec, lockstep=lockstep, faults=spec,
                                on_event=on_event, observer=observer)
            if spec.active:
                on_event("info", "faults", f"injecting {faults_spec or cfg.emulator.faults} "
                         f"(seed {spec.seed})")
            # the rig's thread under SCHED_FIFO where permitted, as the host's cycle: on a
            # shared machine a rig starved for milliseconds sends its samples late
            with rt.fifo(0 if lockstep else cfg.loop.rt_priority) as scheduling:
                on_event("info", "scheduling", f"the rig's thread under {scheduling}")
                stats = emulator.serve(stop)
        finally:
            bus.shutdown()
    rejected = ", ".join(f"{k} {v}" for k, v in sorted(stats.rejected.items())) or "none"
    injected = ", ".join(f"{k} {v}" for k, v in sorted(stats.faults.items())) or "none"
    print(f"sma-hil emulate: {stats.samples} samples, {stats.encoder_sent} ENCODER frames sent, "
          f"{stats.commands_applied} commands applied, watchdog trips {stats.watchdog_trips}, "
          f"rejected: {rejected}, faults injected: {injected}", file=sys.stderr, flush=True)
    return 0 if signals.received is None else 128 + signals.received


def _open(cfg: Config, codec: protocol.Codec, interface: str | None, channel: str | None,
          slcan_pty: bool, can_config: bool) -> can.BusABC:
    """The rig's bus: a new SLCAN pseudo-terminal (its path printed on stdout) or the bus
    named; InputError for a choice that names none or two."""
    if slcan_pty:
        if interface or channel or can_config:
            raise InputError("emulate: {slcan_pty} opens its own device; drop "
                             "{interface}/{channel}/{can_config}")
        pty = SlcanPtyBus()
        print(f"slcan-pty {pty.device}", flush=True)
        print(f"sma-hil emulate: SLCAN on {pty.device}; connect one client with "
              f"`sma-hil run -i slcan -c {pty.device}`", file=sys.stderr, flush=True)
        return pty
    chosen = cfg.bus
    if interface or channel or can_config:
        chosen = cfg.replace(bus={"interface": interface or "", "channel": channel or "",
                                  "python_can_config": can_config}).bus
    if buses.selection(chosen) == "embedded":
        raise InputError("emulate: name the bus the rig is on ({interface}/{channel}), or "
                         "{slcan_pty}, or {can_config} for python-can's own configuration")
    bus = buses.open_selected(chosen, codec.sent_by("HOST"))
    print(f"sma-hil emulate: on {buses.describe(bus)}", file=sys.stderr, flush=True)
    return bus
