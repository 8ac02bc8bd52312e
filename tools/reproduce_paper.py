"""Re-create the experiments of Elahinia et al. (2004), figures 4 to 12, with both filters.

Truth is the plant model (sma_hil.model.step) with the angle measured like the encoder (whole
counts) plus, where an experiment says so, Gaussian noise; both estimators run on the same
measurements. Writes PNG figures in the paper's layout and DIR/results.md, a table of RMS error
per state per experiment for both filters (spec/model.md section 6), plus two experiments the
paper did not run (a wrong initial temperature, a mis-set convection coefficient). Seeded.

    python tools/reproduce_paper.py --out DIR [--seed N]
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from sma_hil import config, ekf, model, profiles  # noqa: E402

KINDS = ("paper", "coupled")
STATES = ("theta_rad", "omega_rad_s", "sigma_MPa", "temp_C")
LABELS = (r"$\theta$ (rad)", r"$\dot\theta$ (rad/s)", r"$\sigma$ (MPa)", r"$T$ (°C)")
STYLE = {"truth": {"color": "black", "lw": 1.2},
         "paper": {"color": "tab:red", "lw": 0.8, "ls": "--"},
         "coupled": {"color": "tab:blue", "lw": 0.8}}
SWITCHING = "switching-step"
SINUSOID = "sinusoid:amplitude=10,omega=0.5"
DT = 0.001


@dataclass
class Case:
    """One experiment: the truth and each filter's snapshots (n x 10) and rejections."""

    experiment: str
    variant: str
    truth: ekf.Truth
    out: dict[str, np.ndarray]
    rejected: dict[str, int]
    x0: dict[str, np.ndarray]

    def rms(self, kind: str, start: int = 0) -> np.ndarray:
        err = self.out[kind][start:, :4] - self.truth.x[start:]
        return np.sqrt(np.mean(err ** 2, axis=0))

    def error(self, kind: str) -> np.ndarray:
        return self.out[kind][:, :4] - self.truth.x


def run_case(experiment: str, variant: str, cfg: config.Config, voltage: Callable[[float], float],
             duration_s: float, rng: np.random.Generator, *, dt_s: float = DT,
             extra_noise_rad: float = 0.0, truth_cfg: config.Config | None = None) -> Case:
    """Simulate the truth (with ``truth_cfg``'s plant, default ``cfg``'s) and run both filters."""
    truth = ekf.simulate_truth(truth_cfg or cfg, voltage, duration_s, dt_s,
                               sigma_v_rad=extra_noise_rad, rng=rng)
    out, rejected, x0 = {}, {}, {}
    for kind in KINDS:
        est = ekf.make_estimator(cfg, dt_s, kind)
        x0[kind] = est.x
        out[kind] = ekf.run_estimator(est, truth.volts, truth.z_rad)
        rejected[kind] = est.rejected
    return Case(experiment, variant, truth, out, rejected, x0)


