"""A study's report: DIR/summary.md (means over the seeds, per matrix), DIR/summary.png (box
plots of one figure) and DIR/table.parquet (the table, when pyarrow is importable)."""

from __future__ import annotations

import importlib
import math
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from .. import outputs
from .spec import KEY, SPEC, Study
from .table import TABLE

if TYPE_CHECKING:
    from .runner import Outcome

#: A markdown summary's writer: the study, its rows in the table, how the invocation ended.
Summariser = Callable[[Study, list[dict[str, str]], "Outcome"], str]

#: The report's files in a study's directory.
PARQUET, SUMMARY_MD, SUMMARY_PNG = "table.parquet", "summary.md", "summary.png"
#: Degrees of freedom of the coupled filter's NEES (its four coordinates).
NEES_DOF = 4

def _float(value: str) -> float:
    return float(value) if value else math.nan


def nees_bounds(runs: int) -> tuple[float, float]:
    """The two-sided 95 % chi-square bounds of the mean over ``runs`` runs of a run-averaged
    NEES of :data:`NEES_DOF` degrees of freedom (a consistent filter's lies within)."""
    from scipy.stats import chi2  # type: ignore[import-untyped]

    lo, hi = chi2.ppf([0.025, 0.975], NEES_DOF * runs) / runs
    return float(lo), float(hi)


def _groups(study: Study, rows: list[dict[str, str]]
            ) -> dict[str, tuple[list[str], dict[tuple[str, ...], list[dict[str, str]]]]]:
    """Per matrix: the key columns that vary in it (seed aside) and its rows grouped by them,
    in the study's order."""
    out = {}
    for mname in study.matrices:
        cells = [c for c in study.cells if c.matrix == mname]
        axes = [k for k in KEY[1:-1] if len({c.key()[KEY.index(k)] for c in cells}) > 1]
        groups: dict[tuple[str, ...], list[dict[str, str]]] = defaultdict(list)
        for cell in cells:
            groups.setdefault(tuple(cell.key()[KEY.index(k)] for k in axes), [])
        for r in rows:
            if r["matrix"] == mname:
                groups[tuple(r[k] for k in axes)].append(r)
        out[mname] = (axes, groups)
    return out


def summary_md(study: Study, rows: list[dict[str, str]], outcome: Outcome) -> str:
    """The markdown summary: per matrix, a line per combination of the values that vary in it,
    with the number of runs, the mean over them of each summary figure (``trip``: how many
    tripped) and, with the NEES, its 95 % bounds for that many runs."""
    lines = [f"# Study: {study.name}", "",
             f"{len(rows)} of {len(study.cells)} cells of `{study.source.name}` ({study.runner} "
             f"runner) in the table; figures are means over the seeds of each line.", ""]
    for mname, (axes, groups) in _groups(study, rows).items():
        head = [*axes, "runs", *study.summary]
        if "nees_mean" in study.summary:
            head.append("NEES 95 % bounds")
        lines += [f"## {mname}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for values, group in groups.items():
            cols = [*(v or "-" for v in values), str(len(group))]
            for fig in study.summary:
                if fig == "trip":
                    cols.append(str(sum(1 for r in group if r["trip"])))
                else:
                    vals = [_float(r[fig]) for r in group]
                    cols.append(f"{sum(vals) / len(vals):.4g}" if vals else "-")
            if "nees_mean" in study.summary:
                cols.append("{:.2f} .. {:.2f}".format(*nees_bounds(len(group))) if group
                            else "-")
            lines.append("| " + " | ".join(cols) + " |")
        lines.append("")
    missing = len(study.cells) - len(rows)
    if missing:
        lines += [f"Cells not in the table: {missing} (run the study again with the same --out "
                  "to fill them).", ""]
    if outcome.stale:
        lines += [f"Rows left out: {outcome.stale} of the table's rows are of cells no longer in "
                  f"the study file (changed or removed since they ran; `{SPEC}` tells them "
                  "apart).", ""]
    for cell, why in outcome.failed[:10]:
        lines.append(f"- failed: {' / '.join(cell.key())}: {why}")
    if outcome.failed:
        lines.append("")
    return "\n".join(lines)


def plot_summary(study: Study, rows: list[dict[str, str]], path: Path) -> None:
    """summary.png: per matrix, the study's ``plot`` figure over the seeds of each line (box
    plots, one per combination of the values that vary; a log scale when they span more than
    a factor of 100)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = _groups(study, rows)
    fig, axes = plt.subplots(len(groups), 1, squeeze=False,
                             figsize=(9, 1.2 + sum(0.28 * max(len(g), 1)
                                                   for _, g in groups.values())))
    for ax, (mname, (_, group)) in zip(axes[:, 0], groups.items(), strict=True):
        labels = [" / ".join(v or "-" for v in k) or mname for k in group][::-1]   # top down
        data = [[_float(r[study.plot]) for r in g] or [math.nan] for g in group.values()][::-1]
        ax.boxplot(data, orientation="horizontal", tick_labels=labels)
        values = [v for d in data for v in d if math.isfinite(v)]
        if values and min(values) > 0 and max(values) > 100 * min(values):
            ax.set_xscale("log")
        ax.set_title(mname, fontsize=9)
        ax.set_xlabel(study.plot, fontsize=8)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    with outputs.atomic(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def write_parquet(csv_path: Path, path: Path) -> None:
    """The table as Parquet (pyarrow must be importable)."""
    pa_csv = importlib.import_module("pyarrow.csv")
    parquet = importlib.import_module("pyarrow.parquet")
    with outputs.atomic(path) as tmp:
        parquet.write_table(pa_csv.read_csv(csv_path), tmp)


def write(study: Study, rows: list[dict[str, str]], outcome: Outcome, out_dir: Path, *,
          plot: bool = True, summarise: Summariser | None = None) -> list[Path]:
    """The report of the study's ``rows`` in ``out_dir``: summary.md (by ``summarise``, default
    :func:`summary_md`), summary.png (with ``plot`` and rows to plot) and table.parquet (when
    pyarrow is importable), each written whole; the paths written, in that order."""
    wrote = [out_dir / SUMMARY_MD]
    with outputs.atomic(wrote[0]) as tmp:
        tmp.write_text((summarise or summary_md)(study, rows, outcome), encoding="utf-8")
    if plot and rows:
        wrote.append(out_dir / SUMMARY_PNG)
        plot_summary(study, rows, wrote[-1])
    if importlib.util.find_spec("pyarrow") is not None:
        wrote.append(out_dir / PARQUET)
        write_parquet(out_dir / TABLE, wrote[-1])
    return wrote
