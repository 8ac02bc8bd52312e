"""One run of ``sma-hil run``: the bus (or the embedded emulated rig), the recorder, the
estimator, the controller and the loop, with signals, a live status line and the summary.

The embedded rig shares the loop's thread (:meth:`Emulator.pump`): it sends its frames on its
own absolute schedule (real time) or per answered command (lockstep), and no thread switch or
GIL hand-off sits between a frame and the cycle that answers it. With ``loop.pin_cpu`` (the
default) the loop's thread runs on one CPU (``loop.cpu``) and the recorder's writer process on
the others (:func:`sma_hil.rt.pinned`, :func:`sma_hil.rt.keep_off`); so pinned, in real time it
runs under SCHED_FIFO at ``loop.rt_priority`` where permitted (:func:`sma_hil.rt.fifo`: never
without a CPU of its own, where a real-time thread could starve the writer), and the log's
``scheduling`` event says what it ran under.

Exit codes: 0 the run completed; 3 the safety supervisor tripped (the cause is printed and
logged); 4 the run ended but its log is incomplete (the recorder stopped, e.g. the disk filled:
the cause is printed; what was written is readable); 130 on SIGINT and 143 on SIGTERM (128 + the
signal, the shell's convention, so a script can tell an interrupted run from a complete one). In
every case the rig is left at 0 V and the log is a valid, closed MCAP file (unless the disk
fails); when the bus fails too, the rig's own watchdog drives 0 V. Bad input exits 2 before
anything is sent.
"""

from __future__ import annotations

import datetime as _dt
import gc
import signal
import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager, ExitStack, nullcontext
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TextIO

import can

from .. import __version__, config, estimation, outputs, rt
from ..control import Controller, OpenLoop, make_controller
from ..errors import InputError
from ..estimation import Estimator
from ..log.live import parse_address
from ..log.recorder import Recorder
from ..rig import buses, faults, protocol
from ..rig.emulator import Emulator
from .clock import LogClock
from .cycle import ControlCycle
from .host_link import HostLink
from .loop import Loop
from .report import CycleReport
from .sink import SignalSink
from .stats import CycleStats, Status
from .truth import TruthTap

EXIT_TRIPPED = 3
EXIT_LOG_INCOMPLETE = 4


#: What watches a run as it goes (the command line's status line): called with the loop's
#: :class:`~.stats.Status` (its latest figures) and the run's duration (s) before the loop
#: starts; its context spans the loop.
Watch = Callable[[Status, float], AbstractContextManager[object]]


@dataclass
class RunOptions:
    """What the command line asks for; None takes the configuration's value."""

    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    profile: str | None = None
    controller: str | None = None
    reference: str | None = None
    duration_s: float | None = None
    rate_Hz: float | None = None
    estimator: str | None = None
    lockstep: bool = False
    log: str | None = None
    faults: str | None = None
    force: bool = False
    can_config: bool = False
    #: The embedded emulated rig whatever bus the configuration names.
    embedded: bool = False
    live_view: str | None = None
    """HOST:PORT to serve the run on over the Foxglove WebSocket protocol (None: not served)."""


@dataclass
class RunOutcome:
    """How a run ended."""

    reason: str
    exit_code: int
    trip: str | None
    trip_detail: str
    log_path: Path
    stats: CycleStats
    bus: str
    log_error: str | None = None
    figures: dict[str, Any] | None = None
    """The log's review figures (:func:`sma_hil.log.review.summarize` of the file), kept by
    the recorder as it wrote; None when the log is incomplete."""


def assemble(cfg: config.Config, bus: can.BusABC, *, estimator: Estimator,
             controller: Controller, recorder: SignalSink, codec: protocol.Codec | None = None,
             lockstep: bool = False, duration_s: float | None = None,
             pump: Callable[[], float] | None = None) -> Loop:
    """The host's loop on ``bus`` and its parts: the control cycle (with the configuration's
    supervisor), the protocol session, the truth tap and the report, sharing one log clock
    and one set of counts. ``pump`` serves an embedded rig sharing the loop's thread."""
    codec = codec or protocol.load()
    dt_s = 1.0 / cfg.loop.rate_Hz
    clock = LogClock(lockstep, dt_s)
    stats = CycleStats()
    cycle = ControlCycle.from_config(cfg, estimator, controller, dt_s)
    link = HostLink(cfg, bus, codec, recorder, stats, clock.ns, lockstep)
    truth = TruthTap(codec, recorder, link.p, stats, clock.ns)
    report = CycleReport(cycle, link, truth, recorder, stats)
    return Loop(bus, cycle, link, truth, report, recorder, clock, stats,
                duration_s=cfg.loop.duration_s if duration_s is None else duration_s, pump=pump)


