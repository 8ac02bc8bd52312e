"""``sma-hil study``: a study's table is the same to the bit whether its cells run one after
another in one process, on a real LocalCluster of worker processes, or on a real
``dask scheduler`` with two ``dask worker`` processes on the loopback interface; a worker
killed mid-study costs only its cells; an interrupted study (SIGINT) resumes with only the
cells that are missing; a bad study file is one line and exit code 2."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from support import REPO
from support.harness import cli_command, gone, wait_until

from sma_hil import cli
from sma_hil.errors import InputError
from sma_hil.studies import report, runner, spec
from sma_hil.studies.table import TABLE, Table, read_rows

ROOT = REPO

#: 20 cells of 0.5 s: open and closed loop, an exact, a warmer and a disturbed truth, both
#: filters, an initial temperature error, two seeds.
SMALL = """
[study]
name = "small"

[inputs.step]
profile = "switching-step"
duration_s = 0.5

[inputs.pid]
controller = "pid"
reference = "step:theta=0.1"
duration_s = 0.5

[truths.exact]
[truths.warm]
heat = { T_inf_C = 23.0 }
[truths.disturbed]
disturbed = true

[matrix.m]
truths = ["exact", "warm"]
estimators = ["paper", "coupled"]
temp_error_C = [0.0, 10.0]
seeds = 2

[matrix.c]
truths = ["disturbed"]
seeds = [3, 4]
"""

#: 12 cells of 120 s (a few tenths of a second each here on the compiled kernel; 2 s cells
#: took 5 ms, so a worker killed after two rows was seldom inside one): long enough to kill or
#: interrupt a study midway.
LONG = """
[study]
name = "long"

[inputs.step]
profile = "switching-step"
duration_s = 120.0

