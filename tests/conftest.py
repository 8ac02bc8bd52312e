"""Shared helpers: run the installed console script as a real subprocess."""

from __future__ import annotations

import subprocess

import pytest
from harness import cli_command


def vcan_missing() -> str | None:
    """Why the kernel SocketCAN tests cannot run here (None when vcan0 and vcan1 are up)."""
    import socket
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
            for name in ("vcan0", "vcan1"):
                sock.bind((name,))
    except (AttributeError, OSError) as exc:
        return (f"no kernel SocketCAN vcan0/vcan1 here ({exc}): tools/vcan-up.sh brings them up "
                "where the kernel has CAN; tools/vcan-vm -- python -m pytest -m vcan runs these "
                "tests in a VM where it has not")
    return None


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
