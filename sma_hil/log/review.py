"""``sma-hil review``: read a run's MCAP log and summarise it.

    sma-hil review FILE.mcap            the summary as a table
    sma-hil review FILE.mcap --json     the same figures as one JSON object (docs/LOG.md)
    sma-hil review FILE.mcap --plot FILE.png   and a multi-panel figure (:mod:`sma_hil.log.plot`)

:func:`sma_hil.log.reader.read_log` reads the log (every chunk's CRC checked). A truncated
file (a crashed or killed run) is read up to its last complete chunk, and the command line
prints a one-line warning and exits 0; a file that is not a readable sma-hil log is one line
and exit code 2.

The summary's figures (:func:`summarize`):

- ``duration_s``: log time of the last message minus that of the first, s;
- ``cycles``: /loop/timing messages; for a log without a control loop (``simulate``), the
  /rig/command samples; ``deadline_misses``: timing messages with ``deadline_miss`` true;
  ``late_arrivals``: those of them with ``late_arrival`` true (the rig's frame came late; the
  others are host misses, the host answered late); null in a log of a format before 4;
- ``latency_us``: percentiles (linear interpolation) and maximum of the finite latencies;
- ``frames``: /can/frames messages per direction (null when the recorder had CAN frames off),
  and ``rejected``: events of kind ``frame_rejected`` (the loop logs one per rejected frame);
- ``rms_error``: root mean square of estimate minus truth over the samples present on both
  /ekf/state and /plant/truth (paired by ``seq``, the first message of a seq on each should
  one repeat; non-finite values skipped);
- ``nis``: over the samples the estimator used (NIS at or below its gate; a gated sample is
  a rejected glitch, not evidence of the filter's consistency): the mean NIS and the fraction
  inside ``band``, the two-sided 95 % chi-square interval of 1 dof (a consistent filter has a
  mean of 1 and 95 % inside), and ``accepted``, the count;
- ``tracking``: the closed loop's reference minus the measured angle of the command's
  sample (its first /rig/encoder message), RMS and largest, rad; null in open loop;
- ``trip``: the safety trip's cause, log time from the start (s) and detail (null without);
- ``stop``: the ``stop`` event's message: how the run ended, the signal that stopped it
  included ("run stopped after 3732 cycles by SIGINT; 0 V sent"; null without one);
- ``version``, ``bus``: of the run (its metadata);
- ``events``: count per kind.

A figure that the log cannot give (no truth, no estimator, no loop) is null; the keys are
always present. The figures are computed by :class:`sma_hil.log.summary.Figures`, the same
accumulator the recorder's writer keeps as it writes (a run's own summary); its sums are
exact, so both give the same figures to the bit.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .reader import Log, Series, read_log
from .schema import STATES
from .summary import Figures, chi2_quantile, gate_of


def paired(log: Log) -> tuple[Series, Series, np.ndarray, np.ndarray] | None:
    """(ekf, truth, i, j): indices such that ekf seq[i] == truth seq[j], or None when the log
    has no estimate or no truth."""
    ekf, truth = log.series["/ekf/state"], log.series["/plant/truth"]
    if not len(ekf) or not len(truth):
        return None
    _, i, j = np.intersect1d(ekf["seq"], truth["seq"], assume_unique=False,
                             return_indices=True)
    return (ekf, truth, i, j) if len(i) else None


def summarize(log: Log) -> dict[str, Any]:
    """The review summary (docs/LOG.md) as a JSON-ready dict (see the module docstring):
    :class:`~sma_hil.log.summary.Figures` fed the whole log's columns."""
    meta = log.metadata
    figures = Figures(version=meta.get("version"), bus=meta.get("bus"),
                      gate=gate_of(meta.get("config", "")), can_frames=log.frames_recorded)
    if log.messages:
        figures.span(log.start_ns, log.end_ns)
    s = log.series
    timing, enc, cmd = s["/loop/timing"], s["/rig/encoder"], s["/rig/command"]
    ekf, truth = s["/ekf/state"], s["/plant/truth"]
    # a log of a format before 4 has no late_arrival: it cannot tell its misses apart
    told = int(meta.get("log_format", "1")) >= 4
    figures.timing(timing["latency_us"], int(np.count_nonzero(timing["deadline_miss"])),
                   int(np.count_nonzero(timing["late_arrival"])) if told else None)
    figures.encoder(enc["seq"], enc["theta_rad"])
    figures.command(cmd["seq"], cmd["reference_rad"])
    figures.ekf(ekf["seq"], np.column_stack([ekf[name] for name in STATES]), ekf["nis"])
    figures.truth(truth["seq"], np.column_stack([truth[name] for name in STATES]))
    figures.frames(log.frames["rx"], log.frames["tx"])
    for e in log.events:
        figures.event(e.log_time_ns, e.kind, e.message)
    out = figures.summary()
    assert out is not None, "a whole log fed at once is always followed"
    return out


