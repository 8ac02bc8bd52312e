"""Re-create the experiments of Elahinia et al. (2004), figures 4 to 12, with both filters.

Truth is the plant model (sma_hil.plant.model.step). Each experiment runs in two series of
measurements: ``encoder``, the angle in whole counts as the rig's encoder gives it (plus
Gaussian noise where an experiment adds noise), and ``paper``, the paper's own conditions: the
angle with Gaussian noise of the same variance and no quantisation. Both estimators run on the
same measurements. Figure 12 also runs a truth driven by process noise above the filters' Q.
Writes PNG figures and DIR/results.md: per figure, the paper's trend, the reproduced trend in
each series and why they differ where they do, and a table of RMS errors. Seeded.

    python tools/paper/reproduce.py --out DIR [--seed N]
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

from sma_hil import config, estimation, outputs
from sma_hil.control import profiles
from sma_hil.plant import model

KINDS = ("paper", "coupled")
STATES = ("theta_rad", "omega_rad_s", "sigma_MPa", "temp_C")
LABELS = (r"$\theta$ (rad)", r"$\dot\theta$ (rad/s)", r"$\sigma$ (MPa)", r"$T$ (°C)")
STYLE = {"truth": {"color": "black", "lw": 1.2},
         "paper": {"color": "tab:red", "lw": 0.8, "ls": "--"},
         "coupled": {"color": "tab:blue", "lw": 0.8}}
SWITCHING = "switching-step"
SINUSOID = "sinusoid:amplitude=10,omega=0.5"
DT = 0.001


SERIES = ("encoder", "paper")
SERIES_TEXT = {"encoder": "with encoder counts",
               "paper": "in the paper's conditions (no quantisation)"}


@dataclass
class Case:
    """One experiment in one series: the truth and each filter's snapshots (n x 10) and
    rejections."""

    experiment: str
    variant: str
    series: str
    truth: estimation.Truth
    out: dict[str, np.ndarray]
    rejected: dict[str, int]
    x0: dict[str, np.ndarray]

    def rms(self, kind: str, start: int = 0) -> np.ndarray:
        err = self.out[kind][start:, :4] - self.truth.x[start:]
        return np.sqrt(np.mean(err ** 2, axis=0))

    def error(self, kind: str) -> np.ndarray:
        return self.out[kind][:, :4] - self.truth.x


def run_case(experiment: str, variant: str, series: str, cfg: config.Config,
             voltage: Callable[[float], float], duration_s: float, rng: np.random.Generator, *,
             dt_s: float = DT, extra_noise_rad: float = 0.0,
             truth_cfg: config.Config | None = None,
             disturbance: tuple[float, float] | None = None) -> Case:
    """Simulate the truth (with ``truth_cfg``'s plant, default ``cfg``'s) and run both filters.

    ``encoder``: whole counts plus ``extra_noise_rad`` of Gaussian noise; ``paper``: no
    quantisation, Gaussian noise of the quantisation's variance plus the extra's.
    """
    quantised = series == "encoder"
    count = 2 * math.pi / cfg.encoder.counts_per_rev
    noise = extra_noise_rad if quantised else math.hypot(count / math.sqrt(12), extra_noise_rad)
    truth = estimation.simulate_truth(truth_cfg or cfg, voltage, duration_s, dt_s,
                                      quantise=quantised, sigma_v_rad=noise,
                                      disturbance=disturbance, rng=rng)
    out, rejected, x0 = {}, {}, {}
    for kind in KINDS:
        est = estimation.make_estimator(cfg, dt_s, kind)
        x0[kind] = est.x
        out[kind] = estimation.run_estimator(est, truth.volts, truth.z_rad)
        rejected[kind] = est.rejected
    return Case(experiment, variant, series, truth, out, rejected, x0)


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
    """Estimation errors e_x = x_hat - x: one column per filter and one row per state and
    case (small multiples, so no case hides another), each row's axes shared by both filters
    and labelled with its RMS."""
    rows = [(i, c, label) for i in states for c, label in zip(cases, labels, strict=True)]
    fig, axes = plt.subplots(len(rows), 2, figsize=(11, 1.6 * len(rows) + 1.2), sharex=True,
                             squeeze=False)
    for r, (i, case, label) in enumerate(rows):
        t = case.truth.t_s
        keep = slice(None) if window_s is None else t <= window_s
        for col, kind in enumerate(KINDS):
            ax = axes[r, col]
            ax.plot(t[keep], case.error(kind)[keep, i], lw=0.6, color=STYLE[kind]["color"])
            ax.axhline(0.0, color="grey", lw=0.5)
            ax.text(0.01, 0.85, f"{label}: RMS {case.rms(kind)[i]:.3g}", transform=ax.transAxes,
                    fontsize=7)
            if col == 0:
                ax.set_ylabel(f"e {LABELS[i]}", fontsize=8)
        lims = [axes[r, c].get_ylim() for c in (0, 1)]
        lo, hi = min(x[0] for x in lims), max(x[1] for x in lims)
        for c in (0, 1):
            axes[r, c].set_ylim(lo, hi)
    for col, kind in enumerate(KINDS):
        axes[0, col].set_title(f"{kind} EKF")
        axes[-1, col].set_xlabel("time (s)")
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


def _direction(values: list[float]) -> str:
    """How a sweep's figures move: rises, falls, or neither."""
    steps = np.diff(values)
    if np.all(steps > 0):
        return "rises"
    if np.all(steps < 0):
        return "falls"
    return "is not monotone"


