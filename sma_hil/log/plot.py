"""The review figure (``sma-hil review FILE --plot FILE.png``).

One page, read left to right: each state's estimate with its 2-sigma band against truth (and the
encoder angle where there is no truth), the commanded voltage; the estimation errors with the
2-sigma band around zero (or, without truth, the innovation and the NIS against its 95 % band);
the loop latency histogram; the sigma-eps hysteresis loop of the wire (true strain from
/plant/truth; the estimate's loop uses the strain of the estimated angle through the model's
kinematics); the summary figures. Events are marked on every time axis. Long logs are thinned
for drawing (errors as a min-max envelope, so no spike is lost); the figures are computed from
every sample. Drawn with matplotlib's Agg canvas, no display needed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .. import config, outputs
from ..errors import InputError
from ..plant import model
from .reader import Log, Series
from .review import paired
from .schema import STATES
from .summary import NIS_BAND_95

_MAX_POINTS = 4000
_FORMATS = (".png", ".svg", ".pdf")
_LABELS = {"theta_rad": ("arm angle", "rad"), "omega_rad_s": ("angular velocity", "rad/s"),
           "sigma_MPa": ("wire stress", "MPa"), "temp_C": ("wire temperature", "°C")}
_EST, _TRUTH, _ENC, _VOLT = "#1f77b4", "#222222", "#8c8c8c", "#d62728"
_LEVEL_COLOURS = {"info": "#2ca02c", "warning": "#ff7f0e", "error": "#d62728"}


def _stride(n: int) -> slice:
    return slice(None, None, max(1, -(-n // _MAX_POINTS)))


def _envelope(t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, min, max) over buckets of consecutive samples, at most _MAX_POINTS buckets."""
    k = max(1, -(-len(y) // _MAX_POINTS))
    if k == 1:
        return t, y, y
    m = len(y) // k * k
    yb = y[:m].reshape(-1, k)
    with np.errstate(all="ignore"):
        return t[:m:k], np.nanmin(yb, axis=1), np.nanmax(yb, axis=1)


def _seconds(log: Log, s: Series) -> np.ndarray:
    return (s.log_time_ns - log.start_ns) / 1e9


def _params(log: Log) -> model.Params | None:
    try:
        return model.Params.from_config(config.loads(log.metadata.get("config", "")))
    except InputError:
        return None


def _note(ax: Any, text: str) -> None:
    """An empty panel that says why it is empty."""
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center",
            color="#666666", fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])


