"""What the angle alone identifies, under which input (docs/IDENTIFY.md's evidence).

For each input, a lockstep log of the emulated rig with the perturbed truth
(tools/identify/perturbed.py); at the truth, the Jacobian of the encoder residual (counts)
over each candidate parameter (forward differences of 1e-3 of its scale, the fit's own model
and steps), then what :func:`sma_hil.identify.fit.fit` would report there: the singular values of
the Jacobian in the parameters' scales, each parameter's 95 % half-width (the sandwich
covariance over the residuals, which at the truth are the encoder's quantisation error), and
the pairs correlated beyond 0.95.

    tools/identify/evidence.py [--rate 200] [--params h0,h2,...] [--inputs ident,...]
"""

from __future__ import annotations

import argparse
import io
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
from perturbed import PERTURBED

from sma_hil import config
from sma_hil.identify import problem, records, uncertainty

INPUTS = {"ident": ("ident", 60.0), "switching-step": ("switching-step", 30.0),
          "constant 7 V": ("constant:volts=7", 40.0), "sinusoid": ("sinusoid", 40.0),
          "constant 4 V (no transformation)": ("constant:volts=4", 30.0)}
CANDIDATES = ("h0", "h2", "A_s", "A_f", "M_s", "M_f", "k_s", "T_inf", "C_A", "C_M", "eps_L")


def evidence(rec: records.Record, names: tuple[str, ...], truth: config.Config) -> str:
    """The Jacobian's figures at the truth for ``names`` from ``rec``, as markdown lines."""
    pr = problem.Problem([rec], names)
    want = np.array([float(getattr(getattr(truth, problem.PARAMETERS[n].table),
                                   problem.PARAMETERS[n].key)) for n in names])
    u = (np.linalg.solve(pr.T, want) - pr.z0) / pr.scale
    r = pr.residuals(u)
    h = 1e-3
    jac = np.column_stack([(pr.residuals(u + h * e) - r) / h
                           for e in np.eye(len(names))])
    c = uncertainty.covariance(pr, jac, r)
    std, corr, sv = c.std, c.corr, c.singular_values
    lines = [f"residual at the truth {math.sqrt(np.mean(r * r)):.3f} counts RMS; singular "
             "values " + ", ".join(f"{s:.3g}" for s in sv)]
    lines.append("| parameter | truth | 95 % half-width | tolerance | identified |")
    lines.append("|---|---|---|---|---|")
    for i, n in enumerate(names):
        p = problem.PARAMETERS[n]
        half = 1.96 * std[i]
        verdict = ("no" if not half <= p.spread_of(want[i]) else
                   "loosely" if half > p.tolerance_of(want[i]) else "yes")
        lines.append(f"| {n} | {want[i]:.4g} | {half:.3g} | {p.tolerance_of(want[i]):.3g} | "
                     f"{verdict} |")
    pairs = [f"{names[i]}-{names[j]} {corr[i, j]:+.3f}" for i in range(len(names))
             for j in range(i + 1, len(names)) if abs(corr[i, j]) > uncertainty.CORRELATION_WARN]
    lines.append("correlated beyond 0.95: " + (", ".join(pairs) or "none"))
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=200.0, help="the logs' sample rate (Hz)")
    ap.add_argument("--params", default=",".join(CANDIDATES))
    ap.add_argument("--inputs", default=",".join(INPUTS))
    args = ap.parse_args()
    names = problem.parse_params(args.params)
    cfg = config.Config().replace(loop={"rate_Hz": args.rate})
    truth = cfg.replace(**PERTURBED)
    with tempfile.TemporaryDirectory() as tmp:
        for label in args.inputs.split(","):
            profile, duration = INPUTS[label]
            path = records.emulated_log(cfg, truth, Path(tmp) / "e.mcap", profile=profile,
                                         duration_s=duration, force=True, out=io.StringIO())
            rec = records.load_record(path)
            ex = records.excitation(rec)
            print(f"### {label} ({profile}, {duration:g} s at {args.rate:g} Hz)\n")
            print(f"rise {ex.rise_rad:.3f} rad, fall {ex.fall_rad:.3f} rad; "
                  f"identify's check: {records.check_excitation([rec], names) or 'passes'}\n")
            print(evidence(rec, names, truth) + "\n", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
