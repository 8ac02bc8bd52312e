"""Shared helpers: run the installed console script as a real subprocess; the guard that no
test opens a real CAN interface (support/guard/interface_guard.py), in this process and in
every Python process a test starts."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from support.guard import interface_guard
from support.harness import cli_command, vcan_missing

GUARD_DIR = Path(interface_guard.__file__).parent
interface_guard.install()
os.environ["PYTHONPATH"] = os.pathsep.join(
    p for p in (str(GUARD_DIR), os.environ.get("PYTHONPATH")) if p)


def pytest_sessionstart(session: pytest.Session) -> None:
    """The compiled kernel loaded (compiled, on a fresh install) once, before any test: no
    test's process then meets the first run's compile. Twice where there are two copies of
    the package: the one this process imports (the checkout's, from its root) and the
    installed one the console script and any child started elsewhere import; numba caches
    each beside its own sources."""
    from sma_hil import kernel

    if kernel.backend() == "compiled":
        from sma_hil.kernel.warm import warm_all

        warm_all()
        subprocess.run([sys.executable, "-c", "from sma_hil.kernel.warm import warm_all; "
                        "warm_all()"], cwd=tempfile.gettempdir(), check=True, timeout=1800)


def pytest_runtest_setup(item: pytest.Item) -> None:
    if item.get_closest_marker("vcan"):
        reason = vcan_missing()
        if reason:
            pytest.skip(reason)


@pytest.fixture
def cli():
    """Run ``sma-hil ARGS`` as a subprocess; returns the CompletedProcess (text mode)."""

    def run(*args: str, timeout: float = 120, **kwargs) -> subprocess.CompletedProcess:
        return subprocess.run([*cli_command(), *args], capture_output=True, text=True,
                              timeout=timeout, **kwargs)

    return run