def _states_figure(case: Case, title: str, path: Path) -> None:
    """Estimates against truth, one panel per state; axes clipped to the truth's range."""
    fig, axes = plt.subplots(5, 1, figsize=(8, 10), sharex=True)
    t = case.truth.t_s
    axes[0].plot(t, case.truth.volts, color="black", lw=1)
    axes[0].set_ylabel("V (V)")
    for i, ax in enumerate(axes[1:]):
        truth = case.truth.x[:, i]
        ax.plot(t, truth, label="model (truth)", **STYLE["truth"])
        for kind in KINDS:
            ax.plot(t, case.out[kind][:, i], label=f"{kind} EKF", **STYLE[kind])
        lo, hi = truth.min(), truth.max()
        pad = 0.3 * (hi - lo) + 1e-3 * max(1.0, abs(hi))
        ax.set_ylim(lo - pad, hi + pad)
        ax.set_ylabel(LABELS[i])
    axes[1].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(f"{title}\n(axes clipped to the truth's range; errors in full on the next "
                 "figure)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _errors_figure(cases: list[Case], labels: list[str], title: str, path: Path,
                   states: tuple[int, ...] = (0, 1, 2, 3), window_s: float | None = None) -> None:
    """Estimation errors e_x = x_hat - x, one row per state, one column per filter."""
    fig, axes = plt.subplots(len(states), 2, figsize=(11, 2.2 * len(states) + 1),
                             sharex=True, squeeze=False)
    for col, kind in enumerate(KINDS):
        for row, i in enumerate(states):
            ax = axes[row, col]
            for case, label in zip(cases, labels, strict=True):
                t = case.truth.t_s
                keep = slice(None) if window_s is None else t <= window_s
                ax.plot(t[keep], case.error(kind)[keep, i], lw=0.7, label=label)
            ax.set_ylabel(f"e {LABELS[i]}")
            ax.axhline(0.0, color="grey", lw=0.5)
        axes[0, col].set_title(f"{kind} EKF")
        axes[-1, col].set_xlabel("time (s)")
    if len(cases) > 1:
        axes[0, 0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _figure4(case: Case, path: Path) -> None:
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    axes[0].plot(case.truth.t_s, case.truth.volts, color="black")
    axes[0].set_ylabel("V (V)")
    axes[1].plot(case.truth.t_s, case.truth.x[:, 0], color="black", label="model")
    axes[1].set_ylabel(LABELS[0])
    axes[1].set_xlabel("time (s)")
    fig.suptitle("Figure 4: open-loop angle response at a constant 7 V, cut at 40 s", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _figure8(case: Case, p: model.Params, path: Path) -> None:
    """Stress against strain: each filter's estimate beside the model's loop."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 5), squeeze=False)
    truth_strain = np.array([model.strain(p, th) for th in case.truth.x[:, 0]])
    lo, hi = case.truth.x[:, 2].min(), case.truth.x[:, 2].max()
    for ax, kind in zip(axes[0], KINDS, strict=True):
        strain = np.array([model.strain(p, th) for th in case.out[kind][:, 0]])
        ax.scatter(strain, case.out[kind][:, 2], s=1, alpha=0.15, color=STYLE[kind]["color"],
                   label=f"{kind} EKF", rasterized=True)
        ax.plot(truth_strain, case.truth.x[:, 2], label="model (truth)", **STYLE["truth"])
        ax.set_ylim(lo - 0.3 * (hi - lo), hi + 0.3 * (hi - lo))
        ax.set_xlabel(r"$\varepsilon$ (m/m)")
        ax.set_ylabel(LABELS[2])
        ax.set_title(f"{kind} EKF", fontsize=10)
        ax.legend(fontsize=8, markerscale=8)
    fig.suptitle("Figure 8: stress-strain hysteresis, sinusoidal input (stress axis clipped to "
                 "the model's range)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _figure10(exact: Case, wrong: Case, path: Path, window_s: float) -> None:
    fig, axes = plt.subplots(3, 2, figsize=(11, 8), squeeze=False)
    for col, kind in enumerate(KINDS):
        for row, i in enumerate((0, 1, 3)):
            ax = axes[row, col]
            short = i != 3  # angle and velocity over the first samples, in ms
            t = exact.truth.t_s * (1e3 if short else 1.0)
            keep = exact.truth.t_s <= window_s if short else slice(None)
            ax.plot(t[keep], exact.truth.x[keep, i], label="model (truth)", **STYLE["truth"])
            for case, color, ls, label in ((exact, "tab:green", "-", "same"),
                                           (wrong, "tab:orange", "--", "wrong")):
                # the initial estimate at t = 0, then the estimate after each sample's update
                ax.plot(np.r_[0.0, t[keep]], np.r_[case.x0[kind][i], case.out[kind][keep, i]],
                        color=color, ls=ls, lw=0.8, marker="." if i != 3 else None, ms=3,
                        label=f"EKF, {label} initial state")
            ax.set_ylabel(LABELS[i])
            if i == 1:
                lo, hi = exact.truth.x[keep, 1].min(), exact.truth.x[keep, 1].max()
                ax.set_ylim(lo - 0.8, hi + 0.8)
        axes[0, col].set_title(f"{kind} EKF")
        axes[0, col].legend(fontsize=7)
        axes[0, col].set_xlabel("time (ms)")
        axes[1, col].set_xlabel("time (ms)")
        axes[2, col].set_xlabel("time (s)")
    fig.suptitle("Figure 10: wrong initial state, constant 7 V", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _steps_to_converge(exact: Case, wrong: Case, kind: str, count_rad: float,
                       window_s: float = 1.0) -> int:
    """Samples until the wrong-start estimate joins the right-start one for the rest of the
    window: angle within a count, velocity within 0.05 rad/s (the initial estimate is step 0,
    the estimate after the first sample's update step 1)."""
    n = int(round(window_s / DT))
    diff = wrong.out[kind][:n, :2] - exact.out[kind][:n, :2]
    ok = (np.abs(diff[:, 0]) < count_rad) & (np.abs(diff[:, 1]) < 0.05)
    bad = np.flatnonzero(~ok)
    return 1 if bad.size == 0 else int(bad[-1]) + 2


def _trend(cases: list[Case], state: int, what: str) -> str:
    """One line: the RMS error of ``state`` across a sweep, per filter."""
    parts = []
    for kind in KINDS:
        values = " -> ".join(f"{c.rms(kind)[state]:.3g}" for c in cases)
        gated = sum(c.rejected[kind] for c in cases)
        parts.append(f"{kind} {values}" + (f" ({gated} samples gated)" if gated else ""))
    variants = " -> ".join(c.variant for c in cases)
    return f"{what} ({variants}): " + "; ".join(parts) + "."


def _results(cases: list[Case], notes: list[str], seed: int) -> str:
    lines = ["# Reproducing Elahinia et al. (2004), figures 4-12, with both filters", "",
             f"Seed {seed}. Truth: `sma_hil.model.step`; measured angle: encoder counts "
             "(8000/rev) plus Gaussian noise where stated. Filters: default configuration "
             "unless stated. RMS over the whole run.", "",
             "| experiment | variant | filter | theta_rad | omega_rad_s | sigma_MPa | temp_C "
             "| rejected |", "|---|---|---|---|---|---|---|---|"]
    for case in cases:
        for kind in KINDS:
            r = case.rms(kind)
            lines.append(f"| {case.experiment} | {case.variant} | {kind} | {r[0]:.3g} | "
                         f"{r[1]:.3g} | {r[2]:.3g} | {r[3]:.3g} | {case.rejected[kind]} |")
    return "\n".join(lines + ["", *notes, ""])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output directory (created)")
    ap.add_argument("--seed", type=int, default=2004)
    args = ap.parse_args()
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"reproduce_paper: cannot create {out}: {exc.strerror}", file=sys.stderr)
        return 2
    rng = np.random.default_rng(args.seed)
    cfg = config.Config()
    p = model.Params.from_config(cfg)
    count_rad = 2 * math.pi / cfg.encoder.counts_per_rev
    quantisation_rad = count_rad / math.sqrt(12)
    cases: list[Case] = []
    notes: list[str] = []

    def volts(spec: str) -> Callable[[float], float]:
        return profiles.voltage_profile(spec)

    print("figure 4 ...", file=sys.stderr)
    fig4 = run_case("fig 4 open loop", "7 V for 40 s, then 0 V", cfg,
                    volts("switching-step:high=7,low=7,t_high=40,t_low=40"), 70.0, rng)
    cases.append(fig4)
    _figure4(fig4, out / "fig04_open_loop.png")
    theta = fig4.truth.x[:, 0]
    rise = int(np.flatnonzero(theta > cfg.plant.theta0_rad + 0.05)[0]) * DT
    notes.append(f"Figure 4: the arm starts to rise at {rise:.1f} s, reaches "
                 f"{theta[int(40 / DT)]:.3f} rad at 40 s and is back at {theta[-1]:.3f} rad "
                 f"at 70 s.")

    print("figures 5-6 ...", file=sys.stderr)
    fig5 = run_case("figs 5-6 switching step", SWITCHING, cfg, volts(SWITCHING), 30.0, rng)
    cases.append(fig5)
    _states_figure(fig5, "Figure 5: switching step input, estimates against the model",
                   out / "fig05_switching_states.png")
    _errors_figure([fig5], ["switching step"], "Figure 6: estimation errors, switching step",
                   out / "fig06_switching_errors.png")

    print("figures 7-8 ...", file=sys.stderr)
    fig7 = run_case("figs 7-8 sinusoid", SINUSOID, cfg, volts(SINUSOID), 40.0, rng)
    cases.append(fig7)
    _states_figure(fig7, "Figure 7: sinusoidal input (10 V, 0.5 rad/s)",
                   out / "fig07_sinusoid_states.png")
    _figure8(fig7, p, out / "fig08_sigma_eps.png")

    print("figure 9 ...", file=sys.stderr)
    fig9 = [run_case("fig 9 sample time", f"dt {dt:g} s", cfg, volts("constant:volts=7"), 20.0,
                     rng, dt_s=dt) for dt in (0.001, 0.005, 0.01)]
    cases += fig9
    notes.append(_trend(fig9, 1, "Figure 9, velocity RMS error (rad/s) against the sample time "
                        "(the paper: larger dt, larger error)"))
    _errors_figure(fig9, [c.variant for c in fig9], "Figure 9: sample time, constant 7 V",
                   out / "fig09_sample_time.png")

    print("figure 10 ...", file=sys.stderr)
    error = {"x0_error_theta_rad": 0.05, "x0_error_omega_rad_s": 0.5, "x0_error_temp_C": 5.0}
    seed10 = int(rng.integers(2 ** 32))
    exact = run_case("fig 10 initial state", "same as the model", cfg, volts("constant:volts=7"),
                     15.0, np.random.default_rng(seed10))
    wrong = run_case("fig 10 initial state", "theta +0.05 rad, omega +0.5 rad/s, T +5 degC",
                     cfg.replace(estimator=error), volts("constant:volts=7"), 15.0,
                     np.random.default_rng(seed10))
    cases += [exact, wrong]
    _figure10(exact, wrong, out / "fig10_initial_state.png", window_s=0.02)
    steps = {kind: _steps_to_converge(exact, wrong, kind, count_rad) for kind in KINDS}
    notes.append("Figure 10 (the paper: within five steps at dt = 1 ms): from the wrong initial "
                 "state the angle is within one count and the velocity within 0.05 rad/s of "
                 "the right-start estimate after " +
                 ", ".join(f"{steps[k]} steps ({k})" for k in KINDS) + ".")

    print("figure 11 ...", file=sys.stderr)
    fig11 = []
    for sigma_v in (quantisation_rad, 1e-3, 3e-3):
        c = cfg.replace(estimator={"sigma_v_rad": sigma_v})
        extra = math.sqrt(max(sigma_v ** 2 - quantisation_rad ** 2, 0.0))
        fig11.append(run_case("fig 11 measurement noise", f"sigma_v {sigma_v:.3g} rad", c,
                              volts(SWITCHING), 30.0, rng, extra_noise_rad=extra))
    cases += fig11
    notes.append(_trend(fig11, 0, "Figure 11, angle RMS error (rad) against the measurement "
                        "noise (the paper: larger noise, larger error)"))
    _errors_figure(fig11, [c.variant for c in fig11],
                   "Figure 11: measurement noise (encoder counts plus Gaussian noise; R = "
                   "sigma_v^2), switching step", out / "fig11_measurement_noise.png",
                   states=(0,))

    print("figure 12 ...", file=sys.stderr)
    fig12 = []
    sigma_v = 1e-3
    extra = math.sqrt(sigma_v ** 2 - quantisation_rad ** 2)
    e = cfg.estimator
    for scale in (0.01, 1.0, 100.0):
        c = cfg.replace(estimator={
            "sigma_v_rad": sigma_v, "paper_q": e.paper_q * scale,
            "q_theta_rad2_per_s": e.q_theta_rad2_per_s * scale,
            "q_omega_rad2_per_s3": e.q_omega_rad2_per_s3 * scale,
            "q_sigma_MPa2_per_s": e.q_sigma_MPa2_per_s * scale,
            "q_temp_C2_per_s": e.q_temp_C2_per_s * scale})
        fig12.append(run_case("fig 12 process noise",
                              f"Q x {scale:g} (paper q {e.paper_q * scale:.3g})", c,
                              volts(SWITCHING), 30.0, rng, extra_noise_rad=extra))
    cases += fig12
    notes.append(_trend(fig12, 0, "Figure 12, angle RMS error (rad) against the process noise "
                        "(the paper: larger process noise, more trust in the encoder, smaller "
                        "error)"))
    notes.append("Figure 12: here the model is the truth, so the paper's filter loses accuracy "
                 "as it trusts the noisy encoder more. The coupled filter's default Q lies "
                 "between an overconfident Q x 0.01, which can gate normal samples (whether it "
                 "does depends on the noise; the count is in the table), and a Q x 100 that "
                 "passes encoder noise into the estimate.")
    _errors_figure(fig12, [c.variant for c in fig12],
                   f"Figure 12: process noise, sigma_v = {sigma_v:g} rad, switching step",
                   out / "fig12_process_noise.png", states=(0,))

    print("beyond the paper ...", file=sys.stderr)
    cases.append(run_case("beyond: wrong initial temperature", "T +15 degC",
                          cfg.replace(estimator={"x0_error_temp_C": 15.0}), volts(SWITCHING),
                          30.0, rng))
    for h0 in (16.0, 24.0):
        cases.append(run_case("beyond: mis-set h0", f"true h0 {h0:g}, filters 20 W/m^2/degC",
                              cfg, volts(SWITCHING), 30.0, rng,
                              truth_cfg=cfg.replace(heat={"h0_W_per_m2_C": h0})))
    notes.append("Figure 9: the paper's filter takes its velocity as a difference of angles over "
                 "dt, so encoder quantisation weighs less at a longer sample time.")
    notes.append("The paper's filter takes velocity and stress from differences of its last "
                 "estimates, so encoder quantisation (one count in 1 ms is 0.79 rad/s) makes "
                 "both noisy; its temperature runs the heat equation open loop (exact here, "
                 "where the model is the truth, until the initial temperature or h0 is wrong).")
    (out / "results.md").write_text(_results(cases, notes, args.seed), encoding="utf-8")
    print(f"wrote {len(list(out.glob('fig*.png')))} figures and results.md to {out}",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
