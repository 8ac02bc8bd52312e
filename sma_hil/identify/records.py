"""The identification's data: from each log the commanded voltage per sample (/rig/command
``duty`` by ``seq``, at the resolution of the PWM_CMD frame that carried it, as effective volts;
a sample without a command holds the one before, as the rig's PWM stage does) and the
encoder's angle (/rig/encoder ``theta_rad`` by ``seq``); what the angle shows of the wire's
transformations (:func:`check_excitation`); and logs of the emulated rig to fit
(:func:`emulated_log`).

A log in which the wire never transforms carries nothing of the transformation temperatures,
and the heat balance only through the thermal stress (a fraction of a count a degree): such a
log is refused before any fit.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np

from .. import config
from ..errors import InputError
from ..plant import model

#: A heating transformation shows as the angle rising this fraction of the full stroke
#: (eps_L l0 / r_p, about 1.34 rad) above its start; a cooling one as its falling back as much.
STROKE_FRACTION = 0.05

@dataclass
class Record:
    """One log's data for the fit: its configuration, sample time (s), the voltage applied
    over each sample k -> k+1 (V), and the encoder's samples (seq, angle in rad)."""

    path: Path
    sha256: str
    cfg: config.Config
    dt_s: float
    volts: np.ndarray
    seq: np.ndarray
    theta_rad: np.ndarray
    #: How much of a damaged log was recovered ("" for a log read whole).
    recovered: str = ""

    @property
    def rad_per_count(self) -> float:
        """One encoder count (rad)."""
        return 2.0 * math.pi / self.cfg.encoder.counts_per_rev

    @property
    def duration_s(self) -> float:
        """From the first encoder sample to the last (s)."""
        return float(self.seq[-1] - self.seq[0]) * self.dt_s


def _applied_volts(cfg: config.Config, duty: np.ndarray) -> np.ndarray:
    """The effective voltage the rig applies over each sample (V): the commanded duty as the
    PWM_CMD frame carries it (the DBC's resolution), held where a sample has no command."""
    from ..rig import protocol

    codec = protocol.load()["PWM_CMD"]
    p = model.Params.from_config(cfg)
    applied: dict[float, float] = {}
    out = np.empty(len(duty))
    held = 0.0
    for k, d in enumerate(duty.tolist()):
        if d == d:
            if d not in applied:
                frame = codec.decode(codec.encode({"duty": min(max(d, 0.0), 1.0), "enable": 1,
                                                   "answers_seq": 0}))
                assert not isinstance(frame, protocol.Rejected), "a frame we encoded"
                applied[d] = model.duty_to_volts(p, float(frame.values["duty"]))
            held = applied[d]
        out[k] = held
    return out


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_record(path: str | Path) -> Record:
    """Read one log for the fit; :class:`InputError` (one line) for a file that is not an
    sma-hil log, carries no configuration, or has no encoder sample or no command."""
    from ..log import reader

    log = reader.read_log(path)
    where = f"identify: {log.path}"
    text = log.metadata.get("config")
    if not text:
        raise InputError(f"{where}: the log carries no configuration")
    try:
        cfg = config.loads(text, drop_retired=True)
    except config.ConfigError as exc:
        raise InputError(f"{where}: its configuration does not load: {exc}") from None
    enc, cmd = log.series["/rig/encoder"], log.series["/rig/command"]
    if len(enc) == 0:
        raise InputError(f"{where}: no /rig/encoder samples: nothing to fit the angle to")
    if len(cmd) == 0:
        raise InputError(f"{where}: no /rig/command messages: the voltage is unknown")
    seq = enc["seq"].astype(np.int64)
    order = np.argsort(seq, kind="stable")
    seq, theta = seq[order], enc["theta_rad"][order]
    keep = np.concatenate(([True], np.diff(seq) > 0))
    seq, theta = seq[keep], theta[keep]
    if seq[0] < 0 or not np.all(np.isfinite(theta)):
        raise InputError(f"{where}: /rig/encoder has negative seqs or non-finite angles")
    n = int(seq[-1]) + 1
    duty = np.full(n, np.nan)
    for k, d in zip(cmd["seq"][::-1].tolist(), cmd["duty"][::-1].tolist(), strict=True):
        if 0 <= k < n and math.isfinite(d):
            duty[k] = d         # reversed: the first command of a seq wins, as on the rig
    volts = _applied_volts(cfg, duty)
    recovered = "" if log.recovery is None else log.recovery.describe()
    return Record(log.path, _sha256(log.path), cfg, 1.0 / cfg.loop.rate_Hz, volts, seq, theta,
                  recovered)


