"""Shared helpers: run the installed console script as a real subprocess."""

from __future__ import annotations

import subprocess

import pytest
from support.harness import cli_command, vcan_missing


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
