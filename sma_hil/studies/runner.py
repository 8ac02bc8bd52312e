"""Running a study's cells: one cell (:func:`run_cell`, offline on
:func:`sma_hil.runtime.offline.run` or in lockstep through :class:`sma_hil.runtime.session.Run`),
and a study's cells not yet in its table (:func:`execute`).

:func:`execute` runs the cells not yet in DIR/table.csv on a dask.distributed cluster (a
LocalCluster of worker processes, or any scheduler's address: :mod:`sma_hil.studies.cluster`)
or in this process (``sequential``), and appends a row per cell as it finishes. A row is keyed
by its cell's names and the hash of the cell's whole specification (the table's ``spec_hash``
column): a cell whose specification changed in the study file since its row was written runs
again, one that did not change does not. The rows of cells no longer in the file (a changed
cell's old row, a removed matrix's rows) stay in the table, the record of what ran, and are
left out of the summary, which counts them as the start line does; editing the file back makes
them the study's rows again without running anything. A table without the ``spec_hash`` column
(an older sma-hil's) is refused, one line: give another --out. The hash covers the
specification, not sma-hil's code: after an upgrade that changes results, give a fresh --out.
Each cell is a pure function of its parameters and seed, so its row is the same to the bit
wherever it runs; a worker that dies costs only the cells it held (the scheduler runs them
again; :class:`Outcome` counts them); a bounded number of cells is in flight, rows go to disk as
they come, and a lockstep cell's log is a temporary file deleted when the cell ends. Then
DIR/summary.md and DIR/summary.png summarise the table, and DIR/table.parquet mirrors it when
pyarrow is importable (:mod:`sma_hil.studies.report`).
"""

from __future__ import annotations

import contextlib
import io
import math
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from .. import outputs
from ..runtime import offline
from . import cluster, report
from .spec import ROW_KEY, Cell, Study, text
from .table import TABLE, Table, rows_of


def run_cell(cell: Cell) -> dict[str, str]:
    """Run one cell; its row as the table holds it (:data:`ROW_KEY` and the figures, as
    text)."""
    figures = _run_offline(cell) if cell.runner == "offline" else _run_lockstep(cell)
    row = dict(zip(ROW_KEY, cell.row_key(), strict=True))
    row.update((name, text(figures[name])) for name in cell.figures)
    return row


def _run_offline(cell: Cell) -> dict[str, Any]:
    result = offline.run(offline.Scenario(
        cfg=cell.cfg, duration_s=cell.duration_s, profile=cell.profile,
        controller=cell.controller, reference=cell.reference, truth_cfg=cell.truth_cfg,
        estimator=cell.estimator, seed=cell.seed, disturbed=cell.disturbed))
    return result.figures()


def _none_nan(value: float | None) -> float:
    return math.nan if value is None else float(value)


def _run_lockstep(cell: Cell) -> dict[str, Any]:
    """The cell as ``sma-hil run --lockstep`` on the embedded rig (its plant the cell's truth:
    ``Run``'s ``rig_cfg``): its log in a temporary directory (deleted with it), its figures the
    recorder's (the log's review figures)."""
    from ..runtime.session import Run, RunOptions

    cfg = cell.cfg.replace(loop={"pin_cpu": False}, emulator={"seed": cell.seed})
    rig = None if cell.truth_cfg is None else cell.truth_cfg.replace(emulator={"seed": cell.seed})
    with tempfile.TemporaryDirectory(prefix="sma-hil-cell-") as tmp:
        opts = RunOptions(profile=cell.profile or None, controller=cell.controller,
                          reference=cell.reference or None, duration_s=cell.duration_s,
                          estimator=cell.estimator, lockstep=True, faults=cell.faults,
                          log=str(Path(tmp) / "cell.mcap"))
        with Run(cfg, opts, out=io.StringIO(), rig_cfg=rig) as assembled:
            outcome = assembled.execute()
    figs = outcome.figures
    if figs is None:
        raise RuntimeError(f"the cell's log is incomplete: {outcome.log_error}")
    rms, nis, track = figs["rms_error"], figs["nis"], figs["tracking"] or {}
    out: dict[str, Any] = {f"rms_{name}": _none_nan(rms[name]) for name in offline.STATES}
    out.update(nis_mean=_none_nan(nis["mean"]), nis_within_95=_none_nan(nis["within_95"]),
               rejected=int(figs["frames"]["rejected"]), trip=outcome.trip or "",
               rms_tracking_rad=_none_nan(track.get("rms_rad")),
               max_tracking_rad=_none_nan(track.get("max_abs_rad")), cycles=figs["cycles"])
    return out


