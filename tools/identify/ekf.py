"""The coupled EKF on an identified configuration against the same filter on the true
parameters and on the paper's (docs/IDENTIFY.md).

Each input is a lockstep run on the emulated rig whose plant has the perturbed truth
(tools/identify/perturbed.py), the coupled filter configured three ways: the file
``sma-hil identify --out`` wrote, the truth's own parameters, and the shipped (the paper's)
ones. Prints the review's temperature RMS (degC) of each and the ratios.

    tools/identify/ekf.py RIG.toml [--rate 1000]
"""

from __future__ import annotations

import argparse
import io
import sys
import tempfile
from pathlib import Path

from perturbed import PERTURBED

from sma_hil import config
from sma_hil.identify import records
from sma_hil.log import review

#: label -> (profile, PID reference, duration s): inputs the identification did not see.
INPUTS = {"switching-step": ("switching-step", None, 30.0),
          "constant 7 V": ("constant:volts=7", None, 40.0),
          "sinusoid": ("sinusoid", None, 40.0),
          "PID step 0.3 rad": ("", "step:theta=0.3,t=1", 30.0)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("identified", type=Path)
    ap.add_argument("--rate", type=float, default=1000.0)
    args = ap.parse_args()
    loop = {"rate_Hz": args.rate}
    base = config.Config().replace(loop=loop)
    truth = base.replace(**PERTURBED)
    cfgs = {"identified": config.load(args.identified).replace(loop=loop), "true": truth,
            "paper": base}
    print("| input | T RMS identified | T RMS true parameters | T RMS paper's | identified / "
          "true | paper's / true |")
    print("|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for label, (profile, reference, duration) in INPUTS.items():
            rms = {}
            for name, cfg in cfgs.items():
                log = records.emulated_log(cfg, truth, Path(tmp) / f"{name}.mcap",
                                            profile=profile or "ident", reference=reference,
                                            duration_s=duration, force=True, out=io.StringIO())
                rms[name] = review.summary(log)["rms_error"]["temp_C"]
            print(f"| {label} | {rms['identified']:.3f} | {rms['true']:.3f} | "
                  f"{rms['paper']:.3f} | {rms['identified'] / rms['true']:.2f} | "
                  f"{rms['paper'] / rms['true']:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
