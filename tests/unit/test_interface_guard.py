"""The suite's guard against real CAN interfaces (tests/support/guard): no test, in this process
or in one it starts, can bind a SocketCAN socket to anything but vcan0 and vcan1."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import pytest
from support.guard import interface_guard
from support.harness import kernel_can_error

AF_CAN = getattr(socket, "AF_CAN", None)
pytestmark = pytest.mark.skipif(AF_CAN is None, reason="no AF_CAN on this OS: no SocketCAN")


@pytest.mark.parametrize("name", ["can0", "can1", "slcan0", "vcan2", "vcan00", "VCAN0", "",
                                  "sma-hil-no-such-adapter"])
def test_every_can_interface_but_vcan0_and_vcan1_is_refused(name):
    why = interface_guard.refusal(AF_CAN, (name,))
    assert why is not None and repr(name) in why
    assert interface_guard.refusal(AF_CAN, name) is not None


@pytest.mark.parametrize("name", ["vcan0", "vcan1"])
def test_vcan0_and_vcan1_pass(name):
    assert interface_guard.refusal(AF_CAN, (name,)) is None


def test_other_families_are_not_the_guards_business(tmp_path):
    assert interface_guard.refusal(socket.AF_INET, ("127.0.0.1", 0)) is None
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(str(tmp_path / "s"))           # through the guarded bind
    assert (tmp_path / "s").exists()


def test_the_guard_is_on_here_and_in_every_python_the_tests_start():
    assert interface_guard.installed()
    code = ("import socket, interface_guard; "
            "print(socket.socket.bind is interface_guard.guarded_bind)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=os.environ, check=True, timeout=60).stdout
    assert out.strip() == "True"


@pytest.mark.skipif(kernel_can_error() is not None, reason="this kernel has no CAN sockets")
def test_a_can_socket_bound_to_can0_is_refused_before_the_kernel_is_asked():
    with socket.socket(AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
        with pytest.raises(PermissionError, match="interface guard"):
            sock.bind(("can0",))