@dataclass
class Outcome:
    """How a study's invocation ended."""

    cells: int
    skipped: int
    ran: int = 0
    #: Rows in the table of cells not in the study as it is now (a changed cell's old row, a
    #: removed cell's): kept in the table, left out of the summary.
    stale: int = 0
    failed: list[tuple[Cell, str]] = field(default_factory=list)
    #: Cells run again because their worker died (None: the scheduler could not say).
    retried: int | None = 0
    elapsed_s: float = 0.0
    where: str = ""
    #: The files the invocation wrote: the table (when a row was added), then the report's
    #: (:func:`sma_hil.studies.report.write`).
    wrote: list[Path] = field(default_factory=list)

    @property
    def exit_code(self) -> int:
        """0 when every cell is in the table, 1 when some failed (the table holds the rest)."""
        return 1 if self.failed else 0


def execute(study: Study, out_dir: Path, *, scheduler: str | None = None,
            workers: int | None = None, sequential: bool = False, client: Any = None,
            summarise: report.Summariser | None = None, plot: bool = True,
            show_progress: bool | None = None, out: TextIO | None = None) -> Outcome:
    """Run the study's cells that are not in ``out_dir``'s table yet and write the report
    (:func:`sma_hil.studies.report.write`; :attr:`Outcome.wrote` lists its files).

    On the scheduler at ``scheduler`` (``tcp://HOST:PORT``), else on a LocalCluster of
    ``workers`` processes (default: one per CPU), or on ``client`` (a distributed.Client the
    caller holds, e.g. from :func:`sma_hil.studies.cluster.connect`), or in this process one
    after the other with ``sequential``; with no cell left to run, no cluster is started.
    ``summarise`` writes the markdown summary (default :func:`sma_hil.studies.report.summary_md`).
    The start line and progress go to ``out`` (None: nowhere); ``show_progress`` draws a
    progress bar on stderr instead of a line each tenth of the cells (None: where ``out`` is a
    terminal).
    """
    out = io.StringIO() if out is None else out
    out_dir.mkdir(exist_ok=True)
    table = Table(out_dir / TABLE, study.columns)
    outcome = Outcome(cells=len(study.cells), skipped=0)
    started = time.perf_counter()
    try:
        with table:
            done = {tuple(r[k] for k in ROW_KEY) for r in table.read()}
            todo = [c for c in study.cells if c.row_key() not in done]
            outcome.skipped = len(study.cells) - len(todo)
            outcome.stale = len(done - {c.row_key() for c in study.cells})
            bar = out.isatty() if show_progress is None else show_progress
            if not todo:
                outcome.where = "nothing (no cluster started)"
                print(_start_line(study, outcome, table.path), file=out, flush=True)
            elif sequential:
                outcome.where = "this process, one cell after another"
                print(_start_line(study, outcome, table.path), file=out, flush=True)
                with _progress(study, len(todo), bar, started, out) as progress:
                    for cell in todo:
                        _record(table, outcome, cell, run_cell, progress)
            else:
                with contextlib.nullcontext((client, "the given client")) \
                        if client is not None else cluster.connect(scheduler, workers) \
                        as (dask_client, where):
                    outcome.where = where
                    print(_start_line(study, outcome, table.path), file=out, flush=True)
                    with _progress(study, len(todo), bar, started, out) as progress:
                        _run_dask(study, todo, table, outcome, progress, dask_client)
    except outputs.Interrupted:
        print(f"study {study.name}: interrupted; {table.path} holds "
              f"{outcome.skipped + outcome.ran} of {outcome.cells} cells (run the study again "
              "with the same --out to run the rest)", file=out, flush=True)
        raise
    outcome.elapsed_s = time.perf_counter() - started
    rows = rows_of(study, table.read())
    outcome.wrote = [table.path] if outcome.ran else []
    outcome.wrote += report.write(study, rows, outcome, out_dir, plot=plot, summarise=summarise)
    return outcome


