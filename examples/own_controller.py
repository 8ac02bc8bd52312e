"""Bring your own controller: any object with ``output(t_s, theta_rad, omega_rad_s) -> volts``.

    python examples/own_controller.py [DIR]

A bang-bang controller with a dead band holds the arm near 0.25 rad: full heating below the
band, none above it. The loop calls it once a cycle with the estimator's angle and rate; the
safety supervisor still clamps what it asks to [0, V_max] and trips on the rig's limits, so a
controller under development cannot hurt the wire.
"""

from __future__ import annotations

import sys
from pathlib import Path

import sma_hil


class BangBang(sma_hil.Controller):
    """``high_V`` below ``target_rad - band_rad``, 0 V above ``target_rad + band_rad``, the
    previous output in between."""

    name = "bang-bang"

    def __init__(self, target_rad: float, band_rad: float, high_V: float) -> None:
        self.target_rad, self.band_rad, self.high_V = target_rad, band_rad, high_V
        self.volts = 0.0

    def reset(self) -> None:
        self.volts = 0.0

    def reference(self, t_s: float) -> float:
        return self.target_rad

    def output(self, t_s: float, theta_rad: float, omega_rad_s: float) -> float:
        if theta_rad < self.target_rad - self.band_rad:
            self.volts = self.high_V
        elif theta_rad > self.target_rad + self.band_rad:
            self.volts = 0.0
        return self.volts


out_dir = Path(sys.argv[1] if len(sys.argv) > 1 else "runs")
out_dir.mkdir(parents=True, exist_ok=True)
controller = BangBang(target_rad=0.25, band_rad=0.01, high_V=8.0)
outcome = sma_hil.run(controller=controller, duration_s=20.0, lockstep=True,
                      log=out_dir / "bang-bang.mcap", force=True)
log = sma_hil.read_log(outcome.log_path)
enc = log.series["/rig/encoder"]
held = enc["theta_rad"][enc["seq"] >= 10_000]            # from 10 s on
print(f"bang-bang: {outcome.reason}; from 10 s the arm stays in "
      f"[{held.min():.3f}, {held.max():.3f}] rad around {controller.target_rad} rad")
sys.exit(outcome.exit_code)
