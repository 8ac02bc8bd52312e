"""The firmware side: committed C matches regeneration; the C check passes every vector with
the same classifications as the Python codec."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from support import REPO

from sma_hil.rig import protocol

ROOT = REPO
PROTO = ROOT / "firmware_proto"
GEN = ROOT / "tools" / "codegen" / "firmware_c.py"
C_SOURCES = ["check_vectors.c", "sma_rig.c", "sma_rig_e2e.c", "sma_rig_e2e_table.c"]
VECTORS = json.loads((PROTO / "test_vectors.json").read_text())


def run_gen(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(GEN), *args], capture_output=True, text=True,
                          timeout=120)


def test_committed_generated_files_match_regeneration():
    done = run_gen("--check")
    assert done.returncode == 0, done.stderr
    assert "up to date" in done.stdout


def test_regeneration_check_names_what_differs(tmp_path):
    """The check is not vacuous: an edited generated file and an edited DBC are both caught."""
    proto = tmp_path / "firmware_proto"
    shutil.copytree(PROTO, proto)
    c = proto / "sma_rig.c"
    c.write_text(c.read_text().replace("dst_p[0] |=", "dst_p[0] ^=", 1))
    done = run_gen("--check", "--proto-dir", str(proto))
    assert done.returncode == 1 and "sma_rig.c" in done.stderr
    assert "sma_rig.h" not in done.stderr and "test_vectors.json" not in done.stderr
    shutil.copy(PROTO / "sma_rig.c", c)
    dbc = proto / "sma_rig.dbc"
    dbc.write_text(dbc.read_text().replace('BA_ "E2E_DataID" BO_ 17 21265;',
                                           'BA_ "E2E_DataID" BO_ 17 21266;'))
    done = run_gen("--check", "--proto-dir", str(proto))
    assert done.returncode == 1
    for name in ("sma_rig_e2e_table.c", "test_vectors.json", "PROTOCOL.md"):
        assert name in done.stderr


def c_compiler() -> str | None:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


CC = c_compiler()
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler ($CC, cc, gcc or clang) on "
                              "PATH: the firmware C vector check cannot be built")


def build_and_run(src: Path, out: Path) -> subprocess.CompletedProcess:
    assert CC is not None
    exe = out / "check_vectors"
    subprocess.run([CC, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2",
                    "-o", str(exe), *[str(src / f) for f in C_SOURCES], "-lm"],
                   check=True, capture_output=True, text=True, timeout=120)
    return subprocess.run([str(exe)], capture_output=True, text=True, timeout=60)


@needs_cc
def test_c_check_passes_every_vector_like_python(tmp_path):
    done = build_and_run(PROTO, tmp_path)
    lines = done.stdout.splitlines()
    assert done.returncode == 0, done.stdout
    ok_frames = sum(v["check"] == "ok" for v in VECTORS["frames"])
    checks = (1 + len(VECTORS["frames"]) + 3 * ok_frames + len(VECTORS["counter_sequences"])
              + len(VECTORS["answers_seq_staleness"]))
    assert lines[-1] == f"{checks} passed, 0 failed"
    codec = protocol.load(PROTO / "sma_rig.dbc")
    c_frames = [ln.split() for ln in lines if ln.startswith("frame ")]
    assert len(c_frames) == len(VECTORS["frames"])
    for (_, i, check), vec in zip(c_frames, VECTORS["frames"], strict=True):
        assert check == codec.decode(vec["id"], bytes.fromhex(vec["data"])).check == vec["check"]
        assert int(i) == VECTORS["frames"].index(vec)
    c_counters = [ln.split() for ln in lines if ln.startswith("counter ")]
    py_counters = []
    for i, seq in enumerate(VECTORS["counter_sequences"]):
        tracker = protocol.CounterTracker(seq["modulus"])
        py_counters += [["counter", str(i), str(j), tracker.classify(c)]
                        for j, c in enumerate(seq["counters"])]
    assert c_counters == py_counters
    c_stale = [ln.split() for ln in lines if ln.startswith("stale ")]
    py_stale = [["stale", str(i), str(int(protocol.seq_is_stale(
        s["answers_seq"], s["last_applied"], s["bits"])))]
        for i, s in enumerate(VECTORS["answers_seq_staleness"])]
    assert c_stale == py_stale


@needs_cc
def test_c_check_reports_a_wrong_vector(tmp_path):
    """The C check is not vacuous: a wrong expected value makes it fail, naming the vector."""
    src = tmp_path / "src"
    shutil.copytree(PROTO, src)
    header = src / "test_vectors.h"
    text = header.read_text()
    assert text.count("0.2500038147554742") == 1
    header.write_text(text.replace("0.2500038147554742", "0.2500238147554742"))
    done = build_and_run(src, tmp_path)
    assert done.returncode == 1
    assert "FAIL unpack and decode: PWM_CMD quarter duty" in done.stdout
    assert "FAIL encode and pack: PWM_CMD quarter duty" in done.stdout
    assert done.stdout.splitlines()[-1].endswith("passed, 2 failed")
