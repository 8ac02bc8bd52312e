"""The test suite's guard against real CAN interfaces: no test may open a SocketCAN interface
but the virtual ``vcan0`` and ``vcan1``.

A bench PC has the lab's adapter up as ``can0``; a test that reached it (through a
``~/.canrc``, an option, or a name that happens to exist) would drive a real wire. The guard
wraps :meth:`socket.socket.bind`, which every SocketCAN socket goes through (python-can's
``socketcan`` bus binds its raw socket to the interface by name): a CAN socket bound to any
other name fails with ``EPERM`` and says why, before the kernel is asked.

``tests/conftest.py`` installs it in the test process, and puts this folder on
``PYTHONPATH`` so that its ``sitecustomize`` installs it in every Python process the tests
start (the console script, ``python -m sma_hil``, the emulator processes).
"""

from __future__ import annotations

import errno
import socket
from typing import Any

#: the only CAN interfaces a test may bind (the kernel's virtual CAN, tools/vcan/vcan-up.sh)
ALLOWED = frozenset({"vcan0", "vcan1"})
AF_CAN = getattr(socket, "AF_CAN", None)

_original_bind = socket.socket.bind


def refusal(family: int, address: Any) -> str | None:
    """Why a socket of ``family`` may not bind ``address`` (None: it may)."""
    if AF_CAN is None or family != AF_CAN:
        return None
    name = address[0] if isinstance(address, tuple) and address else address
    if name in ALLOWED:
        return None
    allowed = " and ".join(sorted(ALLOWED))
    return f"the test suite's interface guard refuses CAN interface {name!r} (tests use {allowed})"


def guarded_bind(sock: socket.socket, address: Any) -> None:
    """:meth:`socket.socket.bind`, refusing a CAN interface outside :data:`ALLOWED`."""
    why = refusal(sock.family, address)
    if why is not None:
        raise OSError(errno.EPERM, why)
    _original_bind(sock, address)


def install() -> None:
    """Guard every socket of this process from now on."""
    socket.socket.bind = guarded_bind  # type: ignore[method-assign, assignment]


def installed() -> bool:
    return socket.socket.bind is guarded_bind