def _sweep(cases: list[Case], state: int) -> tuple[str, dict[str, str]]:
    """One line per filter for a sweep of one series: the RMS of ``state`` across it and how
    it moves; returns the line and each filter's direction."""
    parts, moves = [], {}
    for kind in KINDS:
        values = [float(c.rms(kind)[state]) for c in cases]
        moves[kind] = _direction(values)
        gated = sum(c.rejected[kind] for c in cases)
        parts.append(f"{kind} {' -> '.join(f'{v:.3g}' for v in values)} ({moves[kind]})"
                     + (f", {gated} samples gated" if gated else ""))
    return "; ".join(parts), moves


def _motion_changes(case: Case, threshold_rad_s: float = 0.05) -> np.ndarray:
    """Times (s) at which the true arm starts or stops moving."""
    moving = np.abs(case.truth.x[:, 1]) > threshold_rad_s
    return case.truth.t_s[1:][moving[1:] != moving[:-1]]


def _peaks_near_motion(case: Case, kind: str, state: int, window_s: float = 0.5) -> float:
    """Share of the filter's largest 1 % errors of ``state`` within ``window_s`` of a time the
    arm starts or stops."""
    err = np.abs(case.error(kind)[:, state])
    top = case.truth.t_s[err >= np.percentile(err, 99)]
    changes = _motion_changes(case)
    if not len(changes):
        return 0.0
    return float(np.mean([np.min(np.abs(changes - t)) <= window_s for t in top]))


def _table(cases: list[Case]) -> list[str]:
    lines = ["| experiment | series | variant | filter | theta_rad | omega_rad_s | sigma_MPa "
             "| temp_C | rejected |", "|---|---|---|---|---|---|---|---|---|"]
    for case in cases:
        for kind in KINDS:
            r = case.rms(kind)
            lines.append(f"| {case.experiment} | {case.series} | {case.variant} | {kind} | "
                         f"{r[0]:.3g} | {r[1]:.3g} | {r[2]:.3g} | {r[3]:.3g} | "
                         f"{case.rejected[kind]} |")
    return lines


def _results(sections: list[tuple[str, list[str]]], cases: list[Case], seed: int) -> str:
    lines = ["# Reproducing Elahinia et al. (2004), figures 4-12, with both filters", "",
             f"Seed {seed}. Truth: the plant model (`sma_hil.plant.model.step`). Two series of "
             "measurements: `encoder`, whole counts of the rig's 8000-count encoder (plus "
             "Gaussian noise where an experiment adds it), and `paper`, the paper's own "
             "conditions: the angle with Gaussian noise of the quantisation's variance "
             "(one count / sqrt(12)) and no counts. Filters: the shipped configuration unless "
             "stated. RMS over the whole run.", ""]
    for title, body in sections:
        lines += [f"## {title}", "", *body, ""]
    return "\n".join(lines + ["## All figures", "", *_table(cases), ""])


