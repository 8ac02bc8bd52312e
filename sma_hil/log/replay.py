"""``sma-hil replay``: re-run an estimator offline over a log's commands and encoder samples.

The online loop's estimator calls are rebuilt from the log alone: for every cycle (each
/rig/encoder message, in order) the missing samples since the last one are predict-only steps,
then one predict with the voltage commanded in the previous cycle and the update with the logged
angle, exactly as :mod:`sma_hil.runtime.loop` makes them. With the estimator and configuration
of the run (the log's ``sma_hil`` metadata) the replay reproduces the online estimates to the
bit; with another (``--estimator``) it shows what that one would have made of the same data. The
comparison: the largest difference from the online estimate per state, and the RMS error against
the truth where the log has it. ``--out`` writes a log with the replayed /ekf/state beside the
run's encoder, command and truth messages, for ``sma-hil review``. Nothing here prints: the
command shows :func:`table` of :func:`replay`'s result.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import config, estimation, outputs
from ..errors import InputError
from .reader import Log
from .recorder import Recorder
from .schema import STATES


@dataclass
class ReplayResult:
    """Replayed estimates, one row per cycle, and how they compare."""

    kind: str
    seq: np.ndarray
    log_time_ns: np.ndarray
    snapshots: np.ndarray          # (cycles, 10): the estimator's snapshot() after each cycle
    max_diff_online: dict[str, float] | None
    rms_replay: dict[str, float] | None
    rms_online: dict[str, float] | None
    cycles_per_s: float


def _config_of(log: Log) -> config.Config:
    text = log.metadata.get("config")
    if not text:
        raise InputError(f"replay: {log.path}: the log carries no configuration")
    try:
        return config.loads(text, drop_retired=True)
    except config.ConfigError as exc:
        raise InputError(f"replay: {log.path}: its configuration does not load: {exc}") from None


def replay(log: Log, kind: str | None = None, progress: bool = False) -> ReplayResult:
    """Re-run the estimator (the log's, or ``kind``) over ``log``'s cycles."""
    cfg = _config_of(log)
    dt = 1.0 / cfg.loop.rate_Hz
    enc, cmd = log.series["/rig/encoder"], log.series["/rig/command"]
    if len(enc) == 0:
        raise InputError(f"replay: {log.path}: no /rig/encoder samples to replay")
    volts_of: dict[int, float] = {}
    for s, v in zip(cmd["seq"].tolist(), cmd["voltage_V"].tolist(), strict=True):
        volts_of.setdefault(s, v)
    est = estimation.make_estimator(cfg, dt, kind)
    drive = estimation.Driver(est)
    seqs, thetas = enc["seq"].tolist(), enc["theta_rad"].tolist()
    out = np.empty((len(seqs), 10))
    t0 = time.perf_counter()
    with outputs.progress(len(seqs), "replaying", show=progress) as report:
        for i, (seq, theta) in enumerate(zip(seqs, thetas, strict=True)):
            drive.correct(seq, theta)
            out[i] = est.snapshot()
            drive.predict(volts_of.get(seq, 0.0))
            if i % 2000 == 0:
                report(i)
    elapsed = time.perf_counter() - t0
    seq_arr = np.asarray(seqs, dtype=np.int64)
    online = log.series["/ekf/state"]
    max_diff = None
    if len(online):
        pos = {s: j for j, s in enumerate(online["seq"].tolist())}
        rows = [(i, pos[s]) for i, s in enumerate(seqs) if s in pos]
        if rows:
            a, b = np.array(rows).T
            max_diff = {name: float(np.nanmax(np.abs(out[a, k] - online[name][b])))
                        for k, name in enumerate(STATES)}
    rms_replay = rms_online = None
    truth = log.series["/plant/truth"]
    if len(truth):
        tpos = {s: j for j, s in enumerate(truth["seq"].tolist())}
        rows = [(i, tpos[s]) for i, s in enumerate(seqs) if s in tpos]
        if rows:
            a, b = np.array(rows).T
            rms_replay = {name: float(np.sqrt(np.nanmean((out[a, k] - truth[name][b]) ** 2)))
                          for k, name in enumerate(STATES)}
            if len(online):
                opos = {s: j for j, s in enumerate(online["seq"].tolist())}
                both = [(opos[s], tpos[s]) for s in seqs if s in opos and s in tpos]
                c, d = np.array(both).T
                rms_online = {name: float(np.sqrt(np.nanmean((online[name][c]
                                                              - truth[name][d]) ** 2)))
                              for name in STATES}
    return ReplayResult(est.name, seq_arr, enc.log_time_ns, out, max_diff, rms_replay,
                        rms_online, len(seqs) / elapsed if elapsed > 0 else math.inf)


def _out_path(out_path: str | Path) -> Path:
    path = Path(out_path)
    if path.suffix.lower() != ".mcap":
        raise InputError(f"replay: --out must end in .mcap (got {out_path})")
    return path


def write(result: ReplayResult, log: Log, out_path: str | Path) -> None:
    """A log with the replayed estimates and the run's encoder, command and truth (written
    whole or not at all: :func:`sma_hil.outputs.atomic`)."""
    with outputs.atomic(_out_path(out_path)) as path:
        _write(result, log, path, out_path)


def _write(result: ReplayResult, log: Log, path: Path, out_path: str | Path) -> None:
    cfg = _config_of(log)
    rec = Recorder(path, config_toml=config.dumps(cfg.replace(estimator={"kind": result.kind})),
                   bus=f"replay of {log.path.name}: {log.metadata.get('bus', '')}",
                   blocking=True)
    rec.start()
    try:
        enc = log.series["/rig/encoder"]
        for t, s, c, th, r in zip(enc.log_time_ns.tolist(), enc["seq"].tolist(),
                                  enc["counts"].tolist(), enc["theta_rad"].tolist(),
                                  enc["rig_time_us"].tolist(), strict=True):
            rec.encoder(t, s, c, th, r)
        cmd = log.series["/rig/command"]
        for t, s, d, v, r in zip(cmd.log_time_ns.tolist(), cmd["seq"].tolist(),
                                 cmd["duty"].tolist(), cmd["voltage_V"].tolist(),
                                 cmd["reference_rad"].tolist(), strict=True):
            rec.command(t, s, d, v, r)
        truth = log.series["/plant/truth"]
        names = ("theta_rad", "omega_rad_s", "sigma_MPa", "temp_C", "xi", "strain")
        for i, (t, s) in enumerate(zip(truth.log_time_ns.tolist(), truth["seq"].tolist(),
                                       strict=True)):
            rec.truth(t, s, *(float(truth[n][i]) for n in names))
        for t, s, snap in zip(result.log_time_ns.tolist(), result.seq.tolist(),
                              result.snapshots.tolist(), strict=True):
            rec.ekf(t, s, tuple(snap))
        rec.event(int(result.log_time_ns[0]), "info", "replay",
                  f"{result.kind} estimator replayed over {len(result.seq)} cycles")
    finally:
        stats = rec.close()
    if stats.error:
        raise InputError(f"replay: cannot write {out_path}: {stats.error}")


def table(result: ReplayResult, log: Log) -> Any:
    """The comparison as a rich Table, titled with the log's file name, the estimator replayed
    and the run's own."""
    from rich.table import Table

    online_kind = _config_of(log).estimator.kind
    out = Table(title=f"sma-hil replay: {log.path.name}, {result.kind} estimator "
                      f"(online: {online_kind}), {len(result.seq)} cycles at "
                      f"{result.cycles_per_s:,.0f} cycles/s")
    out.add_column("state")
    out.add_column("max |replay - online|", justify="right")
    out.add_column("RMS replay vs truth", justify="right")
    out.add_column("RMS online vs truth", justify="right")
    for name in STATES:
        cells = [(d or {}).get(name) for d in (result.max_diff_online, result.rms_replay,
                                               result.rms_online)]
        out.add_row(name, *("-" if c is None else f"{c:.4g}" for c in cells))
    return out


def check_out(out_path: str | Path, log_path: str | Path, force: bool = False) -> None:
    """Bad output is bad input (:class:`InputError`), found before any work: ``out_path`` must
    end in .mcap, may exist only with ``force``, and is never the log ``log_path``."""
    outputs.check(_out_path(out_path), "--out", force=force, inputs=(log_path,))
