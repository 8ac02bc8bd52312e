"""Mutation testing of the modules where a bug is dangerous, each with its own tests (mutmut 3.8).

For each module named (all by default) it copies the checkout's files (tracked and untracked,
not ignored) into a scratch directory, points mutmut at that one module and that module's
tests, runs every mutant, and writes a report of what survived: per module the score and, for
each surviving mutant, its diff. A surviving mutant is either killed by a new test or argued
equivalent in docs/RELIABILITY.md (the scores are quoted there).

    pip install mutmut==3.8.1
    python tools/check/mutants.py [MODULE ...] [--report FILE] [--jobs N] [--keep DIR]

Too slow for CI (minutes a module on two CPUs); rerun it after changing one of the modules or
its tests. Only tests that import the module in pytest's own process can kill its mutants (a
command run as a subprocess imports the installed sma_hil, not the mutated copy), so each
module's list names in-process tests. Exit code 0 when every module ran (surviving mutants
included: the report says which), 1 when mutmut itself failed, 2 on bad input.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Target:
    """One module under mutation and the tests that must kill its mutants."""

    path: str
    tests: tuple[str, ...]


#: The modules where a surviving bug is dangerous, and the tests that guard each.
TARGETS = {
    "safety": Target("sma_hil/control/safety.py",
                     ("tests/unit/test_safety.py", "tests/component/test_supervisor_run.py")),
    "outputs": Target("sma_hil/outputs.py", ("tests/unit/test_output_files.py",)),
    "protocol": Target("sma_hil/rig/protocol.py",
                       ("tests/unit/test_protocol.py", "tests/unit/test_protocol_properties.py")),
    "firmware": Target("sma_hil/rig/firmware.py", ("tests/unit/test_firmware.py",)),
    "schedules": Target("sma_hil/rig/schedules.py", ("tests/unit/test_firmware.py",)),
    "paper": Target("sma_hil/estimation/paper.py",
                    ("tests/unit/test_ekf.py", "tests/unit/test_ekf_consistency.py")),
    "coupled": Target("sma_hil/estimation/coupled.py",
                      ("tests/unit/test_ekf.py", "tests/unit/test_ekf_consistency.py")),
}


@dataclass
class Result:
    """One module's mutants: how many, and the name and diff of each survivor."""

    name: str
    target: Target
    total: int
    killed: int
    survivors: list[tuple[str, str]]
    error: str = ""


def _copy_checkout(dest: Path) -> None:
    """The checkout's tracked and untracked (not ignored) files, as they are now."""
    listing = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO,
                             capture_output=True, check=True).stdout.decode().split("\0")
    for name in filter(None, listing):
        src = REPO / name
        if not src.is_file() or name.startswith(".venv/"):
            continue
        out = dest / name
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, out)


def _configure(work: Path, target: Target) -> None:
    """Point mutmut at ``target`` alone and its tests (appended to the copy's pyproject)."""
    tests = ", ".join(f'"{t}"' for t in target.tests if (work / t).is_file())
    with (work / "pyproject.toml").open("a") as fh:
        fh.write(f"""
[tool.mutmut]
source_paths = ["sma_hil/"]
only_mutate = ["{target.path}"]
also_copy = ["firmware_proto", "studies"]
pytest_add_cli_args_test_selection = [{tests}]
pytest_add_cli_args = ["-p", "no:cacheprovider", "-x", "-q"]
use_git_change_detection = false
""")


def _mutmut(work: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "mutmut", *args], cwd=work,
                          capture_output=True, text=True)


def run_one(name: str, target: Target, jobs: int, keep: Path | None) -> Result:
    """Mutate ``target`` in a scratch copy of the checkout and run its tests on each mutant."""
    scratch = Path(tempfile.mkdtemp(prefix=f"mutants-{name}-"))
    try:
        work = scratch / "repo"
        work.mkdir()
        _copy_checkout(work)
        _configure(work, target)
        ran = _mutmut(work, "run", "--max-children", str(jobs))
        if ran.returncode != 0:
            return Result(name, target, 0, 0, [], (ran.stdout + ran.stderr)[-2000:])
        listed = _mutmut(work, "results", "--all", "true").stdout
        statuses = re.findall(r"^\s*(\S+): (\w[\w ]*)$", listed, re.M)
        survivors = []
        for mutant, status in statuses:
            if status != "killed":
                diff = _mutmut(work, "show", mutant).stdout
                lines = [line for line in diff.splitlines()
                         if line[:1] in "+-" and not line.startswith(("+++", "---"))]
                survivors.append((f"{mutant} ({status})", "\n".join(lines)))
        killed = sum(1 for _, status in statuses if status == "killed")
        return Result(name, target, len(statuses), killed, survivors)
    finally:
        if keep is not None:
            shutil.copytree(scratch, keep / name, dirs_exist_ok=True)
        shutil.rmtree(scratch, ignore_errors=True)


def report(results: list[Result]) -> str:
    """The report: a score line per module, then each survivor's diff."""
    lines = ["# Surviving mutants", "",
             "| module | tests | mutants | killed | score |", "|---|---|---|---|---|"]
    for r in results:
        score = f"{100 * r.killed / r.total:.1f} %" if r.total else "mutmut failed"
        lines.append(f"| `{r.target.path}` | {', '.join(r.target.tests)} | {r.total} | "
                     f"{r.killed} | {score} |")
    for r in results:
        lines += ["", f"## {r.name}: {len(r.survivors)} surviving", ""]
        if r.error:
            lines += ["```", r.error, "```"]
        for mutant, diff in r.survivors:
            lines += [f"- `{mutant}`", "", "```diff", diff, "```", ""]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("modules", nargs="*", metavar="MODULE",
                        help=f"modules to mutate (default all: {', '.join(TARGETS)})")
    parser.add_argument("--report", type=Path, default=Path("mutants-report.md"),
                        help="where the report goes (default mutants-report.md)")
    parser.add_argument("--jobs", type=int, default=2, help="mutants tested at once")
    parser.add_argument("--keep", type=Path, help="keep each module's scratch copy under DIR")
    args = parser.parse_args(argv)
    unknown = [m for m in args.modules if m not in TARGETS]
    if unknown:
        print(f"mutants: unknown module {unknown[0]!r} (known: {', '.join(TARGETS)})",
              file=sys.stderr)
        return 2
    if args.jobs < 1:
        print("mutants: --jobs must be at least 1", file=sys.stderr)
        return 2
    try:
        import mutmut  # noqa: F401 - only whether it is installed
    except ImportError:
        print("mutants: mutmut is not installed (pip install mutmut==3.8.1)", file=sys.stderr)
        return 2
    results = []
    for name in args.modules or list(TARGETS):
        result = run_one(name, TARGETS[name], args.jobs, args.keep)
        results.append(result)
        state = result.error and "mutmut failed" or (
            f"{result.killed}/{result.total} killed, {len(result.survivors)} surviving")
        print(f"mutants: {name}: {state}", flush=True)
        args.report.write_text(report(results))
    print(f"mutants: report in {args.report}")
    return 1 if any(r.error for r in results) else 0


if __name__ == "__main__":
    raise SystemExit(main())
