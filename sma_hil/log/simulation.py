"""A simulation (:func:`sma_hil.api.simulate`'s rows) written as CSV or as an sma-hil log."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import TextIO

import numpy as np

from .. import config
from ..errors import InputError
from ..plant import model
from .recorder import Recorder


def write_csv(fh: TextIO, rows: np.ndarray) -> None:
    """The rows as CSV on ``fh``: a header of :data:`sma_hil.plant.model.SIM_COLUMNS`, ten
    significant digits."""
    writer = csv.writer(fh, lineterminator="\n")
    writer.writerow(model.SIM_COLUMNS)
    writer.writerows([f"{v:.10g}" for v in row] for row in rows.tolist())


def write_csv_file(path: Path, rows: np.ndarray) -> None:
    """The rows as a CSV file at ``path`` (:func:`write_csv`)."""
    try:
        with path.open("w", newline="", encoding="utf-8") as fh:
            write_csv(fh, rows)
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror}") from None


def write_mcap(path: Path, cfg: config.Config, rows: np.ndarray, spec: str) -> None:
    """The simulation as an sma-hil log: /plant/truth and /rig/command per sample, log time
    t_s on a synthetic clock, seq the sample index."""
    p = model.Params.from_config(cfg)
    t_ns = round(rows[0, 0] * 1e9)
    with Recorder(path, config_toml=config.dumps(cfg), bus="none (offline simulation)",
                  can_frames=False, blocking=True) as rec:
        rec.event(t_ns, "info", "start", f"simulate {spec}")
        for k, (t, v, th, om, sig, temp, xi, eps) in enumerate(rows.tolist()):
            t_ns = round(t * 1e9)
            rec.command(t_ns, k, model.volts_to_duty(p, v), v)
            rec.truth(t_ns, k, th, om, sig, temp, xi, eps)
        rec.event(t_ns, "info", "stop", f"simulate: {len(rows)} samples")
    if rec.stats.error is not None:
        raise InputError(f"cannot write {path}: {rec.stats.error}")
