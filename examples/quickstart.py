"""sma-hil from Python: simulate the plant, run the loop against the emulated rig, read the log.

    python examples/quickstart.py [DIR]      (DIR: where the log goes; default runs/)

The run is in lockstep (as fast as the machine goes, bit-for-bit reproducible), the PID
controller tracks a 0.3 rad step, and the coupled EKF estimates the wire's temperature and
stress from the angle alone; the log holds the truth beside the estimate.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

import sma_hil

out_dir = Path(sys.argv[1] if len(sys.argv) > 1 else "runs")
out_dir.mkdir(parents=True, exist_ok=True)
cfg = sma_hil.Config()                     # the shipped defaults; load_config("rig.toml") else

# The plant alone, offline: 8 V for 20 s (columns: sma_hil.plant.model.SIM_COLUMNS).
rows = sma_hil.simulate(cfg, profile="constant:volts=8", duration_s=20.0)
t, theta, temp = rows[:, 0], rows[:, 2], rows[:, 5]
rise = theta[0] + 0.9 * (theta[-1] - theta[0])
print(f"simulate: at 8 V the arm rises from {theta[0]:.3f} to {theta[-1]:.3f} rad, 90 % of the "
      f"way by {t[np.argmax(theta >= rise)]:.1f} s; the wire ends at {temp[-1]:.1f} degC")

# The loop against the embedded emulated rig: PID on a 0.3 rad step at 1 s, for 12 s.
outcome = sma_hil.run(cfg, controller="pid", reference="step:theta=0.3,t=1", duration_s=12.0,
                      lockstep=True, log=out_dir / "quickstart.mcap", force=True)
print(f"run: {outcome.reason}, exit code {outcome.exit_code}, {outcome.stats.cycles} cycles")

# The log: every topic as numpy columns.
log = sma_hil.read_log(outcome.log_path)
est, truth = log.series["/ekf/state"], log.series["/plant/truth"]
last_s = est["seq"] >= est["seq"][-1] - 1000            # the last second
print(f"log: angle {est['theta_rad'][last_s].mean():.4f} rad over the last second; wire "
      f"{truth['temp_C'][-1]:.1f} degC (estimated {est['temp_C'][-1]:.1f})")

figures = sma_hil.review(outcome.log_path)               # as `sma-hil review --json`
print(f"review: temperature estimate RMS {figures['rms_error']['temp_C']:.3f} degC; "
      f"{figures['cycles']} cycles, {figures['deadline_misses']} late")
sys.exit(outcome.exit_code)