[matrix.m]
temp_error_C = [0.0, 5.0, 10.0]
seeds = 4
"""


def _write(directory: Path, name: str, text: str) -> Path:
    path = directory / f"{name}.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _rows(out: Path) -> list[dict[str, str]]:
    with (out / TABLE).open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _table(out: Path) -> dict[tuple[str, ...], dict[str, str]]:
    """The table by cell key; every cell exactly once."""
    rows = _rows(out)
    table = {tuple(r[k] for k in spec.KEY): r for r in rows}
    assert len(table) == len(rows), "a cell is in the table twice"
    return table


def _table_with(out: Path, columns, rows) -> Path:
    """A study directory ``out`` (made here) whose table holds ``rows``: a study run before."""
    out.mkdir()
    with Table(out / TABLE, columns) as table:
        for row in rows:
            table.append(row)
    return out


#: A csv voltage profile (7 V for a second) for the studies whose input reads ``volts.csv``.
VOLTS_CSV = "t_s,voltage_V\n0,7\n1,7\n"


@pytest.fixture(scope="module")
def studies(tmp_path_factory) -> dict[str, tuple[Path, dict]]:
    """Each study file and its table from a plain sequential run in this process."""
    base = tmp_path_factory.mktemp("studies")
    out = {}
    for name, text in (("small", SMALL), ("long", LONG)):
        path = _write(base, name, text)
        s = spec.load(path)
        outcome = runner.execute(s, base / f"{name}-sequential", sequential=True, plot=False)
        assert outcome.ran == len(s.cells) and not outcome.failed
        out[name] = (path, _table(base / f"{name}-sequential"))
    return out


def test_the_shipped_study_files_load_with_their_cells():
    estimation = spec.load(ROOT / "studies" / "estimation.toml")
    # 8 inputs x 4 truths x 3 initial errors x 2 filters x 20 seeds, and 8 x 2 x 50 consistency
    assert len(estimation.cells) == 8 * 4 * 3 * 2 * 20 + 8 * 2 * 50
    consistency = spec.load(ROOT / "studies" / "consistency.toml")
    assert consistency.cells and {c.truth for c in consistency.cells} == {"deterministic",
                                                                          "disturbed"}
    assert "nees_mean" in consistency.summary
    faults = spec.load(ROOT / "studies" / "faults.toml")
    assert {c.runner for c in faults.cells} == {"lockstep"} and "" in {c.faults for c in
                                                                       faults.cells}


def test_a_cell_is_the_same_to_the_bit_from_its_seed_and_differs_with_another(studies):
    path, reference = studies["small"]
    cells = spec.load(path).cells
    again = {tuple(r[k] for k in spec.KEY): r for r in map(runner.run_cell, cells[:4])}
    assert all(reference[key] == row for key, row in again.items())
    a, b = (reference[c.key()] for c in cells[:2])       # seeds 0 and 1 of one cell
    assert a["seed"] != b["seed"] and a["rms_theta_rad"] != b["rms_theta_rad"]


@pytest.mark.slow
def test_a_local_cluster_gives_the_sequential_table_to_the_bit(studies, tmp_path):
    path, reference = studies["small"]
    s = spec.load(path)
    outcome = runner.execute(s, tmp_path / "out", workers=2)
    assert (outcome.ran, outcome.skipped, outcome.failed) == (len(s.cells), 0, [])
    assert outcome.where.startswith("a local cluster of 2 worker processes")
    assert _table(tmp_path / "out") == reference
    summary = (tmp_path / "out" / report.SUMMARY_MD).read_text()
    assert summary.count("\n| step |") + summary.count("\n| pid |") == 2 * 8 + 2
    assert (tmp_path / "out" / report.SUMMARY_PNG).stat().st_size > 1000


def test_the_summary_does_not_depend_on_the_order_cells_finished_in(studies, tmp_path):
    path, reference = studies["small"]
    s = spec.load(path)
    summaries = []
    for name, rows in (("forward", list(reference.values())),
                       ("backward", list(reference.values())[::-1])):
        out = _table_with(tmp_path / name, s.columns, rows)
        outcome = runner.execute(s, out, sequential=True, plot=False)
        assert outcome.ran == 0 and outcome.skipped == len(s.cells)
        summaries.append((out / report.SUMMARY_MD).read_text())
    assert summaries[0] == summaries[1]


def test_a_torn_last_line_is_cut_and_its_cell_runs_again(studies, tmp_path):
    path, reference = studies["small"]
    s = spec.load(path)
    rows = list(reference.values())
    out = _table_with(tmp_path / "out", s.columns, rows[:5])
    with (out / TABLE).open("a", encoding="utf-8") as fh:
        fh.write(",".join(rows[5][c] for c in s.columns)[:40])    # a machine died mid-write
    outcome = runner.execute(s, out, sequential=True, plot=False)
    assert (outcome.skipped, outcome.ran) == (5, len(s.cells) - 5)
    assert _table(out) == reference


def _pyarrow_missing() -> bool:
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        return True
    return False


@pytest.mark.skipif(_pyarrow_missing(), reason="pyarrow is not installed (Parquet is optional)")
def test_the_parquet_table_holds_the_csv_rows(studies, tmp_path):
    import pyarrow.parquet as pq

    path, reference = studies["small"]
    runner.execute(spec.load(path), tmp_path / "out", sequential=True, plot=False)
    columns = pq.read_table(tmp_path / "out" / report.PARQUET).to_pydict()
    rows = _rows(tmp_path / "out")
    assert len(columns["seed"]) == len(rows)
    assert [repr(v) for v in columns["rms_temp_C"]] == [r["rms_temp_C"] for r in rows]


def test_a_lockstep_cell_runs_the_real_loop_and_repeats_to_the_bit(tmp_path, monkeypatch):
    own = tmp_path / "tmp"          # this test's temporary directory, not the machine's
    own.mkdir()
    made: list[Path] = []
    mkdtemp = tempfile.mkdtemp

    def spy(*args, **kwargs) -> str:
        made.append(Path(mkdtemp(*args, **kwargs)))
        return str(made[-1])

    monkeypatch.setattr(tempfile, "tempdir", str(own))
    monkeypatch.setattr(tempfile, "mkdtemp", spy)
    path = _write(tmp_path, "lock", """
[study]
name = "lock"
runner = "lockstep"
[inputs.pid]
controller = "pid"
reference = "step:theta=0.1"
duration_s = 0.5
[matrix.faults]
faults = ["drop=0.05"]
seeds = [1]
""")
    (cell,) = spec.load(path).cells
    row = runner.run_cell(cell)
    assert row == runner.run_cell(cell)
    assert int(row["cycles"]) < 501          # 5 % of the encoder frames dropped
    assert float(row["rms_theta_rad"]) < 1e-3 and row["trip"] == ""
    logs = [d for d in made if d.name.startswith("sma-hil-cell-")]
    assert len(logs) == 2 and all(d.parent == own for d in logs)   # one per run, made here
    assert not any(d.exists() for d in logs)                       # and gone with the cell


def test_a_lockstep_cell_runs_its_truth_on_the_embedded_rig(tmp_path):
    """A truth change reaches the emulated rig of a lockstep cell: the estimator on the shipped
    figures then meets a convection 30 % off (a larger temperature error than on the exact
    truth), the same to the bit when run again; a disturbed truth is the offline runner's."""
    body = """
[study]
name = "lockt"
runner = "lockstep"
[inputs.step]
profile = "switching-step"
duration_s = 3.0
[truths.exact]
[truths.h0]
heat = { h0_W_per_m2_C = 26.0 }
[matrix.m]
truths = ["exact", "h0"]
"""
    cells = spec.load(_write(tmp_path, "lockt", body)).cells
    rows = {c.truth: runner.run_cell(c) for c in cells}
    assert rows["h0"] == runner.run_cell(next(c for c in cells if c.truth == "h0"))
    assert float(rows["h0"]["rms_temp_C"]) > float(rows["exact"]["rms_temp_C"])
    bad = _write(tmp_path, "lockd", body + "[truths.noisy]\ndisturbed = true\n")
    with pytest.raises(InputError, match="disturbed truth"):
        spec.load(bad)


