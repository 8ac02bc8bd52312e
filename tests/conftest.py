"""Shared helpers: run the installed console script as a real subprocess."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest


def _command() -> list[str]:
    exe = shutil.which("sma-hil", path=os.path.dirname(sys.executable)) or shutil.which("sma-hil")
    return [exe] if exe else [sys.executable, "-m", "sma_hil"]


@pytest.fixture
def cli():
    """Run ``sma-hil ARGS`` as a subprocess; returns the CompletedProcess (text mode)."""

    def run(*args: str, timeout: float = 120, **kwargs) -> subprocess.CompletedProcess:
        return subprocess.run([*_command(), *args], capture_output=True, text=True,
                              timeout=timeout, **kwargs)

    return run
