"""Digests of reference runs, to show that a change of code leaves what a run computes
unchanged to the bit (a restructuring, a faster path, a new backend).

Runs, each with the shipped settings:

- ``default``: ``sma-hil run --lockstep`` (the switching-step profile, the coupled filter);
- ``pid-faults``: the PID on a step, the emulator dropping, duplicating, reordering and
  corrupting ENCODER frames;
- ``paper``: the paper's filter;
- ``study-cell``: one lockstep cell of a study (a convection 30 % off in the rig);
- ``offline``: one offline run (the disturbed truth, the coupled filter, the PID), every
  per-sample array.

A log's digest covers every message of every topic, its log time relative to the run's start
and its payload, except what the wall clock decides even in lockstep: /loop/timing's latency,
period, arrival and late arrival (the last two, of format 4, null and false in lockstep: masked,
the digests are those of format 3), and the log times of the events stamped by the wall clock
(config, scheduling, ...), whose (kind, message) are digested as a multiset, the embedded rig's
random channel name and the package's version masked. Usage::

    python tools/check/same_logs.py [--duration S] [--keep DIR]

prints one ``case sha256`` line per case; run it on two codes and compare.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

CASES = {
    "default": [],
    "pid-faults": ["--controller", "pid", "--reference", "step:theta=0.2", "--faults",
                   "drop=0.01,duplicate=0.005,reorder=0.005,corrupt=0.005,spike=0.001,seed=3"],
    "paper": ["--estimator", "paper"],
}
WALL_FIELDS = ("latency_us", "period_us", "arrival_us", "late_arrival")
#: The embedded rig's virtual channel is named at random.
CHANNEL = re.compile(r"sma-hil-[0-9a-f]{12}")
#: The package's version, which the config event names.
VERSION = re.compile(r"sma-hil \d+\.\d+\.\d+\S*")


def log_digest(path: Path) -> str:
    """The digest of a lockstep log (see the module's docstring)."""
    h = hashlib.sha256()
    events: list[str] = []
    t0 = None
    with path.open("rb") as fh:
        for _schema, channel, message in make_reader(fh).iter_messages(log_time_order=False):
            data = json.loads(message.data)
            if channel.topic.startswith("/events"):
                events.append(json.dumps([channel.topic, data.get("kind", data.get("name")),
                                          VERSION.sub("VERSION", CHANNEL.sub("CHANNEL",
                                                                     data.get("message", "")))],
                                          sort_keys=True))
                continue
            if t0 is None:
                t0 = message.log_time
            for name in WALL_FIELDS:
                data.pop(name, None)
            h.update(json.dumps([channel.topic, message.log_time - t0, data],
                                sort_keys=True).encode())
    for e in sorted(events):
        h.update(e.encode())
    return h.hexdigest()


def run_case(args: list[str], duration_s: float, log: Path) -> str:
    cmd = [sys.executable, "-m", "sma_hil", "run", "--lockstep", "-q", "--duration",
           str(duration_s), "--log", str(log), "--force", *args]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return log_digest(log)


def study_cell_digest(duration_s: float, tmp: Path) -> str:
    from sma_hil.studies import runner, spec

    text = f"""
[study]
name = "same-logs"
runner = "lockstep"
summary = ["rms_temp_C"]
[inputs.pid]
controller = "pid"
reference = "step:theta=0.2"
duration_s = {duration_s}
[truths.h0]
heat = {{ h0_W_per_m2_C = 26.0 }}
[matrix.m]
inputs = ["pid"]
truths = ["h0"]
estimators = ["coupled"]
seeds = 1
"""
    path = tmp / "cell.toml"
    path.write_text(text)
    cells = spec.load(path).cells
    rows = [runner.run_cell(c) for c in cells]
    return hashlib.sha256(json.dumps(rows, sort_keys=True).encode()).hexdigest()


def offline_digest(duration_s: float) -> str:
    from sma_hil.config import Config
    from sma_hil.runtime import offline

    result = offline.run(offline.Scenario(cfg=Config(), duration_s=duration_s,
                                          controller="pid", reference="step:theta=0.2",
                                          seed=4, disturbed=True))
    h = hashlib.sha256()
    for name, value in sorted(vars(result).items()):
        h.update(name.encode())
        h.update(np.ascontiguousarray(value).tobytes() if isinstance(value, np.ndarray)
                 else repr(value).encode())
    return h.hexdigest()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=5.0, help="seconds a case (default 5)")
    ap.add_argument("--keep", type=Path, help="keep the logs in this directory")
    ap.add_argument("--only", nargs="+", help="these cases only")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = a.keep or Path(tmp_name)
        tmp.mkdir(exist_ok=True)
        for name, args in CASES.items():
            if not a.only or name in a.only:
                print(name, run_case(args, a.duration, tmp / f"{name}.mcap"), flush=True)
        if not a.only or "study-cell" in a.only:
            print("study-cell", study_cell_digest(a.duration, tmp), flush=True)
        if not a.only or "offline" in a.only:
            print("offline", offline_digest(a.duration), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