def summary(path: str | Path) -> dict[str, Any]:
    """:func:`summarize` of :func:`read_log` (``path``)."""
    return summarize(read_log(path))


def _fmt(x: float | int | None, unit: str = "", spec: str = ".4g") -> str:
    if x is None:
        return "-"
    text = str(x) if isinstance(x, int) else format(x, spec)
    return f"{text} {unit}".rstrip()


def misses_text(misses: int | None, late: int | None) -> str:
    """The deadline misses and whose they were: host misses (the host answered late) and late
    arrivals (the rig's frame came late)."""
    if not misses:
        return _fmt(misses)
    if late is None:
        return f"{misses} (this log's format cannot tell host misses from late arrivals)"
    return (f"{misses}: {misses - late} host misses (the host answered late), {late} late "
            "arrivals (the rig's frame came late)")


def nis_verdict(mean: float | None, accepted: int | None) -> str:
    """Whether a filter's mean NIS over ``accepted`` samples is consistent with 1, and which
    way it is off: the two-sided 95 % bounds of the mean of that many chi-square(1) samples
    (Bar-Shalom's average NIS test; taken as independent, so the bounds are, if anything, too
    narrow for a filter's correlated samples). Below them the filter is conservative (its
    variance larger than its innovations), above them overconfident."""
    if mean is None or not accepted:
        return "no samples to judge"
    lo, hi = (chi2_quantile(p, accepted) / accepted for p in (0.025, 0.975))
    bounds = f"the 95 % bounds [{lo:.3g}, {hi:.3g}] for {accepted} samples"
    if mean < lo:
        return f"conservative: below {bounds}; the variance is larger than the innovations"
    if mean > hi:
        return f"overconfident: above {bounds}; the variance is smaller than the innovations"
    return f"consistent: within {bounds}"


def table(figures: dict[str, Any], name: str) -> Any:
    """The summary as a rich Table (the same figures as the JSON), titled with ``name`` (the
    log's file name); ``figures`` as :func:`summarize` or the recorder
    (:attr:`sma_hil.log.recorder.Recorder.figures`) gives them."""
    from rich.table import Table

    table = Table(title=f"sma-hil review: {name}", show_header=False, title_justify="left")
    table.add_column("figure", style="bold")
    table.add_column("value")
    version, bus = figures["version"], figures["bus"]
    table.add_row("version / bus", f"{'?' if version is None else version} / "
                                   f"{'?' if bus is None else bus}")
    table.add_row("duration", _fmt(figures["duration_s"], "s", ".3f"))
    table.add_row("cycles", _fmt(figures["cycles"]))
    table.add_row("deadline misses", misses_text(figures["deadline_misses"],
                                                 figures.get("late_arrivals")))
    lat = figures["latency_us"]
    table.add_row("latency p50 / p99 / p99.9 / max",
                  " / ".join(_fmt(lat[k], spec=".1f") for k in ("p50", "p99", "p999", "max"))
                  + (" us" if lat["max"] is not None else "  (no /loop/timing)"))
    fr = figures["frames"]
    table.add_row("frames rx / tx / rejected",
                  " / ".join(_fmt(fr[k]) for k in ("rx", "tx", "rejected")))
    rms = figures["rms_error"]
    if all(v is None for v in rms.values()):
        table.add_row("RMS error", "- (needs /ekf/state and /plant/truth)")
    else:
        units = {"theta_rad": "rad", "omega_rad_s": "rad/s", "sigma_MPa": "MPa",
                 "temp_C": "degC"}
        for name in STATES:
            table.add_row(f"RMS error {name.split('_')[0]}", _fmt(rms[name], units[name]))
    nis = figures["nis"]
    lo, hi = nis["band"]
    table.add_row(f"NIS of used samples: mean / inside [{lo:.3g}, {hi:.3g}]",
                  f"{_fmt(nis['mean'], spec='.3f')} / "
                  + ("-" if nis["within_95"] is None else f"{100 * nis['within_95']:.1f} %")
                  + f" ({nis_verdict(nis['mean'], nis['accepted'])})")
    track = figures["tracking"]
    if track is not None:
        table.add_row("tracking error RMS / max", f"{track['rms_rad']:.4g} / "
                                                  f"{track['max_abs_rad']:.4g} rad")
    if figures.get("stop") is not None:
        table.add_row("stop", figures["stop"])
    trip = figures["trip"]
    table.add_row("trip", "none" if trip is None else
                  f"{trip['cause']} at {trip['time_s']:.3f} s: {trip['detail']}")
    events = figures["events"]
    table.add_row("events", ", ".join(f"{k} {n}" for k, n in events.items()) or "none")
    return table