def _served(address: tuple[str, int] | None) -> str:
    """The banner's words for the live view at ``address`` (none: nothing)."""
    if address is None:
        return ""
    host, port = address
    return f"; live view ws://{f'[{host}]' if ':' in host else host}:{port}"


def effective_config(cfg: config.Config, opts: RunOptions) -> config.Config:
    """The configuration with the command line's overrides applied (and validated)."""
    loop: dict = {}
    if opts.duration_s is not None:
        loop["duration_s"] = opts.duration_s
    if opts.rate_Hz is not None:
        loop["rate_Hz"] = opts.rate_Hz
    if opts.lockstep:
        loop["lockstep"] = True
    if opts.profile is not None:
        loop["profile"] = opts.profile
    if opts.controller is not None:
        loop["controller"] = opts.controller
    if opts.reference is not None:
        loop["reference"] = opts.reference
    groups: dict = {"loop": loop}
    if opts.estimator is not None:
        groups["estimator"] = {"kind": opts.estimator}
    if opts.faults is not None:
        groups["emulator"] = {"faults": opts.faults}
    bus = {k: v for k, v in (("interface", opts.interface), ("channel", opts.channel),
                             ("bitrate", opts.bitrate)) if v}
    if opts.embedded:
        if bus or opts.can_config:
            raise InputError("--embedded runs the emulated rig in this process: it takes no "
                             "-i/-c/-b nor --can-config")
        bus = {"interface": "", "channel": "", "python_can_config": False}
    if opts.can_config:
        bus["python_can_config"] = True
    if bus:
        groups["bus"] = bus
    return cfg.replace(**groups)


def _describe_input(cfg: config.Config, controller: Controller,
                    dt: float) -> tuple[str, str]:
    """What drives the wire, in words, and a warning if an open-loop profile asks for more
    than V_max (the supervisor clamps every such command; the log counts them)."""
    if isinstance(controller, OpenLoop):
        n = int(round(cfg.loop.duration_s / dt)) + 1
        peak = max(controller.profile(k * dt) for k in range(n))
        above = ""
        if peak > cfg.safety.V_max_V:
            above = (f"the profile reaches {peak:g} V, above V_max {cfg.safety.V_max_V:g} V: "
                     "every command above it is clamped to it")
        return f"profile {cfg.loop.profile}", above
    return f"{controller.name} on reference {cfg.loop.reference}", ""


def default_log_path(directory: str) -> Path:
    """``DIR/<UTC timestamp>.mcap``, not overwriting an existing file."""
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H-%M-%SZ")
    path = Path(directory) / f"{stamp}.mcap"
    n = 1
    while path.exists():
        path = Path(directory) / f"{stamp}-{n}.mcap"
        n += 1
    return path


def _shutdown(bus: can.BusABC) -> None:
    """Close a bus. One whose device is gone (the rig's pty closed by a killed emulator) fails
    to close; the run has already logged what that meant (encoder_timeout, safe_stop_failed)."""
    try:
        bus.shutdown()
    except (can.CanError, OSError):
        pass


