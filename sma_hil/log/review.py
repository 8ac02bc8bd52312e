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
- ``latency_us``: percentiles (linear interpolation) and maximum of the finite latencies;
- ``frames``: /can/frames messages per direction (null when the recorder had CAN frames off),
  and ``rejected``: events of kind ``frame_rejected`` (the loop logs one per rejected frame);
- ``rms_error``: root mean square of estimate minus truth over the samples present on both
  /ekf/state and /plant/truth (paired by ``seq``; non-finite values skipped);
- ``nis``: over the samples the estimator used (NIS at or below its gate; a gated sample is
  a rejected glitch, not evidence of the filter's consistency): the mean NIS and the fraction
  inside ``band``, the two-sided 95 % chi-square interval of 1 dof (a consistent filter has a
  mean of 1 and 95 % inside), and ``accepted``, the count;
- ``tracking``: the closed loop's reference minus the measured angle (RMS and largest, rad;
  null in open loop);
- ``trip``: the safety trip's cause, log time from the start (s) and detail (null without);
- ``version``, ``bus``: of the run (its metadata);
- ``events``: count per kind.

A figure that the log cannot give (no truth, no estimator, no loop) is null; the keys are
always present.
"""

from __future__ import annotations

import math
import tomllib
from collections import Counter
from pathlib import Path
from statistics import NormalDist
from typing import Any

import numpy as np

from .reader import STATES, Log, Series, read_log

REJECTED_KIND = "frame_rejected"
# two-sided 95 % interval of chi-square with 1 dof: the squares of the normal's 51.25 % and
# 98.75 % quantiles (no scipy import on the command line's path)
NIS_BAND_95 = (NormalDist().inv_cdf(0.5125) ** 2, NormalDist().inv_cdf(0.9875) ** 2)
DEFAULT_GATE = 25.0


def _finite(a: np.ndarray) -> np.ndarray:
    return a[np.isfinite(a)]


def _num(x: Any) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def paired(log: Log) -> tuple[Series, Series, np.ndarray, np.ndarray] | None:
    """(ekf, truth, i, j): indices such that ekf seq[i] == truth seq[j], or None when the log
    has no estimate or no truth."""
    ekf, truth = log.series["/ekf/state"], log.series["/plant/truth"]
    if not len(ekf) or not len(truth):
        return None
    _, i, j = np.intersect1d(ekf["seq"], truth["seq"], assume_unique=False,
                             return_indices=True)
    return (ekf, truth, i, j) if len(i) else None


def _gate(log: Log) -> float:
    """The estimator's innovation gate in the run's configuration (the default where the log
    does not say): samples above it were gated out, not used."""
    try:
        gate = tomllib.loads(log.metadata.get("config", "")).get("estimator", {}).get(
            "gate_chi2", DEFAULT_GATE)
        return float(gate)
    except (tomllib.TOMLDecodeError, TypeError, ValueError):
        return DEFAULT_GATE


def summarize(log: Log) -> dict[str, Any]:
    """The review summary (docs/LOG.md) as a JSON-ready dict (see the module docstring)."""
    timing = log.series["/loop/timing"]
    lat = _finite(timing["latency_us"]) if len(timing) else np.empty(0)
    latency: dict[str, float | None] = dict.fromkeys(("p50", "p99", "p999", "max"))
    if len(lat):
        p50, p99, p999 = np.percentile(lat, [50.0, 99.0, 99.9])
        latency = {"p50": float(p50), "p99": float(p99), "p999": float(p999),
                   "max": float(lat.max())}
    kinds = Counter(e.kind for e in log.events)
    rms: dict[str, float | None] = dict.fromkeys(STATES)
    pairs = paired(log)
    if pairs is not None:
        ekf, truth, i, j = pairs
        for name in STATES:
            err = _finite(ekf[name][i] - truth[name][j])
            rms[name] = float(np.sqrt(np.mean(err * err))) if len(err) else None
    nis_values = _finite(log.series["/ekf/state"]["nis"])
    nis_values = nis_values[nis_values <= _gate(log)]
    lo, hi = NIS_BAND_95
    nis: dict[str, Any] = {"mean": None, "within_95": None, "accepted": len(nis_values),
                           "band": [lo, hi]}
    if len(nis_values):
        nis["mean"] = float(nis_values.mean())
        nis["within_95"] = float(np.mean((nis_values >= lo) & (nis_values <= hi)))
    cycles = len(timing) if len(timing) else len(log.series["/rig/command"])
    recorded = log.frames_recorded
    trip = None
    # trip times count from the run's start (its sample 0), not from the set-up before it
    t0_ns = next((e.log_time_ns for e in log.events if e.kind == "start"), log.start_ns)
    for e in log.events:
        if e.kind == "trip":
            cause, _, detail = e.message.partition(": ")
            trip = {"cause": cause, "time_s": (e.log_time_ns - t0_ns) / 1e9, "detail": detail}
            break
    return {
        "version": log.metadata.get("version"),
        "bus": log.metadata.get("bus"),
        "duration_s": (log.end_ns - log.start_ns) / 1e9,
        "cycles": cycles,
        "deadline_misses": int(timing["deadline_miss"].sum()) if len(timing) else None,
        "latency_us": latency,
        "frames": {"rx": log.frames["rx"] if recorded else None,
                   "tx": log.frames["tx"] if recorded else None,
                   "rejected": kinds.get(REJECTED_KIND, 0)},
        "rms_error": rms,
        "nis": nis,
        "tracking": tracking(log),
        "trip": trip,
        "events": dict(sorted(kinds.items())),
    }


def tracking(log: Log) -> dict[str, float] | None:
    """The closed loop's tracking error, reference minus the measured angle, over the cycles
    with a reference (None in open loop): RMS and largest magnitude, rad."""
    cmd, enc = log.series["/rig/command"], log.series["/rig/encoder"]
    if not len(cmd) or not len(enc):
        return None
    ref = cmd["reference_rad"]
    has = np.isfinite(ref)
    if not has.any():
        return None
    angle = dict(zip(enc["seq"].tolist(), enc["theta_rad"].tolist(), strict=True))
    err = np.array([r - angle[q] for q, r in zip(cmd["seq"][has].tolist(), ref[has].tolist(),
                                                  strict=True) if q in angle])
    err = err[np.isfinite(err)]
    if not len(err):
        return None
    return {"rms_rad": float(np.sqrt(np.mean(err * err))),
            "max_abs_rad": float(np.max(np.abs(err)))}


def summary(path: str | Path) -> dict[str, Any]:
    """:func:`summarize` of :func:`read_log` (``path``)."""
    return summarize(read_log(path))


def _fmt(x: float | int | None, unit: str = "", spec: str = ".4g") -> str:
    if x is None:
        return "-"
    text = str(x) if isinstance(x, int) else format(x, spec)
    return f"{text} {unit}".rstrip()


def render(log: Log, figures: dict[str, Any]) -> Any:
    """The summary as a rich Table (the same figures as the JSON)."""
    from rich.table import Table

    table = Table(title=f"sma-hil review: {log.path.name}", show_header=False,
                  title_justify="left")
    table.add_column("figure", style="bold")
    table.add_column("value")
    table.add_row("version / bus", f"{log.metadata.get('version', '?')} / "
                                   f"{log.metadata.get('bus', '?')}")
    table.add_row("duration", _fmt(figures["duration_s"], "s", ".3f"))
    table.add_row("cycles", _fmt(figures["cycles"]))
    table.add_row("deadline misses", _fmt(figures["deadline_misses"]))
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
                  + " (consistent: 1 / 95 %)")
    track = figures["tracking"]
    if track is not None:
        table.add_row("tracking error RMS / max", f"{track['rms_rad']:.4g} / "
                                                  f"{track['max_abs_rad']:.4g} rad")
    trip = figures["trip"]
    table.add_row("trip", "none" if trip is None else
                  f"{trip['cause']} at {trip['time_s']:.3f} s: {trip['detail']}")
    events = figures["events"]
    table.add_row("events", ", ".join(f"{k} {n}" for k, n in events.items()) or "none")
    return table