def _experiments(out: Path, rng: np.random.Generator,
                 step: Callable[[str], None]) -> tuple[list[tuple[str, list[str]]], list[Case]]:
    """Every experiment, its figures written to ``out``; the results' sections and cases."""
    cfg = config.Config()
    p = model.Params.from_config(cfg)
    count_rad = 2 * math.pi / cfg.encoder.counts_per_rev
    quantisation_rad = count_rad / math.sqrt(12)
    cases: list[Case] = []
    sections: list[tuple[str, list[str]]] = []

    def volts(spec: str) -> Callable[[float], float]:
        return profiles.voltage_profile(spec)


    step("figure 4")
    fig4 = run_case("fig 4 open loop", "7 V for 40 s, then 0 V", "encoder", cfg,
                    volts("switching-step:high=7,low=7,t_high=40,t_low=40"), 70.0, rng)
    cases.append(fig4)
    _figure4(fig4, out / "fig04_open_loop.png")
    theta = fig4.truth.x[:, 0]
    rise = int(np.flatnonzero(theta > cfg.plant.theta0_rad + 0.05)[0]) * DT
    sections.append(("Figure 4: the model's response to a constant 7 V", [
        "The paper: the arm starts to rise after some seconds of heating, settles, and returns "
        "when the voltage is cut.",
        f"Reproduced: the arm starts to rise at {rise:.1f} s, reaches "
        f"{theta[int(40 / DT)]:.3f} rad at 40 s and is back at {theta[-1]:.3f} rad at 70 s "
        "(the arm's figures, not legible in the paper, were chosen so; docs/MODEL.md)."]))

    step("figures 5-6")
    body = ["The paper: every state is estimated with bounded error; the errors spike where the "
            "arm starts or stops."]
    shares: list[float] = []
    for series in SERIES:
        c = run_case("figs 5-6 switching step", SWITCHING, series, cfg, volts(SWITCHING), 30.0,
                     rng)
        cases.append(c)
        near = {kind: _peaks_near_motion(c, kind, 1) for kind in KINDS}
        shares.append(near["paper"])
        r = {kind: c.rms(kind) for kind in KINDS}
        body.append(
            f"Reproduced {SERIES_TEXT[series]}: velocity RMS paper {r['paper'][1]:.3g}, "
            f"coupled {r['coupled'][1]:.3g} rad/s; stress RMS paper {r['paper'][2]:.3g}, "
            f"coupled {r['coupled'][2]:.3g} MPa; of the largest 1 % velocity errors, "
            f"{100 * near['paper']:.0f} % (paper) and {100 * near['coupled']:.0f} % (coupled) "
            "lie within 0.5 s of a start or stop of the arm.")
        if series == "encoder":
            _states_figure(c, "Figure 5: switching step input, estimates against the model",
                           out / "fig05_switching_states.png")
            _errors_figure([c], ["switching step"], "Figure 6: estimation errors, switching "
                           "step", out / "fig06_switching_errors.png")
    share = dict(zip(SERIES, shares, strict=True))
    body.append("Why: the paper's filter takes velocity and stress from differences of its last "
                "angle estimates, so measurement noise enters them divided by dt and dt^2. "
                + ("With whole counts the reading does not move while the arm rests, so its "
                   "large errors gather where the arm moves, most of all where it starts or "
                   "stops (the paper's picture); Gaussian noise of the same variance is there "
                   "all the time and spreads them over the run. "
                   if share["encoder"] > share["paper"] else
                   "The share of its large errors at starts and stops does not grow with whole "
                   "counts here. ")
                + "The coupled filter predicts with the arm's dynamics; its large errors are "
                "where its model is least certain.")
    sections.append(("Figures 5-6: switching step", body))

    step("figures 7-8")
    body = ["The paper: the states are tracked through a sinusoidal input, and the estimated "
            "stress-strain loop follows the model's hysteresis."]
    for series in SERIES:
        c = run_case("figs 7-8 sinusoid", SINUSOID, series, cfg, volts(SINUSOID), 40.0, rng)
        cases.append(c)
        r = {kind: c.rms(kind) for kind in KINDS}
        body.append(f"Reproduced {SERIES_TEXT[series]}: stress RMS paper "
                    f"{r['paper'][2]:.3g}, coupled {r['coupled'][2]:.3g} MPa; temperature RMS "
                    f"paper {r['paper'][3]:.3g}, coupled {r['coupled'][3]:.3g} degC.")
        if series == "encoder":
            _states_figure(c, "Figure 7: sinusoidal input (10 V, 0.5 rad/s)",
                           out / "fig07_sinusoid_states.png")
            _figure8(c, p, out / "fig08_sigma_eps.png")
    body.append("Why: the coupled filter's stress is the model's, on the hysteresis branch it "
                "carries, so its loop lies on the model's; the paper's stress is whatever the "
                "arm's dynamics need for an acceleration differenced twice from the angle, a "
                "cloud around the loop whose width is the angle noise over dt^2.")
    sections.append(("Figures 7-8: sinusoidal input and the stress-strain loop", body))

    step("figure 9")
    body = ["The paper: a larger sample time gives a larger error."]
    directions: dict[str, dict[str, str]] = {}
    for series in SERIES:
        sweep = [run_case("fig 9 sample time", f"dt {dt:g} s", series, cfg,
                          volts("constant:volts=7"), 20.0, rng, dt_s=dt)
                 for dt in (0.001, 0.005, 0.01)]
        cases += sweep
        line, moves = _sweep(sweep, 1)
        body.append(f"Reproduced {SERIES_TEXT[series]}, velocity RMS (rad/s) at dt 1, 5, "
                    f"10 ms: {line}.")
        directions[series] = moves
        _errors_figure(sweep, [c.variant for c in sweep], f"Figure 9: sample time, constant "
                       f"7 V, {SERIES_TEXT[series]}", out / f"fig09_sample_time_{series}.png",
                       states=(0, 1))
    paper_falls = all(directions[x]["paper"] == "falls" for x in SERIES)
    coupled_rises = all(directions[x]["coupled"] == "rises" for x in SERIES)
    body.append("Why: two effects pull against each other. A filter's model is discretised at "
                "dt, so its error grows with dt (the paper's trend); and a velocity taken as a "
                "difference of measured angles carries their noise divided by dt, which falls "
                "as dt grows. "
                + ("The paper's filter is such a difference, and the second effect wins for it "
                   "in both series: the trend is not the quantisation's doing. "
                   if paper_falls else
                   "For the paper's filter, a difference of angles, the two effects balance "
                   "differently in the two series. ")
                + ("The coupled filter, whose velocity comes from its model, shows the paper's "
                   "trend in both."
                   if coupled_rises else
                   "The coupled filter's velocity comes from its model; its trend is in the "
                   "table."))
    sections.append(("Figure 9: sample time", body))

    step("figure 10")
    body = ["The paper: from a wrong initial state the filter converges within five steps at "
            "dt = 1 ms (angle and velocity)."]
    error = {"x0_error_theta_rad": 0.05, "x0_error_omega_rad_s": 0.5, "x0_error_temp_C": 5.0}
    for series in SERIES:
        seed10 = int(rng.integers(2 ** 32))
        exact = run_case("fig 10 initial state", "same as the model", series, cfg,
                         volts("constant:volts=7"), 15.0, np.random.default_rng(seed10))
        wrong = run_case("fig 10 initial state", "theta +0.05 rad, omega +0.5 rad/s, T +5 degC",
                         series, cfg.replace(estimator=error), volts("constant:volts=7"), 15.0,
                         np.random.default_rng(seed10))
        cases += [exact, wrong]
        steps = {kind: _steps_to_converge(exact, wrong, kind, count_rad) for kind in KINDS}
        body.append(f"Reproduced {SERIES_TEXT[series]}: the angle is within one count and "
                    "the velocity within 0.05 rad/s of the right-start estimate after "
                    + ", ".join(f"{steps[k]} steps ({k})" for k in KINDS) + ".")
        if series == "encoder":
            _figure10(exact, wrong, out / "fig10_initial_state.png", window_s=0.02)
    body.append("Why: both filters take the first measured angle almost whole (P0 is wide), "
                "and their velocities follow from the next angles; the paper's filter's "
                "velocity is a difference of two estimates, so it needs two steps by "
                "construction. The coupled filter's temperature, which the paper does not "
                "discuss here, converges as the wire transforms.")
    sections.append(("Figure 10: wrong initial state", body))

    step("figure 11")
    body = ["The paper: larger measurement noise, larger error."]
    for series in SERIES:
        sweep = []
        for sigma_v in (quantisation_rad, 1e-3, 3e-3):
            noisy = cfg.replace(estimator={"sigma_v_rad": sigma_v})
            extra = math.sqrt(max(sigma_v ** 2 - quantisation_rad ** 2, 0.0))
            sweep.append(run_case("fig 11 measurement noise", f"sigma_v {sigma_v:.3g} rad",
                                  series, noisy, volts(SWITCHING), 30.0, rng,
                                  extra_noise_rad=extra))
        cases += sweep
        line, _ = _sweep(sweep, 0)
        body.append(f"Reproduced {SERIES_TEXT[series]}, angle RMS (rad): {line}.")
        _errors_figure(sweep, [c.variant for c in sweep], "Figure 11: measurement noise (R = "
                       f"sigma_v^2), switching step, {SERIES_TEXT[series]}",
                       out / f"fig11_measurement_noise_{series}.png", states=(0,))
    body.append("Why it agrees: each filter's R is set to the noise it gets, so more noise is "
                "less information. The coupled filter's angle error grows more slowly: its "
                "model carries the angle between samples.")
    sections.append(("Figure 11: measurement noise", body))

    step("figure 12")
    body = ["The paper: larger process noise, more trust in the encoder, smaller error. It "
            "does not say how its truth was made."]
    sigma_v = 1e-3
    extra = math.sqrt(sigma_v ** 2 - quantisation_rad ** 2)
    e = cfg.estimator
    budget = (e.q_temp_C2_per_s, e.q_omega_rad2_per_s3)
    above = (10 * budget[0], 10 * budget[1])
    for truth_name, disturbance in (("a deterministic truth", None),
                                    ("a truth driven by heat and torque noise of the coupled "
                                     "filter's error budget", budget),
                                    ("a truth driven by ten times that", above)):
        for series in SERIES:
            sweep = []
            for scale in (0.01, 1.0, 100.0):
                scaled = cfg.replace(estimator={
                    "sigma_v_rad": sigma_v, "paper_q": e.paper_q * scale,
                    "q_theta_rad2_per_s": e.q_theta_rad2_per_s * scale,
                    "q_omega_rad2_per_s3": e.q_omega_rad2_per_s3 * scale,
                    "q_temp_C2_per_s": e.q_temp_C2_per_s * scale})
                sweep.append(run_case("fig 12 process noise", f"Q x {scale:g}", series, scaled,
                                      volts(SWITCHING), 30.0, rng, extra_noise_rad=extra,
                                      disturbance=disturbance))
            cases += sweep
            line, _ = _sweep(sweep, 0)
            body.append(f"Reproduced, {truth_name}, {SERIES_TEXT[series]}: angle RMS (rad) at "
                        f"Q x 0.01, 1, 100: {line}.")
            if series == "encoder" and disturbance is above:
                _errors_figure(sweep, [c.variant for c in sweep],
                               f"Figure 12: process noise, sigma_v = {sigma_v:g} rad, truth "
                               "driven by process noise above the filters' Q",
                               out / "fig12_process_noise.png", states=(0,))
    body.append("Why, and what the paper leaves out: a filter's Q is what it believes of the "
                "truth's process noise. Where the truth has none, a larger Q only trusts the "
                "noisy encoder more, and the error grows; the paper's trend appears only where "
                "the truth's process noise exceeds the filter's Q, so that a larger Q brings "
                "the filter closer to the truth (the coupled filter's error is smallest at "
                "the Q that matches the truth's noise). The paper's filter does not show it at "
                "all: its velocity and stress are differences whatever Q is, so Q mostly "
                "weights its angle toward the measurement.")
    sections.append(("Figure 12: process noise", body))

    step("beyond the paper")
    body = ["Two experiments the paper did not run (the full matrix: docs/estimation-matrix.md)."]
    for variant, c_cfg, truth_cfg in (
            ("T +15 degC", cfg.replace(estimator={"x0_error_temp_C": 15.0}), None),
            ("true h0 16, filters 20 W/m^2/degC", cfg, cfg.replace(heat={"h0_W_per_m2_C": 16.0})),
            ("true h0 24, filters 20 W/m^2/degC", cfg,
             cfg.replace(heat={"h0_W_per_m2_C": 24.0}))):
        c = run_case("beyond the paper", variant, "encoder", c_cfg, volts(SWITCHING), 30.0, rng,
                     truth_cfg=truth_cfg)
        cases.append(c)
        body.append(f"{variant}: temperature RMS paper {c.rms('paper')[3]:.3g}, coupled "
                    f"{c.rms('coupled')[3]:.3g} degC.")
    body.append("Why: the paper's filter runs the heat equation open loop, exact only while "
                "the model and the start are; the coupled filter corrects its temperature from "
                "the angle, strongly while the wire transforms, and learns h0.")
    sections.append(("Beyond the paper: a wrong initial temperature, a mis-set h0", body))
    return sections, cases


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output directory (created)")
    ap.add_argument("--seed", type=int, default=2004)
    args = ap.parse_args()
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"paper/reproduce.py: cannot create {out}: {exc.strerror}", file=sys.stderr)
        return 2
    rng = np.random.default_rng(args.seed)
    done = [0]
    with outputs.progress(8, "experiments") as report:

        def step(name: str) -> None:
            report(done[0])
            done[0] += 1
            if not sys.stderr.isatty():
                print(f"{name} ...", file=sys.stderr)

        sections, cases = _experiments(out, rng, step)
    (out / "results.md").write_text(_results(sections, cases, args.seed), encoding="utf-8")
    print(f"wrote {len(list(out.glob('fig*.png')))} figures and results.md to {out}",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