class Run:
    """One run of the loop, assembled once for the command line, the tests and the tools.

    Entering a Run checks the options (bad input raises :class:`InputError` before anything
    is opened), takes SIGINT and SIGTERM (they end the run cleanly at 0 V), opens the bus (or,
    for the embedded emulated rig, a fresh virtual channel with the emulator on it), creates
    the log's directory and the recorder, starts the recorder's writer off the cycle's CPU,
    and builds the loop. Each resource is put on an :class:`~contextlib.ExitStack` the moment
    it exists, so whatever fails later, what was opened is closed in reverse order: the
    recorder finishes its file, the buses shut down, the signal handlers come back.
    :meth:`execute` then talks to the rig (rate agreement), prints the banner, runs the cycle
    under the configured scheduling and finishes the log. Usage::

        with Run(cfg, RunOptions(lockstep=True, duration_s=5, log="a.mcap")) as run:
            outcome = run.execute()

    ``host_bus`` is a bus the caller opened for the host (the run owns it from then on: it is
    shut down at exit, or when the assembly fails); with ``rig_bus`` too, the embedded emulator
    runs on that one, pumped in the loop's thread. ``controller`` replaces the configuration's
    controller (any :class:`~sma_hil.control.Controller`). ``rig_cfg`` is the embedded
    emulator's own configuration (its plant is the truth: a rig whose wire differs from the
    estimator's figures), the run's ``[loop]`` table taken over; by default the run's.
    ``out`` is where the banner and the start's warnings go (None: nowhere); ``watch`` watches
    the loop as it runs (:data:`Watch`).
    """

    def __init__(self, cfg: config.Config, opts: RunOptions | None = None, *,
                 controller: Controller | None = None, host_bus: can.BusABC | None = None,
                 rig_bus: can.BusABC | None = None, stop: threading.Event | None = None,
                 out: TextIO | None = None, rig_cfg: config.Config | None = None,
                 watch: Watch | None = None) -> None:
        self.opts = opts or RunOptions()
        self.cfg = effective_config(cfg, self.opts)
        self.rig_cfg = self.cfg if rig_cfg is None else replace(rig_cfg, loop=self.cfg.loop)
        self.stop = stop or threading.Event()
        self.out = out
        self.watch = watch
        self._given = (host_bus, rig_bus)
        self._controller = controller
        self._stack = ExitStack()
        self.loop: Loop | None = None
        self.emulator: Emulator | None = None
        self.recorder: Recorder | None = None
        self.signals = rt.StopOnSignals(self.stop)
        self.log_path = Path()
        self.bus_text = ""
        #: What the cycle ran under (CPU, policy), once :meth:`execute` has run it.
        self.scheduling = ""

    def _check(self) -> None:
        cfg, opts = self.cfg, self.opts
        self.embedded = self._given[1] is not None or (
            self._given[0] is None and buses.selection(cfg.bus) == "embedded")
        self.fault_spec = faults.parse(cfg.emulator.faults, cfg.emulator.seed)
        if self.fault_spec.active and not self.embedded:
            raise InputError("{faults} applies to the embedded emulated rig; on a bus, give it "
                             "to `sma-hil emulate`")
        if opts.reference is not None and cfg.loop.controller != "pid":
            raise InputError("{reference} is the angle reference of {controller=pid}; without "
                             f"it the run would play the voltage profile {cfg.loop.profile!r}")
        if opts.profile is not None and cfg.loop.controller == "pid":
            raise InputError("{profile} is an open-loop input, but the configuration's "
                             "controller is pid: give {controller=none} with it, or drop it")
        dt = 1.0 / cfg.loop.rate_Hz
        self.controller = self._controller or make_controller(cfg, dt)
        self.estimator = estimation.make_estimator(cfg, dt)
        if self._controller is not None:
            self.input_text, self.above = f"controller {self._controller.name}", ""
        else:
            self.input_text, self.above = _describe_input(cfg, self.controller, dt)
        try:
            self.cpu = rt.cycle_cpu(cfg.loop.cpu) if cfg.loop.pin_cpu else None
        except ValueError as exc:
            raise InputError(f"run: loop.cpu: {exc}") from None
        if opts.log:
            self.log_path = outputs.check(opts.log, "{log}", force=opts.force,
                                          creatable_dir=cfg.log.dir)
        else:
            self.log_path = default_log_path(cfg.log.dir)
        if self.log_path.suffix.lower() != ".mcap":
            raise InputError(f"run: {{log}} must end in .mcap (got {self.log_path})")

    def _open_buses(self) -> tuple[can.BusABC, can.BusABC | None]:
        host_bus, rig_bus = self._given
        if host_bus is not None:
            self.bus_text = (f"embedded emulated rig on {buses.describe(rig_bus)}"
                             if rig_bus is not None else buses.describe(host_bus))
        elif self.embedded:
            host_bus, rig_bus = buses.pair()
            self._stack.callback(_shutdown, rig_bus)
            self._stack.callback(_shutdown, host_bus)
            self.bus_text = f"embedded emulated rig on virtual channel {host_bus.channel}"
        else:
            host_bus = buses.open_selected(self.cfg.bus,
                                           self.codec.sent_by("RIG", "RIG_EMULATOR"))
            self._stack.callback(_shutdown, host_bus)
            self.bus_text = buses.describe(host_bus)
        return host_bus, rig_bus

    def _open_recorder(self) -> Recorder:
        cfg = self.cfg
        try:  # after the bus: a run that cannot open its bus leaves no empty log directory
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"run: cannot create the log directory {self.log_path.parent}: "
                             f"{exc.strerror}") from None
        dbc = (protocol.proto_dir() / protocol.DBC_NAME).read_bytes()
        view = self.opts.live_view
        recorder = Recorder(self.log_path, config_toml=config.dumps(cfg), bus=self.bus_text,
                            attachments={protocol.DBC_NAME: dbc},
                            queue_size=cfg.log.queue_size,
                            chunk_size_bytes=cfg.log.chunk_size_bytes,
                            flush_interval_s=cfg.log.flush_interval_s,
                            can_frames=cfg.log.can_frames, blocking=cfg.loop.lockstep,
                            live=None if view is None else parse_address(view))
        self._stack.callback(recorder.close)
        recorder.start()
        rt.keep_off(recorder.writer_pid, self.cpu)
        return recorder

    def __enter__(self) -> Run:
        with self._stack:               # unwound here only if the assembly fails
            for bus in self._given:
                if bus is not None:
                    self._stack.callback(_shutdown, bus)
            self._check()
            self.codec = protocol.load()
            self._stack.enter_context(self.signals)
            host_bus, rig_bus = self._open_buses()
            self.recorder = recorder = self._open_recorder()
            lockstep = self.cfg.loop.lockstep
            if rig_bus is not None:
                self.emulator = Emulator(self.rig_cfg, rig_bus, codec=self.codec,
                                         lockstep=lockstep, faults=self.fault_spec,
                                         on_event=self._rig_event, host_thread=True)
            self.loop = assemble(self.cfg, host_bus, estimator=self.estimator,
                                 controller=self.controller, recorder=recorder,
                                 codec=self.codec, lockstep=lockstep,
                                 pump=self.emulator.pump if self.emulator is not None else None)
            if self.emulator is not None:
                self.emulator.truth_sink = self.loop.truth.record
            self._stack = self._stack.pop_all()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    def _rig_event(self, level: str, kind: str, message: str) -> None:
        """The embedded rig's events, at its sample's log time once the loop has one."""
        assert self.recorder is not None
        loop, emulator = self.loop, self.emulator
        stamp = loop.log_time_ns(emulator.k) if loop and emulator else time.time_ns()
        self.recorder.event(stamp, level, kind, message)

    def _stop_cause(self) -> str:
        """What set the run's stop: the signal received, else the caller's ``stop``."""
        received = self.signals.received
        return "the caller's stop" if received is None else signal.Signals(received).name

    def execute(self) -> RunOutcome:
        """Run the cycle to its end (duration, trip, signal or bus failure), leave the rig at
        0 V and close the log; returns the outcome (the summary is the caller's to print)."""
        assert self.loop is not None and self.recorder is not None, "execute() inside `with`"
        cfg, loop, recorder, out = self.cfg, self.loop, self.recorder, self.out
        lockstep = cfg.loop.lockstep
        recorder.event(time.time_ns(), "info", "config",
                       f"sma-hil {__version__}; estimator {self.estimator.name}; controller "
                       f"{self.controller.name}; bus {self.bus_text}")
        if self.fault_spec.active:
            recorder.event(time.time_ns(), "info", "faults",
                           f"injecting {cfg.emulator.faults} (seed {self.fault_spec.seed})")
        loop.connect()
        if out is not None:
            print(f"sma-hil run: {self.bus_text}; {self.input_text}; V_max "
                  f"{cfg.safety.V_max_V:g} V; {loop.duration_s:g} s"
                  f"{' in lockstep' if lockstep else ''}; log {self.log_path}"
                  f"{_served(recorder.live_address)}", file=out, flush=True)
        if self.above:
            if out is not None:
                print(f"sma-hil run: warning: {self.above}", file=out, flush=True)
            recorder.event(time.time_ns(), "warning", "input_above_V_max", self.above)
        cpu = self.cpu
        watching = self.watch(loop.status, loop.duration_s) if self.watch else nullcontext()
        gc.freeze()  # what setup made is never scanned again: full collections stay short
        with nullcontext() if lockstep else rt.switch_interval():
            with watching, rt.pinned(cpu), \
                    rt.fifo(0 if lockstep or cpu is None else cfg.loop.rt_priority) \
                    as scheduling:
                recorder.event(time.time_ns(), "info", "scheduling",
                               f"cycle on {'any CPU' if cpu is None else f'CPU {cpu}'}, "
                               f"{scheduling}")
                self.scheduling = scheduling
                reason = loop.run(self.stop, self._stop_cause)
        if loop.safety.clamped:
            recorder.event(loop.log_time_ns(loop.last_seq), "warning", "commands_clamped",
                           f"{loop.safety.clamped} commands above V_max "
                           f"{cfg.safety.V_max_V:g} V were clamped to it")
        emulator = self.emulator
        if emulator is not None and self.fault_spec.active:
            injected = ", ".join(f"{k}={v}" for k, v in emulator.faults.injected().items())
            recorder.event(time.time_ns(), "info", "faults_injected", injected or "none")
        stats = recorder.close()
        if self.signals.received is not None:
            code = 128 + self.signals.received
            reason = f"stopped by {signal.Signals(self.signals.received).name}"
        elif reason == "tripped":
            code = EXIT_TRIPPED
        elif stats.error is not None:
            code = EXIT_LOG_INCOMPLETE
        else:
            code = 0
        return RunOutcome(reason=reason, exit_code=code, trip=loop.safety.tripped,
                          trip_detail=loop.safety.detail, log_path=self.log_path,
                          stats=loop.stats, bus=self.bus_text, log_error=stats.error,
                          figures=recorder.figures)


def execute(cfg: config.Config, opts: RunOptions, *, stop: threading.Event | None = None,
            out: TextIO | None = None) -> RunOutcome:
    """Run the main job (:class:`Run`); returns its outcome."""
    with Run(cfg, opts, stop=stop, out=out) as run:
        return run.execute()