# --- a real scheduler and workers on 127.0.0.1 ----------------------------------------------

def _dask(*args: str) -> list[str]:
    exe = shutil.which("dask", path=os.path.dirname(sys.executable))
    return [exe, *args] if exe else [sys.executable, "-m", "dask", *args]


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM to the process's group, SIGKILL if it stays."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, sig)
        try:
            proc.wait(timeout=10)
            return
        except subprocess.TimeoutExpired:
            continue


@pytest.fixture
def dask_cluster(tmp_path) -> Iterator[tuple[str, list[subprocess.Popen]]]:
    """A ``dask scheduler`` and two ``dask worker`` processes (one thread each, no nanny: a
    killed worker stays dead) on 127.0.0.1, ports chosen by the system, no dashboards; yields
    the address and the workers."""
    from distributed import Client

    info = tmp_path / "scheduler.json"
    log = (tmp_path / "dask.log").open("w")
    procs: list[subprocess.Popen] = []
    try:
        procs.append(subprocess.Popen(
            _dask("scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                  "--scheduler-file", str(info)),
            stdout=log, stderr=log, start_new_session=True))
        wait_until(lambda: info.exists() and info.read_text().strip(),
                   "the scheduler writing its scheduler file", procs[0])
        address = json.loads(info.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        for n in range(2):
            procs.append(subprocess.Popen(
                _dask("worker", "--scheduler-file", str(info), "--host", "127.0.0.1",
                      "--nthreads", "1", "--no-nanny", "--no-dashboard", "--name", f"w{n}"),
                stdout=log, stderr=log, start_new_session=True, cwd=tmp_path))
        with Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=60)
        yield address, procs[1:]
    finally:
        for proc in reversed(procs):
            _stop(proc)
        log.close()


def _report(text: str) -> tuple[int, int, int]:
    """(ran, retried, failed) from the study's last report line."""
    m = re.search(r"ran (\d+) cells .*; (\d+) re-run after their worker died; (\d+) failed",
                  text)
    assert m, text
    ran, retried, failed = map(int, m.groups())
    return ran, retried, failed


@pytest.mark.slow
def test_a_dask_scheduler_and_two_workers_give_the_same_table(studies, dask_cluster, tmp_path,
                                                              cli):
    address, _ = dask_cluster
    path, reference = studies["small"]
    done = cli("study", str(path), "--scheduler", address, "--out", str(tmp_path / "out"))
    assert done.returncode == 0, done.stderr
    assert f"to run on the scheduler {address} (2 workers now)" in done.stderr
    assert _report(done.stdout) == (len(reference), 0, 0)
    assert _table(tmp_path / "out") == reference


def _study_with_rows(path: Path, out: Path, *args: str) -> subprocess.Popen:
    """``sma-hil study`` started in its own session, once its table holds two rows (a bound of
    5 minutes only against a hang: on this loaded 2-CPU machine a local cluster has taken more
    than a minute to start and finish two cells)."""
    proc = subprocess.Popen([*cli_command(), "study", str(path), *args, "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        wait_until(lambda: (out / TABLE).exists() and len(_rows(out)) >= 2,
                   "the study's table holding two rows", proc, timeout_s=300)
    except BaseException:
        _stop(proc)                     # its cluster too: the process group
        raise
    return proc


@pytest.mark.slow
def test_a_worker_killed_mid_study_costs_only_its_cells(studies, dask_cluster, tmp_path):
    address, workers = dask_cluster
    path, reference = studies["long"]
    out = tmp_path / "out"
    proc = _study_with_rows(path, out, "--scheduler", address)
    try:
        os.killpg(workers[0].pid, signal.SIGKILL)
        at_kill = len(_rows(out))
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        _stop(proc)
    assert at_kill < len(reference), "the study ended before the kill"
    assert proc.returncode == 0, stderr
    ran, retried, failed = _report(stdout)
    assert (ran, failed) == (len(reference), 0)
    assert retried >= 1                       # the cell the killed worker was running
    assert _table(out) == reference


@pytest.mark.slow
def test_an_interrupted_study_resumes_with_only_the_missing_cells(studies, tmp_path, cli):
    path, reference = studies["long"]
    out = tmp_path / "out"
    proc = _study_with_rows(path, out, "--workers", "2")
    try:
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=300)
        # the local cluster's processes end with it
        wait_until(lambda: gone(proc.pid, group=True), "the local cluster's processes ending")
    finally:
        _stop(proc)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert stderr.rstrip().splitlines()[-1] == "sma-hil study: interrupted by SIGINT"
    before = _rows(out)                       # a valid table: whole rows, each the reference's
    assert 2 <= len(before) < len(reference)
    first = _table(out)
    assert all(reference[key] == row for key, row in first.items())

    done = cli("study", str(path), "--workers", "1", "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert f"{len(before)} already in" in done.stderr
    assert _report(done.stdout) == (len(reference) - len(before), 0, 0)
    assert _rows(out)[:len(before)] == before
    assert _table(out) == reference


#: Three quick cells: two seeds of the exact truth, one of a warmer room (the {T_inf}).
EDITED = """
[study]
name = "edited"
[inputs.step]
profile = "switching-step"
duration_s = 0.3
[truths.exact]
[truths.warm]
heat = {{ T_inf_C = {T_inf} }}
[matrix.a]
truths = ["exact"]
estimators = ["paper"]
seeds = 2
[matrix.b]
truths = ["warm"]
estimators = ["paper"]
"""


def _by_truth(s: spec.Study, out: Path) -> dict[tuple[str, str], dict[str, str]]:
    return {(r["truth"], r["seed"]): r for r in read_rows(s, out)}


def test_an_edited_cell_runs_again_and_only_it(tmp_path, monkeypatch):
    """Resume matches a row by its cell's names and its spec's hash: an edited truth reruns
    its cell alone (its row changes), an unchanged file runs nothing, and the rows of cells no
    longer in the file stay in the table, left out of the summary (and are the study's again
    when the file is edited back)."""
    ran: list[tuple[str, ...]] = []
    run_cell = runner.run_cell

    def counted(cell: spec.Cell) -> dict[str, str]:
        ran.append(cell.key())
        return run_cell(cell)

    monkeypatch.setattr(runner, "run_cell", counted)
    out = tmp_path / "out"

    def invoke(text: str) -> tuple[spec.Study, runner.Outcome, list[tuple[str, ...]]]:
        ran.clear()
        s = spec.load(_write(tmp_path, "edited", text))
        outcome = runner.execute(s, out, sequential=True, plot=False, out=io.StringIO())
        assert outcome.ran == len(ran) and not outcome.failed
        return s, outcome, list(ran)

    s, first, cells = invoke(EDITED.format(T_inf=23.0))
    assert len(cells) == 3
    before = _by_truth(s, out)
    s, again, cells = invoke(EDITED.format(T_inf=25.0))
    assert [(c[2], c[-1]) for c in cells] == [("warm", "0")]
    assert (again.skipped, again.stale) == (2, 1)
    after = _by_truth(s, out)
    assert after[("exact", "0")] == before[("exact", "0")]
    assert after[("exact", "1")] == before[("exact", "1")]
    assert after[("warm", "0")][spec.SPEC] != before[("warm", "0")][spec.SPEC]
    assert after[("warm", "0")]["rms_temp_C"] != before[("warm", "0")]["rms_temp_C"]
    assert len(_rows(out)) == 4                             # the old row stays in the table
    summary = (out / report.SUMMARY_MD).read_text()
    assert "Rows left out: 1 of the table's rows" in summary
    line = summary.split("## b")[1].splitlines()[4]         # matrix b: its new row alone
    assert line.startswith("| 1 | ") and f"| {float(after[('warm', '0')]['rms_temp_C']):.4g} |" \
        in line
    assert invoke(EDITED.format(T_inf=25.0))[2] == []       # unchanged: nothing runs
    s, back, cells = invoke(EDITED.format(T_inf=23.0))      # edited back: the old row again
    assert cells == [] and _by_truth(s, out) == before and back.stale == 1
    s, removed, cells = invoke(EDITED.format(T_inf=23.0).split("[matrix.b]")[0])
    assert cells == [] and removed.stale == 2 and len(read_rows(s, out)) == 2


def _hashes(text: str, directory: Path) -> dict[tuple[str, ...], str]:
    directory.mkdir(exist_ok=True)
    return {c.key(): c.spec_hash for c in spec.load(_write(directory, "spec", text)).cells}


#: Two inputs, the switching step and the csv profile ``volts.csv`` (:data:`VOLTS_CSV`).
STEP_AND_FILE = """
[inputs.step]
profile = "switching-step"
duration_s = 0.3
[inputs.file]
profile = "csv:path=volts.csv"
duration_s = 0.3
"""

SPEC_BASE = """
[study]
rate_Hz = 500.0""" + STEP_AND_FILE + """[truths.exact]
[truths.warm]
heat = { T_inf_C = 23.0 }
[configs.default]
[configs.soft]
controller = { kp_V_per_rad = 10.0 }
[matrix.m]
truths = ["exact", "warm"]
configs = ["default", "soft"]
temp_error_C = [0.0, 5.0]
seeds = 2
"""

#: An edit of the study file (old, new) and the cells whose spec it changes.
SPEC_EDITS = {
    "an input's duration": (('duration_s = 0.3\n[inputs.file]', 'duration_s = 0.4\n[inputs.file]'),
                            lambda c: c.input == "step"),
    "an input's profile": (('"switching-step"', '"sinusoid"'), lambda c: c.input == "step"),
    "a truth's change": (("T_inf_C = 23.0", "T_inf_C = 24.0"), lambda c: c.truth == "warm"),
    "a truth disturbed": (("[truths.exact]", "[truths.exact]\ndisturbed = true"),
                          lambda c: c.truth == "exact"),
    "a config's change": (("kp_V_per_rad = 10.0", "kp_V_per_rad = 11.0"),
                          lambda c: c.config == "soft"),
    "the study's rate": (("rate_Hz = 500.0", "rate_Hz = 400.0"), lambda c: True),
    "the study's figures": (("rate_Hz = 500.0", 'rate_Hz = 500.0\nfigures = ["rms_temp_C"]'),
                            lambda c: True),
}


@pytest.mark.parametrize("edit", sorted(SPEC_EDITS))
def test_the_spec_hash_changes_with_exactly_the_cells_an_edit_changes(edit, tmp_path):
    (old, new), changed = SPEC_EDITS[edit]
    (tmp_path / "volts.csv").write_text(VOLTS_CSV, encoding="utf-8")
    assert old in SPEC_BASE
    before = _hashes(SPEC_BASE, tmp_path)
    after = _hashes(SPEC_BASE.replace(old, new), tmp_path)
    cells = spec.load(tmp_path / "spec.toml").cells
    assert before.keys() == after.keys() and len(set(before.values())) == len(before)
    want = {c.key() for c in cells if changed(c)}
    assert want and {k for k in before if before[k] != after[k]} == want


def test_the_spec_hash_is_a_csv_files_content_not_its_path_nor_the_process(tmp_path):
    """The same study in another directory (another machine's checkout) and another process
    (another PYTHONHASHSEED) gives the same hashes; the csv file's content changes them."""
    for where in ("here", "there"):
        (tmp_path / where).mkdir()
        (tmp_path / where / "volts.csv").write_text(VOLTS_CSV, encoding="utf-8")
    here, there = _hashes(SPEC_BASE, tmp_path / "here"), _hashes(SPEC_BASE, tmp_path / "there")
    assert here == there
    code = ("import json, sys; from sma_hil.studies import spec; print(json.dumps("
            "[[list(c.key()), c.spec_hash] for c in spec.load(sys.argv[1]).cells]))")
    done = subprocess.run([sys.executable, "-c", code, str(tmp_path / "there" / "spec.toml")],
                          capture_output=True, text=True, check=True,
                          env={**os.environ, "PYTHONHASHSEED": "12345"})
    assert {tuple(k): h for k, h in json.loads(done.stdout)} == here
    (tmp_path / "here" / "volts.csv").write_text(VOLTS_CSV.replace(",7", ",6"), encoding="utf-8")
    edited = _hashes(SPEC_BASE, tmp_path / "here")
    assert {k for k in here if here[k] != edited[k]} == {k for k in here if k[1] == "file"}


def test_a_table_without_the_spec_column_is_one_line_and_exit_2(tmp_path, capsys):
    """An older sma-hil's table (no spec_hash column) cannot tell a changed cell: refused, the
    table untouched."""
    path = _write(tmp_path, "edited", EDITED.format(T_inf=23.0))
    s = spec.load(path)
    out = tmp_path / "out"
    out.mkdir()
    old = [c for c in s.columns if c != spec.SPEC]
    (out / TABLE).write_text(",".join(old) + "\n", encoding="utf-8")
    assert cli.main(["study", str(path), "--out", str(out)]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"sma-hil study: {out / TABLE} is a table without the "
                           f"{spec.SPEC} column") and "give another --out" in line
    assert (out / TABLE).read_text() == ",".join(old) + "\n"


#: A bad study file's body and words of its one line: a study file's tables are checked as a
#: configuration file's are (the same messages: the dotted key, the closest known name).
STEP = "[inputs.a]\nprofile = 'switching-step'\nduration_s = 1.0\n"
BAD = {
    "unknown key": ("[study]\nname = 'x'\ncolour = 'red'\n" + STEP + "[matrix.m]\n",
                    "unknown key study.colour"),
    "misspelt key": ("[study]\nrunnr = 'lockstep'\n" + STEP + "[matrix.m]\n",
                     "unknown key study.runnr; did you mean study.runner?"),
    "misspelt table": (STEP + "[matrx.m]\n", "unknown table [matrx]; did you mean matrix? "
                       "(known: study, inputs, truths, configs, matrix)"),
    "unknown runner": ("[study]\nrunner = 'cluster'\n" + STEP + "[matrix.m]\n",
                       "study.runner must be one of offline, lockstep (got 'cluster')"),
    "empty name": ("[study]\nname = ''\n" + STEP + "[matrix.m]\n",
                   "study.name must not be empty"),
    "unknown profile": ("[inputs.a]\nprofile = 'sawtooth'\nduration_s = 1.0\n[matrix.m]\n",
                        "inputs.a: profile: unknown voltage profile 'sawtooth'"),
    "no duration": ("[inputs.a]\nprofile = 'switching-step'\n[matrix.m]\n",
                    "inputs.a.duration_s is missing (a number)"),
    "negative duration": ("[inputs.a]\nprofile = 'switching-step'\nduration_s = -1\n"
                          "[matrix.m]\n", "inputs.a.duration_s must be > 0 (got -1.0)"),
    "no matrix": (STEP, "the study has no [matrix.NAME] table"),
    "empty matrix": (STEP + "[matrix.m]\nestimators = []\n", "matrix.m is empty"),
    "unknown truth key": (STEP + "[truths.t]\nheat = { h_W = 3.0 }\n[matrix.m]\n",
                          "truths.t: unknown key heat.h_W"),
    "misspelt truth key": (STEP + "[truths.t]\nheat = { h0_W_per_m2 = 3.0 }\n[matrix.m]\n",
                           "truths.t: unknown key heat.h0_W_per_m2; did you mean "
                           "heat.h0_W_per_m2_C?"),
    "misspelt config table": (STEP + "[configs.c]\ncontroler = { kp_V_per_rad = 3.0 }\n"
                              "[matrix.m]\n", "configs.c: unknown table [controler]; did you "
                              "mean controller?"),
    "a truth's value not a table": (STEP + "[truths.t]\nheat = 3\n[matrix.m]\n",
                                    "truths.t.heat must be a table (got int 3)"),
    "not TOML": ("[study\nname = ", "is not a TOML file"),
    "unknown matrix key": (STEP + "[matrix.m]\ncolour = 'red'\n", "unknown key matrix.m.colour"),
    "seeds not a count": (STEP + "[matrix.m]\nseeds = 'two'\n", "matrix.m.seeds must be an "
                          "integer or a list of integers (got str 'two')"),
    "a negative seed": (STEP + "[matrix.m]\nseeds = [1, -2]\n",
                        "matrix.m.seeds[1] must be >= 0 (got -2)"),
    "an error not a number": (STEP + "[matrix.m]\ntemp_error_C = [1.0, 'hot']\n",
                              "matrix.m.temp_error_C[1] must be a number (got str 'hot')"),
    "unknown estimator": (STEP + "[matrix.m]\nestimators = ['kalman']\n",
                          "matrix.m.estimators[0] must be one of paper, coupled (got 'kalman')"),
    "unknown input": (STEP + "[matrix.m]\ninputs = ['b']\n",
                      "matrix.m.inputs: unknown input 'b' (known: a)"),
    "unknown figure": ("[study]\nfigures = ['speed']\n" + STEP + "[matrix.m]\n",
                       "study.figures: unknown figure 'speed' for the offline runner (known: "
                       "rms_theta_rad, "),
    "unknown summary figure": ("[study]\nfigures = ['rms_temp_C', 'trip']\nsummary = ['speed']"
                               "\n" + STEP + "[matrix.m]\n", "study.summary: 'speed' is not one "
                               "of the study's figures (they are: rms_temp_C, trip)"),
    "unknown plot figure": ("[study]\nfigures = ['rms_temp_C', 'trip']\nplot = 'trip'\n" + STEP
                            + "[matrix.m]\n", "study.plot: 'trip' is not one of the study's "
                            "numeric figures (they are: rms_temp_C)"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_study_file_is_one_line_and_exit_2(case, tmp_path, capsys):
    text, message = BAD[case]
    path = _write(tmp_path, "bad", text)
    assert cli.main(["study", str(path), "--out", str(tmp_path / "out")]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    (line,) = captured.err.splitlines()
    assert line.startswith(f"sma-hil study: {path}") and message in line, line
    assert not (tmp_path / "out").exists()


#: Bad options of a good study file ({tmp}: the test's directory) and the line's words.
BAD_OPTIONS = {
    "--workers 0": (["--workers", "0"], "--workers must be at least 1 (got 0)"),
    "--workers with --scheduler": (["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"],
                                   "--workers sizes the local cluster"),
    "--out in a missing directory": (["--out", "{tmp}/no/out"],
                                     "the directory {tmp}/no does not exist"),
    "--out a file": (["--out", "{tmp}/file"], "--out {tmp}/file is not a directory"),
    "--out that cannot be made": (["--out", "/proc/sma-hil-study"], "cannot create it"),
    "--out not writable": (["--out", "/proc/self"], "the directory is not writable"),
    "--out where no table can be made": (["--out", "/proc"], "cannot write /proc/table.csv"),
    "--out holding another study's table": (["--out", "{tmp}/other"],
                                            "holds a table with other columns"),
    "--scheduler without a port": (["--scheduler", "nonsense"],
                                   "cannot reach the scheduler nonsense: "),
    "--scheduler with a port not a number": (["--scheduler", "tcp://127.0.0.1:port"],
                                             "cannot reach the scheduler tcp://127.0.0.1:port: "),
    "--scheduler nobody listens at (10 s)": (["--scheduler", "tcp://127.0.0.1:1"],
                                             "cannot reach the scheduler tcp://127.0.0.1:1: "
                                             "Timed out trying to connect"),
}


@pytest.mark.parametrize("case", sorted(BAD_OPTIONS))
def test_bad_options_are_one_line_and_exit_2(case, tmp_path, capsys):
    args, message = BAD_OPTIONS[case]
    path = _write(tmp_path, "good", EDITED.format(T_inf=23.0))
    (tmp_path / "file").write_text("", encoding="utf-8")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / TABLE).write_text("a,b\n1,2\n", encoding="utf-8")
    args = [a.format(tmp=tmp_path) for a in args]
    if "--out" not in args:
        args += ["--out", str(tmp_path / "out")]
    assert cli.main(["study", str(path), *args]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and "Traceback" not in captured.err
    (line,) = captured.err.splitlines()
    assert line.startswith("sma-hil study: ") and message.format(tmp=tmp_path) in line, line
    assert (tmp_path / "other" / TABLE).read_text() == "a,b\n1,2\n"


def test_a_missing_study_file_is_one_line_and_exit_2_from_the_installed_command(tmp_path, cli):
    done = cli("study", str(tmp_path / "nowhere.toml"))
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.splitlines() == [
        f"sma-hil study: cannot read the study file {tmp_path / 'nowhere.toml'}: "
        "No such file or directory"]


def test_a_failing_cell_is_named_and_run_again_next_time(tmp_path):
    """A cell whose csv profile went away after the study was checked fails alone: exit code
    1, the other cells in the table; with the file back, running again runs only it."""
    profile = tmp_path / "volts.csv"
    profile.write_text(VOLTS_CSV, encoding="utf-8")
    path = _write(tmp_path, "csv", STEP_AND_FILE + "[matrix.m]\nseeds = 2\n")
    s = spec.load(path)
    profile.rename(tmp_path / "gone.csv")
    outcome = runner.execute(s, tmp_path / "out", sequential=True, plot=False)
    assert outcome.exit_code == 1 and outcome.ran == 2
    assert sorted(c.input for c, _ in outcome.failed) == ["file", "file"]
    assert all("cannot read" in why for _, why in outcome.failed)
    assert {r["input"] for r in _rows(tmp_path / "out")} == {"step"}
    assert "- failed: m / file / " in (tmp_path / "out" / report.SUMMARY_MD).read_text()
    (tmp_path / "gone.csv").rename(profile)
    again = runner.execute(s, tmp_path / "out", sequential=True, plot=False)
    assert (again.exit_code, again.skipped, again.ran) == (0, 2, 2)
    assert len(_table(tmp_path / "out")) == 4


def test_a_second_study_on_the_same_directory_is_refused(studies, tmp_path, capsys):
    path, _ = studies["small"]
    out = tmp_path / "out"
    out.mkdir()
    with Table(out / TABLE, spec.load(path).columns):   # a study writing there
        assert cli.main(["study", str(path), "--out", str(out)]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line == (f"sma-hil study: {out / TABLE} is being written by another study: "
                    "wait for it, or give another --out")
    assert len((out / TABLE).read_text().splitlines()) == 1      # the header alone


def test_the_table_writes_floats_that_read_back_to_the_same_bits():
    import numpy as np

    for value in (0.1, 1 / 3, 2.0 ** -1074, -0.0, np.float64(np.pi), float("nan")):
        written = spec.text(value)
        assert "np." not in written
        back = float(written)
        assert back == value or (back != back and value != value)
        assert np.signbit(back) == np.signbit(value)


#: Configuration tables with a bad key or value, as a configuration file and a study file's
#: truth and configuration give them.
BAD_TABLES = {"misspelt key": ("heat", "h0_W_per_m2 = 3.0"),
              "unknown key": ("loop", "colour = 'red'"),
              "misspelt table": ("controler", "kp_V_per_rad = 3.0"),
              "wrong type": ("loop", "rate_Hz = 'fast'"),
              "out of range": ("loop", "rate_Hz = 5.0")}


@pytest.mark.parametrize("case", sorted(BAD_TABLES))
@pytest.mark.parametrize("kind", ["truths", "configs"])
def test_a_study_files_configuration_table_errs_as_a_configuration_file_does(case, kind,
                                                                             tmp_path, capsys):
    table, body = BAD_TABLES[case]
    rig = tmp_path / "rig.toml"
    rig.write_text(f"[{table}]\n{body}\n", encoding="utf-8")
    assert cli.main(["config", "--config", str(rig)]) == 2
    (config_line,) = capsys.readouterr().err.splitlines()
    path = _write(tmp_path, "s", STEP + f"[{kind}.x]\n{table} = {{ {body} }}\n[matrix.m]\n")
    assert cli.main(["study", str(path), "--out", str(tmp_path / "out")]) == 2
    (study_line,) = capsys.readouterr().err.splitlines()
    said = config_line.removeprefix(f"sma-hil config: {rig}: config: ")
    assert said != config_line and study_line == f"sma-hil study: {path}: {kind}.x: {said}"


def test_a_resume_with_nothing_to_run_starts_no_cluster(studies, tmp_path):
    """Every cell in the table: the study reaches for no scheduler (nobody listens at this
    one: reaching for it fails after 10 s) and writes the summary again."""
    path, reference = studies["small"]
    s = spec.load(path)
    out = _table_with(tmp_path / "out", s.columns, reference.values())
    lines = io.StringIO()
    outcome = runner.execute(s, out, scheduler="tcp://127.0.0.1:1", plot=False, out=lines)
    assert (outcome.ran, outcome.skipped, outcome.failed) == (0, len(s.cells), [])
    assert "0 to run on nothing (no cluster started)" in lines.getvalue()
    assert out / TABLE not in outcome.wrote and outcome.wrote[0] == out / report.SUMMARY_MD
    assert _table(out) == reference


@pytest.fixture
def port_8787_taken() -> Iterator[None]:
    """127.0.0.1:8787, dask's dashboard port, held by a listening socket (or by whoever holds
    it already)."""
    import socket

    sock = socket.socket()
    try:
        with contextlib.suppress(OSError):          # taken already: as good
            sock.bind(("127.0.0.1", 8787))
            sock.listen()
        yield
    finally:
        sock.close()


@pytest.mark.slow
def test_the_study_says_every_file_it_wrote_and_dask_says_nothing(port_8787_taken, tmp_path,
                                                                  cli):
    """On a local cluster while port 8787 is taken: stderr holds the study's own lines alone
    (no dask warning that the port is in use); the last line names each file written, and
    those are the directory's files; resumed with nothing to run, the table is not among
    them."""
    path = _write(tmp_path, "edited", EDITED.format(T_inf=23.0))
    out = tmp_path / "out"
    done = cli("study", str(path), "--workers", "1", "--out", str(out))
    assert done.returncode == 0, done.stderr
    lines = done.stderr.splitlines()
    assert lines[0].startswith("study edited: 3 cells, 0 already in ")
    assert all(re.fullmatch(r"  \d of 3 cells in \d+ s", line) for line in lines[1:]), lines
    wrote = done.stdout.splitlines()[-1].removeprefix("wrote ").split(", ")
    assert {Path(p) for p in wrote} == set(out.iterdir())
    assert {Path(p).name for p in wrote} >= {TABLE, report.SUMMARY_MD, report.SUMMARY_PNG}
    again = cli("study", str(path), "--workers", "1", "--out", str(out))
    assert again.returncode == 0, again.stderr
    wrote = again.stdout.splitlines()[-1].removeprefix("wrote ").split(", ")
    assert {Path(p) for p in wrote} == set(out.iterdir()) - {out / TABLE}
