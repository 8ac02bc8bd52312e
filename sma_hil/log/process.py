"""The recorder's writer process (:mod:`sma_hil.log.writer`), supervised: started with its pipes,
its reports read (its answer to the file's specification, progress after each flush, the final
one with the file's review figures), waited for, killed.

The writer runs as ``python -P -m sma_hil.log.writer`` with its own interpreter on its own core
(the serialisation does not hold the recording process's GIL), in its own session (a Ctrl-C
of the terminal does not reach it: it finishes the file when its input ends).
"""

from __future__ import annotations

import fcntl
import json
import os
import select
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, BinaryIO

from .schema import TOPIC_NAMES

_PIPE_BYTES = 1 << 20  # pipe capacity asked for (Linux; the default is 64 kB)
_READ_BYTES = 65536
_CHILD = f"{__package__}.writer"
_PACKAGE_PARENT = str(Path(__file__).resolve().parents[2])


class WriterProcess:
    """The writer process of one file: started, its reports read (progress, and the final one
    with the file's figures), waited for, or killed."""

    def __init__(self) -> None:
        self._proc: subprocess.Popen | None = None
        self._reports_fd: int | None = None
        self._lines = bytearray()
        self._lock = threading.Lock()       # one reader of the reports at a time
        self._stderr: BinaryIO | None = None
        self.written = [0] * len(TOPIC_NAMES)
        self.own = 0                        # its own events among written
        self.invalid = 0
        self.error: str | None = None       # as the writer last reported it
        self.final: dict[str, Any] | None = None   # its final report, once it came

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def spawn(self) -> int:
        """Start the process; returns the write end of its input (a pipe)."""
        child_in, input_fd = os.pipe()
        self._reports_fd, child_out = os.pipe()
        set_size = getattr(fcntl, "F_SETPIPE_SZ", None)
        if set_size is not None:
            try:
                fcntl.fcntl(input_fd, set_size, _PIPE_BYTES)
            except OSError:
                pass                # keep the default capacity
        self._stderr = tempfile.TemporaryFile()
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(
            p for p in (_PACKAGE_PARENT, env.get("PYTHONPATH")) if p)
        # one thread: numpy's BLAS pool would only compete for the CPUs (and a process with
        # threads left dies in parts: its pipes close after its main thread has gone)
        env["OPENBLAS_NUM_THREADS"] = env["OMP_NUM_THREADS"] = "1"
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-P", "-m", _CHILD], stdin=child_in, stdout=child_out,
                stderr=self._stderr, env=env, start_new_session=True)
        except BaseException:
            os.close(input_fd)
            self.release()
            raise
        finally:
            os.close(child_in)
            os.close(child_out)
        return input_fd

    def answer(self, timeout_s: float) -> dict[str, Any] | None:
        """The writer's first report line (its answer to the specification), waiting up to
        ``timeout_s``; None if it ended or did not answer in time."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while b"\n" not in self._lines:
                if not self._read(deadline):
                    return None
            line, _, rest = bytes(self._lines).partition(b"\n")
            self._lines[:] = rest
        return json.loads(line)

    def _read(self, deadline: float) -> bool:
        """Read one chunk of reports, waiting until ``deadline`` at most; False if none came
        (the time is up, or the output ended)."""
        fd = self._reports_fd
        if fd is None:
            return False
        left = max(0.0, deadline - time.monotonic())
        if not select.select([fd], [], [], left)[0]:
            return False
        chunk = os.read(fd, _READ_BYTES)
        if not chunk:
            os.close(fd)
            self._reports_fd = None
            return False
        self._lines += chunk
        return True

    def poll(self) -> None:
        """Apply the reports that have come."""
        with self._lock:
            while self._read(0.0):
                pass
            self._apply()

    def hear_out(self, deadline: float) -> bool:
        """Apply its reports up to the end of its output (the final report may be of any
        length), waiting until the monotonic time ``deadline`` at most; True if it ended."""
        with self._lock:
            while self._read(deadline):
                pass
            self._apply()
            return self._reports_fd is None

    def _apply(self) -> None:
        *lines, rest = bytes(self._lines).split(b"\n")
        self._lines[:] = rest
        for line in lines:
            report = json.loads(line)
            self.written = report["written"]
            self.own = report["own"]
            self.invalid = report["invalid"]
            self.error = report["error"]
            if report.get("final"):
                self.final = report

    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def kill(self) -> None:
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.kill()

    def wait(self, deadline: float) -> int:
        """Its exit code, killing it if it has not exited by the monotonic time ``deadline``."""
        proc = self._proc
        if proc is None:
            raise RuntimeError("the writer process was never started")
        try:
            return proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait()

    def stderr_tail(self) -> str:
        """The last line it wrote to its stderr."""
        if self._stderr is None:
            return ""
        self._stderr.seek(0)
        lines = self._stderr.read().decode(errors="replace").strip().splitlines()
        return lines[-1] if lines else ""

    def release(self) -> None:
        """Close its report pipe and stderr file (after it has been waited for)."""
        with self._lock:
            if self._reports_fd is not None:
                os.close(self._reports_fd)
                self._reports_fd = None
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None
