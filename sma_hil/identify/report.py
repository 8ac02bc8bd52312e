"""The identification's report: the table the command prints, the configuration file it
writes (the fitted plant, not the log's bus nor its run) and the plot of the fit."""

from __future__ import annotations

import datetime as _dt
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__, config
from .fit import Fit
from .problem import PARAMETERS, Problem
from .records import Record


def table(f: Fit) -> str:
    """The fit as plain text (the command's output)."""
    lines = [f"{'parameter':<10} {'configured':>12} {'fitted':>12} {'std':>10} "
             f"{'95 % interval':>27}  unit"]
    for i, n in enumerate(f.names):
        lines.append(f"{n:<10} {f.nominal[i]:>12.6g} {f.value[i]:>12.6g} {f.std[i]:>10.3g} "
                     f"[{f.low[i]:>12.6g}, {f.high[i]:>12.6g}]  {PARAMETERS[n].unit}")
    lines.append(f"residual {f.rms_counts:.3f} counts RMS over {f.samples} samples (the "
                 f"encoder's quantisation alone: {f.quantisation_rms_counts:.3f}); residual "
                 f"correlation length {f.correlation_length_samples} samples")
    lines.append("scaled Jacobian's singular values: "
                 + ", ".join(f"{s:.3g}" for s in f.singular_values))
    for k, s in enumerate(f.starts):
        lines.append(f"start {k + 1}: cost {s.cost:.6g} counts^2, {s.evaluations} evaluations, "
                     f"{s.seconds:.1f} s")
    if f.polish is not None:
        lines.append(f"polish (the logs' own model): cost {f.polish.cost:.6g} counts^2, "
                     f"{f.polish.evaluations} evaluations, {f.polish.seconds:.1f} s")
    lines.extend(f"note: {w}" for w in f.notes)
    lines.extend(f"warning: {w}" for w in f.warnings)
    return "\n".join(lines)


def fitted_config(f: Fit, records: Sequence[Record]) -> config.Config:
    """The first log's configuration with the fitted values. What described the
    identification run rather than the plant goes back to the defaults: the [loop] input
    keys, the emulator's faults and the bus (a log taken over ``/dev/pts/N`` would name a pty
    gone with its emulator; the rig's bus is the user's, the embedded rig by default)."""
    groups: dict[str, dict[str, Any]] = {}
    for n, v in zip(f.names, f.value.tolist(), strict=True):
        p = PARAMETERS[n]
        groups.setdefault(p.table, {})[p.key] = v
    d = config.Loop()
    groups["loop"] = {"profile": d.profile, "controller": d.controller,
                      "reference": d.reference, "duration_s": d.duration_s,
                      "lockstep": d.lockstep}
    groups["emulator"] = {"faults": config.Emulator().faults}
    groups["bus"] = config.to_dict(config.Config())["bus"]
    return records[0].cfg.replace(**groups)


def config_text(f: Fit, records: Sequence[Record], when: _dt.datetime) -> str:
    """The configuration file: :func:`fitted_config`, preceded by a comment block of the
    fit's provenance."""
    cfg = fitted_config(f, records)
    head = [f"# sma-hil identify ({__version__}), {when.strftime('%Y-%m-%d %H:%M:%S UTC')}",
            "# logs:"]
    head += [f"#   {r.path.name}  sha256 {r.sha256}  {len(r.seq)} samples, "
             f"{r.duration_s:.1f} s" for r in records]
    head.append(f"# residual {f.rms_counts:.3f} counts RMS (quantisation alone "
                f"{f.quantisation_rms_counts:.3f}); {len(f.starts)} starts, best cost "
                f"{min(s.cost for s in f.starts):.6g} counts^2")
    head.append("# fitted (95 % interval), the rest as the first log's configuration but for "
                "its run's input, faults and bus:")
    for i, n in enumerate(f.names):
        p = PARAMETERS[n]
        head.append(f"#   {p.table}.{p.key} = {f.value[i]:.6g}  [{f.low[i]:.6g}, "
                    f"{f.high[i]:.6g}]  (was {f.nominal[i]:.6g})")
    head.extend(f"# note: {w}" for w in f.notes)
    head.extend(f"# warning: {w}" for w in f.warnings)
    head.append("# [bus] is the default, the embedded rig: name your rig's with -i/-c/-b or "
                "your own [bus] table")
    head.append("")
    return "\n".join(head) + config.dumps(cfg)


def plot(f: Fit, records: Sequence[Record], path: Path) -> None:
    """The measured and fitted angle of each log and the residual in counts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    problem = Problem(records, f.names)
    u = np.linalg.solve(problem.T, f.value) - problem.z0
    angles = problem.angles(u / problem.scale)
    fig, axes = plt.subplots(2, len(records), figsize=(9 * len(records), 6), squeeze=False,
                             sharex="col")
    for k, (rec, a) in enumerate(zip(records, angles, strict=True)):
        t = rec.seq * rec.dt_s
        axes[0, k].plot(t, rec.theta_rad, lw=0.8, label="encoder")
        axes[0, k].plot(t, a, lw=0.8, label="fitted model")
        axes[0, k].set_ylabel("theta (rad)")
        axes[0, k].set_title(rec.path.name)
        axes[0, k].legend()
        axes[1, k].plot(t, (a - rec.theta_rad) / rec.rad_per_count, lw=0.5)
        axes[1, k].set_ylabel("model - encoder (counts)")
        axes[1, k].set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
