"""The Python API: what a notebook or a test script calls, the same functions the command line
runs (``sma-hil run``, ``simulate``, ``review`` are thin layers over these).

    import sma_hil

    cfg = sma_hil.load_config("rig.toml")          # None: the shipped defaults
    outcome = sma_hil.run(cfg, profile="constant:volts=6", duration_s=5, lockstep=True,
                          log="runs/six-volts.mcap")
    log = sma_hil.read_log(outcome.log_path)
    theta = log.series["/ekf/state"]["theta_rad"]   # numpy columns, one per field
    figures = sma_hil.review(outcome.log_path)       # the figures of `sma-hil review --json`

Without a bus named, :func:`run` drives the embedded emulated rig (as ``sma-hil run`` does); a
real rig needs its bus named (``interface="socketcan", channel="can0"``). A controller is the
configuration's (``controller="pid"``, ``"none"`` for the profile), or any object implementing
:class:`sma_hil.control.Controller`. Bad input raises :class:`sma_hil.errors.InputError` (one
line, as the command line prints it); the rig always ends at 0 V and the log closed.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from . import config
from .control import Controller, profiles
from .kernel import stepper
from .log import reader
from .log.review import summary
from .plant import model
from .runtime.session import Run, RunOptions, RunOutcome, Watch


def load_config(path: str | Path | None = None) -> config.Config:
    """The configuration in the TOML file ``path`` over the shipped defaults (None: the
    defaults alone)."""
    return config.load(path)


def run(cfg: config.Config | str | Path | None = None, *,
        controller: str | Controller | None = None, reference: str | None = None,
        profile: str | None = None, duration_s: float | None = None,
        rate_Hz: float | None = None, estimator: str | None = None, lockstep: bool = False,
        log: str | Path | None = None, force: bool = False, faults: str | None = None,
        live_view: str | None = None, interface: str | None = None,
        channel: str | None = None, bitrate: int | None = None, can_config: bool = False,
        embedded: bool = False, stop: threading.Event | None = None, out: TextIO | None = None,
        watch: Watch | None = None) -> RunOutcome:
    """One run of the loop (``sma-hil run``): returns how it ended, with its log's path.

    ``cfg`` is a :class:`~sma_hil.config.Config`, a TOML file's path or None (the defaults).
    ``controller`` is the configuration's (``"pid"``, ``"none"`` for the profile) or any
    object implementing :class:`sma_hil.control.Controller`, with ``reference`` its angle
    reference; otherwise ``profile`` is the voltage profile. ``duration_s``, ``rate_Hz``,
    ``estimator`` (``"paper"`` or ``"coupled"``), ``lockstep`` and ``faults`` (for the
    embedded emulated rig) override the configuration; ``log`` is the log's path (default
    ``runs/<UTC time>.mcap``), not overwritten unless ``force``; ``live_view``
    (``"HOST:PORT"``) serves the run over the Foxglove WebSocket protocol. Without a bus named
    the run drives the embedded emulated rig; a real rig's is ``interface``, ``channel``,
    ``bitrate`` (or ``can_config``: python-can's own configuration); ``embedded`` drives the
    embedded rig whatever bus the configuration names. ``stop`` ends the run
    early when set (from another thread); SIGINT and SIGTERM do too. The banner and the
    start's warnings go to ``out`` (None: nowhere); ``watch`` watches the loop as it runs
    (the command line's status line, :data:`sma_hil.runtime.session.Watch`).
    """
    if not isinstance(cfg, config.Config):
        cfg = load_config(cfg)
    custom, named = (controller, None) if isinstance(controller, Controller) else \
        (None, controller)
    opts = RunOptions(interface=interface, channel=channel, bitrate=bitrate, profile=profile,
                      controller=named, reference=reference, duration_s=duration_s,
                      rate_Hz=rate_Hz, estimator=estimator, lockstep=lockstep,
                      log=None if log is None else str(log), faults=faults, force=force,
                      can_config=can_config, embedded=embedded, live_view=live_view)
    with Run(cfg, opts, controller=custom, stop=stop, out=out, watch=watch) as assembled:
        return assembled.execute()


def simulate(cfg: config.Config | None = None, *, profile: str | None = None,
             duration_s: float | None = None, dt_s: float | None = None,
             out: TextIO | None = None) -> np.ndarray:
    """The plant alone under a voltage profile, offline (``sma-hil simulate``): one row per
    sample, columns :data:`sma_hil.plant.model.SIM_COLUMNS` (t_s, voltage_V, theta_rad, ...). The
    profile, duration (s) and step (s) default to the configuration's loop. The PWM stage
    delivers at most its supply ``pwm.V_supply_V``: a profile above it is simulated at the
    supply, with a warning to ``out`` (None: nowhere)."""
    cfg = cfg or config.Config()
    dt = 1.0 / cfg.loop.rate_Hz if dt_s is None else dt_s
    duration = cfg.loop.duration_s if duration_s is None else duration_s
    voltage = profiles.voltage_profile(profile or cfg.loop.profile)
    supply = cfg.pwm.V_supply_V
    peak = max(voltage(k * dt) for k in range(int(round(duration / dt)) + 1))
    if peak > supply and out is not None:
        print(f"sma-hil simulate: warning: the profile reaches {peak:g} V, above the supply "
              f"pwm.V_supply_V {supply:g} V: a PWM stage delivers at most its supply (duty 1), "
              f"so {supply:g} V is simulated there", file=out, flush=True)
    return stepper.simulate(model.Params.from_config(cfg), voltage, duration, dt)


def read_log(path: str | Path) -> reader.Log:
    """A run's log, every topic as numpy columns (:class:`sma_hil.log.reader.Log`)."""
    return reader.read_log(path)


def review(path: str | Path) -> dict[str, Any]:
    """The figures of ``sma-hil review --json`` for the log at ``path`` (docs/LOG.md)."""
    return summary(path)