@dataclass(frozen=True)
class Excitation:
    """What a log's angle shows of the transformations: the rise above its first sample and
    the fall back from its highest (rad), against the full stroke eps_L l0 / r_p."""

    rise_rad: float
    fall_rad: float
    full_stroke_rad: float

    @property
    def heated(self) -> bool:
        """The wire transformed on heating (a rise of :data:`STROKE_FRACTION` of the stroke)."""
        return self.rise_rad >= STROKE_FRACTION * self.full_stroke_rad

    @property
    def cooled(self) -> bool:
        """It transformed back on cooling, after the rise."""
        return self.heated and self.fall_rad >= STROKE_FRACTION * self.full_stroke_rad


def excitation(rec: Record) -> Excitation:
    """How far the log's angle shows each transformation (from the encoder alone)."""
    th = rec.theta_rad
    top = int(np.argmax(th))
    stroke = rec.cfg.wire.eps_L * rec.cfg.wire.l0_m / rec.cfg.arm.r_p_m
    return Excitation(float(th[top] - th[0]), float(th[top] - np.min(th[top:])), stroke)


#: Parameters that need a heating transformation in the logs; the rest need a cooling one too.
_NEED_HEATING = frozenset({"h0", "h2", "A_s", "A_f", "k_s", "C_A", "eps_L", "T_inf"})


def check_excitation(records: Sequence[Record], names: Sequence[str]) -> str | None:
    """Why the logs cannot identify ``names`` (None when they can): the wire must transform on
    heating in at least one log, and back on cooling for the cooling transformation's."""
    ex = [excitation(r) for r in records]
    if not any(e.heated for e in ex):
        rise = max(e.rise_rad for e in ex)
        return (f"the wire never transformed: the angle rose at most {rise:.4f} rad "
                f"({rise / records[0].rad_per_count:.0f} counts) above its start, where a "
                f"transformation moves it up to {ex[0].full_stroke_rad:.2f} rad; the log "
                "carries nothing of the transformation temperatures and the heat balance only "
                "through the thermal stress. Log an input that heats the wire through its "
                "transformation and lets it cool: the ident profile (docs/IDENTIFY.md)")
    cooling = [n for n in names if n not in _NEED_HEATING]
    if cooling and not any(e.cooled for e in ex):
        return (f"the wire transformed on heating but never back on cooling, so "
                f"{', '.join(cooling)} are not identified: log 0 V after the heating until the "
                "arm is down again (the ident profile), or leave them out of --params")
    return None




def emulated_log(cfg: config.Config, truth: config.Config, path: str | Path, *,
                 profile: str = "ident", reference: str | None = None,
                 duration_s: float = 60.0, force: bool = False,
                 out: TextIO | None = None) -> Path:
    """A lockstep run's log (``sma-hil run --lockstep --profile P``, or with a ``reference``
    ``--controller pid --reference R``) on the embedded emulated rig, whose plant has
    ``truth``'s parameters while the run (its estimator, the log's configuration) has
    ``cfg``'s (:class:`sma_hil.runtime.session.Run`'s ``rig_cfg``); the run's banner goes to
    ``out`` (None: nowhere). Returns the log's path."""
    from ..runtime import session

    opts = session.RunOptions(lockstep=True, duration_s=duration_s, log=str(path),
                              force=force)
    if reference is None:
        opts.profile, opts.controller = profile, "none"
    else:
        opts.reference, opts.controller = reference, "pid"
    with session.Run(cfg, opts, rig_cfg=truth, out=out) as run:
        outcome = run.execute()
    if outcome.exit_code != 0:
        raise InputError(f"identify: the emulated run ended with exit code "
                         f"{outcome.exit_code} ({outcome.reason})")
    return outcome.log_path