def _mark_events(log: Log, axes: list[Any], label_ax: Any) -> None:
    if not log.events:
        return
    shown = log.events if len(log.events) <= 400 else log.events[:: -(-len(log.events) // 400)]
    for e in shown:
        t = (e.log_time_ns - log.start_ns) / 1e9
        colour = _LEVEL_COLOURS.get(e.level, "#7f7f7f")
        for ax in axes:
            ax.axvline(t, color=colour, lw=0.8, alpha=0.5, zorder=0)
    first: dict[str, Any] = {}
    for e in log.events:
        first.setdefault(e.kind, e)
    span = max((log.end_ns - log.start_ns) / 1e9, 1e-9)
    last, shift = -np.inf, 0
    for e in list(first.values())[:12]:
        t = (e.log_time_ns - log.start_ns) / 1e9
        shift = shift + 9 if t - last < 0.015 * span else 0    # side by side, not on top
        last = t
        label_ax.annotate(e.kind, (t, 1.0), xycoords=("data", "axes fraction"),
                          xytext=(2 + shift, 2), textcoords="offset points", rotation=90,
                          fontsize=7, va="bottom", color=_LEVEL_COLOURS.get(e.level, "#444"),
                          annotation_clip=False)


def _state_panel(ax: Any, log: Log, name: str, p: model.Params | None) -> None:
    ekf, truth = log.series["/ekf/state"], log.series["/plant/truth"]
    title, unit = _LABELS[name]
    drew = False
    if len(truth):
        sl = _stride(len(truth))
        ax.plot(_seconds(log, truth)[sl], truth[name][sl], color=_TRUTH, lw=0.9, label="truth",
                zorder=3)
        drew = True
    elif name == "theta_rad" and len(log.series["/rig/encoder"]):
        enc = log.series["/rig/encoder"]
        sl = _stride(len(enc))
        ax.plot(_seconds(log, enc)[sl], enc["theta_rad"][sl], color=_ENC, lw=1.0,
                label="encoder")
        drew = True
    if len(ekf):
        i = STATES.index(name)
        sl = _stride(len(ekf))
        t = _seconds(log, ekf)[sl]
        est = ekf[name][sl]
        two_sigma = 2.0 * np.sqrt(np.clip(ekf["var"][sl, i], 0.0, None))
        ax.fill_between(t, est - two_sigma, est + two_sigma, color=_EST, alpha=0.22, lw=0,
                        label="±2σ")
        ax.plot(t, est, color=_EST, lw=1.0, label="estimate")
        drew = True
    cmd = log.series["/rig/command"]
    if name == "theta_rad" and len(cmd) and np.isfinite(cmd["reference_rad"]).any():
        sl = _stride(len(cmd))
        ax.plot(_seconds(log, cmd)[sl], cmd["reference_rad"][sl], color="#222222", lw=0.9,
                ls="--", label="reference", drawstyle="steps-post")
        drew = True
    if name == "temp_C" and p is not None and drew:
        for level, label in ((p.A_s_C, "A_s"), (p.M_s_C, "M_s")):
            ax.axhline(level, color="#999999", lw=0.6, ls=":")
            ax.annotate(label, (0.0, level), xycoords=("axes fraction", "data"),
                        xytext=(2, 1), textcoords="offset points", fontsize=7, color="#777")
    ax.set_ylabel(f"{title}\n[{unit}]", fontsize=9)
    if not drew:
        _note(ax, f"no {name} in this log")
    elif name == "theta_rad":
        ax.legend(loc="upper left", fontsize=8, ncol=3, frameon=False)


def _voltage_panel(ax: Any, log: Log) -> None:
    cmd = log.series["/rig/command"]
    if not len(cmd):
        _note(ax, "no /rig/command")
        return
    sl = _stride(len(cmd))
    ax.plot(_seconds(log, cmd)[sl], cmd["voltage_V"][sl], color=_VOLT, lw=1.0,
            drawstyle="steps-post")
    ax.set_ylabel("command\n[V]", fontsize=9)
    ax.set_xlabel("time [s]")
    enc = log.series["/rig/encoder"]
    has = np.isfinite(cmd["reference_rad"])
    if has.any() and len(enc):
        angle = dict(zip(enc["seq"].tolist(), enc["theta_rad"].tolist(), strict=True))
        t = _seconds(log, cmd)[has]
        err = np.array([r - angle.get(q, np.nan) for q, r in
                        zip(cmd["seq"][has].tolist(), cmd["reference_rad"][has].tolist(),
                            strict=True)])
        twin = ax.twinx()
        sl = _stride(len(t))
        twin.plot(t[sl], err[sl], color="#2ca02c", lw=0.9, label="tracking error")
        twin.axhline(0.0, color="#2ca02c", lw=0.4, ls=":")
        twin.set_ylabel("reference − angle\n[rad]", fontsize=9, color="#2ca02c")
        twin.tick_params(labelsize=8, colors="#2ca02c")


def _error_panels(axes: list[Any], log: Log) -> None:
    pairs = paired(log)
    if pairs is not None:
        ekf, truth, i, j = pairs
        t = _seconds(log, ekf)[i]
        for k, (ax, name) in enumerate(zip(axes, STATES, strict=True)):
            err = ekf[name][i] - truth[name][j]
            band = 2.0 * np.sqrt(np.clip(ekf["var"][i, k], 0.0, None))
            tb, lo, hi = _envelope(t, band)
            ax.fill_between(tb, -hi, hi, color=_EST, alpha=0.18, lw=0, label="±2σ")
            tb, lo, hi = _envelope(t, err)
            ax.fill_between(tb, lo, hi, color="#9467bd", lw=0.6, label="error")
            ax.axhline(0.0, color="#444444", lw=0.5)
            ax.set_ylabel(f"error [{_LABELS[name][1]}]", fontsize=9)
        axes[0].set_title("estimate − truth", fontsize=10)
        axes[0].legend(loc="upper right", fontsize=8, frameon=False, ncol=2)
        return
    ekf = log.series["/ekf/state"]
    if not len(ekf):
        _plant_panels(axes, log)
        return
    t = _seconds(log, ekf)
    tb, lo, hi = _envelope(t, ekf["innovation_rad"])
    axes[0].fill_between(tb, lo, hi, color="#9467bd", lw=0.6)
    axes[0].axhline(0.0, color="#444444", lw=0.5)
    axes[0].set_ylabel("innovation [rad]", fontsize=9)
    axes[0].set_title("no /plant/truth: filter residuals", fontsize=10)
    tb, lo, hi = _envelope(t, ekf["nis"])
    axes[1].fill_between(tb, lo, hi, color="#8c564b", lw=0.6)
    for level in NIS_BAND_95:
        axes[1].axhline(level, color="#444444", lw=0.6, ls="--")
    axes[1].set_yscale("symlog", linthresh=1e-3)
    axes[1].set_ylabel("NIS", fontsize=9)
    _note(axes[2], "state errors need /plant/truth\n(an emulated rig)")
    axes[3].set_visible(False)


def _plant_panels(axes: list[Any], log: Log) -> None:
    """Without an estimator: the plant's hidden variables and the PWM duty."""
    truth, cmd = log.series["/plant/truth"], log.series["/rig/command"]
    axes[0].set_title("no /ekf/state: the plant's hidden variables", fontsize=10)
    panels = [(truth, "xi", 1.0, "martensite\nfraction ξ"),
              (truth, "strain", 100.0, "wire strain\n[%]"), (cmd, "duty", 1.0, "PWM duty")]
    for ax, (s, name, scale, label) in zip(axes, panels, strict=False):
        if not len(s):
            _note(ax, f"no {name} in this log")
            continue
        sl = _stride(len(s))
        ax.plot(_seconds(log, s)[sl], scale * s[name][sl], color=_TRUTH if s is truth else _VOLT,
                lw=1.0, drawstyle="default" if s is truth else "steps-post")
        ax.set_ylabel(label, fontsize=9)
    axes[3].set_visible(False)


def _latency_panel(ax: Any, log: Log, figures: dict[str, Any]) -> None:
    timing = log.series["/loop/timing"]
    lat = timing["latency_us"][np.isfinite(timing["latency_us"])] if len(timing) else \
        np.empty(0)
    ax.set_title("loop latency", fontsize=10)
    if not len(lat):
        _note(ax, "no /loop/timing\n(offline simulation)")
        return
    top = max(float(lat.max()), 1.0)
    bins = np.linspace(0.0, top * 1.02, 80)
    ax.hist(lat, bins=bins, color="#17becf", edgecolor="none")
    ax.set_yscale("log")
    q = figures["latency_us"]
    for key, style in (("p50", ":"), ("p99", "--"), ("p999", "-."), ("max", "-")):
        ax.axvline(q[key], color="#333333", ls=style, lw=0.9, label=f"{key} {q[key]:.0f} µs")
    ax.legend(loc="upper right", fontsize=7, frameon=False)
    late = figures.get("late_arrivals")
    of_them = "" if late is None else f" ({late} late arrivals)"
    ax.set_xlabel(f"frame in to command out [µs]; {figures['deadline_misses']} deadline "
                  f"misses{of_them}", fontsize=9)
    ax.set_ylabel("cycles", fontsize=9)


def _hysteresis_panel(ax: Any, fig: Any, log: Log, p: model.Params | None) -> None:
    truth, ekf = log.series["/plant/truth"], log.series["/ekf/state"]
    ax.set_title("wire stress against strain (hysteresis)", fontsize=10)
    drew = False
    if len(truth):
        sl = _stride(len(truth))
        t = _seconds(log, truth)[sl]
        sc = ax.scatter(100.0 * truth["strain"][sl], truth["sigma_MPa"][sl], c=t, s=3,
                        cmap="viridis", label="truth", rasterized=True, zorder=3)
        fig.colorbar(sc, ax=ax, label="time [s]", fraction=0.05, pad=0.02)
        drew = True
    if len(ekf) and p is not None:
        sl = _stride(len(ekf))
        strain = np.array([model.strain(p, th) for th in ekf["theta_rad"][sl]])
        ax.scatter(100.0 * strain, ekf["sigma_MPa"][sl], color="#ff7f0e", s=1, alpha=0.35,
                   label="estimate (strain of the estimated angle)", zorder=2, rasterized=True)
        drew = True
    if drew:
        ax.set_xlabel("wire strain [%]", fontsize=9)
        ax.set_ylabel("wire stress [MPa]", fontsize=9)
        ax.legend(loc="upper left", fontsize=8, frameon=False, markerscale=4)
    else:
        _note(ax, "no /plant/truth and no usable estimate:\nno stress-strain loop")


def _summary_text(ax: Any, log: Log, figures: dict[str, Any]) -> None:
    ax.axis("off")

    def f(x: Any, spec: str = ".4g") -> str:
        return "-" if x is None else (str(x) if isinstance(x, int) else format(x, spec))

    lat, fr, rms, nis = (figures[k] for k in ("latency_us", "frames", "rms_error", "nis"))
    lines = [
        f"duration        {f(figures['duration_s'], '.3f')} s",
        f"cycles          {f(figures['cycles'])}",
        f"deadline misses {f(figures['deadline_misses'])}",
        f"  late arrivals {f(figures.get('late_arrivals'))}",
        "latency [µs]    " + " / ".join(f(lat[k], ".0f") for k in ("p50", "p99", "p999", "max")),
        "                (p50 / p99 / p99.9 / max)",
        "frames          " + " / ".join(f(fr[k]) for k in ("rx", "tx", "rejected")),
        "                (rx / tx / rejected)",
        "RMS error",
        *(f"  {name:<12}  {f(rms[name])}" for name in STATES),
        f"NIS mean        {f(nis['mean'], '.3f')}",
        "NIS in 95% band " + ("-" if nis["within_95"] is None
                              else f"{100 * nis['within_95']:.1f} %"),
        "events",
        *(f"  {k:<20} {n}" for k, n in list(figures["events"].items())[:10]),
    ]
    ax.text(0.0, 1.0, "\n".join(lines), transform=ax.transAxes, va="top", ha="left",
            family="monospace", fontsize=8.5)


def plot(log: Log, figures: dict[str, Any], out: str | Path) -> Path:
    """Draw the review figure of ``log`` (``figures``: its :func:`~sma_hil.log.review.summarize`)
    into ``out`` (.png, .svg or .pdf); an unwritable path raises InputError."""
    from matplotlib.figure import Figure
    from matplotlib.gridspec import GridSpec

    out = Path(out)
    if out.suffix.lower() not in _FORMATS:
        raise InputError(f"--plot must end in {', '.join(_FORMATS)} (got {out})")
    p = _params(log)
    fig = Figure(figsize=(18, 12), dpi=100, layout="constrained")
    grid = GridSpec(5, 3, figure=fig, width_ratios=[2.3, 1.3, 1.25])
    left = [fig.add_subplot(grid[0, 0])]
    left += [fig.add_subplot(grid[r, 0], sharex=left[0]) for r in range(1, 5)]
    middle = [fig.add_subplot(grid[r, 1], sharex=left[0]) for r in range(4)]
    for name, ax in zip(STATES, left, strict=False):
        _state_panel(ax, log, name, p)
    _voltage_panel(left[4], log)
    _error_panels(middle, log)
    _latency_panel(fig.add_subplot(grid[4, 1]), log, figures)
    _hysteresis_panel(fig.add_subplot(grid[0:3, 2]), fig, log, p)
    _summary_text(fig.add_subplot(grid[3:5, 2]), log, figures)
    _mark_events(log, left + [ax for ax in middle if ax.get_visible()], left[0])
    shown = [ax for ax in middle if ax.get_visible()]
    for ax in left[:4] + shown[:-1]:
        ax.tick_params(labelbottom=False)
    shown[-1].set_xlabel("time [s]")
    for ax in fig.axes:
        ax.grid(True, lw=0.3, alpha=0.5)
        ax.tick_params(labelsize=8)
    meta = log.metadata
    title = (f"{log.path.name}   ·   bus {meta.get('bus', '?')}   ·   sma-hil "
             f"{meta.get('version', '?')}   ·   {figures['duration_s']:.2f} s")
    if log.recovery is not None:
        text = log.recovery.describe()
        title += f"\n{text[0].upper()}{text[1:]}"
    fig.suptitle(title, fontsize=12, color="#b00000" if log.recovery else "black")
    try:
        with outputs.atomic(Path(out)) as tmp:
            fig.savefig(tmp)
    except OSError as exc:
        raise InputError(f"cannot write {out}: {exc.strerror}") from None
    return out