@contextlib.contextmanager
def _progress(study: Study, total: int, bar: bool, started: float, out: TextIO
              ) -> Iterator[Callable[[float], None]]:
    """The progress bar on a terminal (``bar``), else a line at each tenth of the cells."""
    with outputs.progress(total, f"study {study.name}", show=bar) as shown:
        yield shown if bar else _tenths(total, started, out)


def _tenths(total: int, started: float, out: TextIO) -> Callable[[float], None]:
    """Progress without a bar (not on a terminal): a line at each tenth of the cells."""
    step = max(1, math.ceil(total / 10))
    last = 0.0

    def report(done: float) -> None:
        nonlocal last
        if done // step > last // step or (done == total and last < total):
            print(f"  {done:.0f} of {total} cells in {time.perf_counter() - started:.0f} s",
                  file=out, flush=True)
        last = done

    return report


def _start_line(study: Study, outcome: Outcome, path: Path) -> str:
    stale = (f"; {outcome.stale} rows of cells no longer in the study file (changed or removed) "
             "stay in the table, left out of the summary" if outcome.stale else "")
    return (f"study {study.name}: {outcome.cells} cells, {outcome.skipped} already in {path}, "
            f"{outcome.cells - outcome.skipped} to run on {outcome.where}{stale}")


def _record(table: Table, outcome: Outcome, cell: Cell, fn: Callable[[Cell], dict[str, str]],
            progress: Callable[[float], None]) -> None:
    try:
        row = fn(cell)
    except Exception as exc:
        outcome.failed.append((cell, f"{type(exc).__name__}: {exc}"))
    else:
        table.append(row)
        outcome.ran += 1
    progress(outcome.ran + len(outcome.failed))


def _run_dask(study: Study, todo: list[Cell], table: Table, outcome: Outcome,
              progress: Callable[[float], None], client: Any) -> None:
    """The cells on the client's cluster, a bounded number in flight (twice its threads)."""
    from distributed import as_completed

    cells = iter(todo)
    pending: dict[str, Cell] = {}
    finished = as_completed()
    window, checked = 0, -math.inf

    def refill() -> None:
        nonlocal window, checked
        now = time.monotonic()
        if now - checked > 2.0:   # workers may join a scheduler while the study runs
            threads = sum(client.nthreads().values())
            window, checked = max(4, 2 * threads), now
        while len(pending) < window:
            cell = next(cells, None)
            if cell is None:
                return
            key = cell.task_key(study.name)
            pending[key] = cell
            finished.add(client.submit(run_cell, cell, key=key))

    refill()
    for batch in finished.batches():      # what finished since the last look, in one go
        keys = [future.key for future in batch]
        if outcome.retried is not None:
            try:
                deaths = client.run_on_scheduler(cluster.worker_deaths, keys)
                outcome.retried += sum(deaths.values())
            except Exception:           # a scheduler that cannot run sma_hil's code
                outcome.retried = None
        for future in batch:
            cell = pending.pop(future.key)
            if future.status == "finished":
                table.append(future.result())
                outcome.ran += 1
            else:
                exc = future.exception() if future.status == "error" else None
                outcome.failed.append((cell, f"{type(exc).__name__}: {exc}" if exc
                                       else future.status))
            future.release()
        progress(outcome.ran + len(outcome.failed))
        refill()
