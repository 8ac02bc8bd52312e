"""A Foxglove client that resets its connection to ``sma-hil emulate --live`` (Foxglove killed,
the network gone) is one line in the command's words, not foxglove-sdk's bare log line; the rig
serves on and stops on SIGINT as ever."""

from __future__ import annotations

import base64
import os
import re
import signal
import socket
import struct
import subprocess

from support.harness import cli_command


def _handshake(port: int) -> socket.socket:
    """A WebSocket client on the SDK's subprotocol, once the server has sent it its
    serverInfo."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=30)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                  f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                  "Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n"
                  ).encode())
    data = b""
    while b"serverInfo" not in data:                  # the server has the client in hand
        chunk = sock.recv(4096)
        assert chunk, data
        data += chunk
    assert data.startswith(b"HTTP/1.1 101"), data[:80]
    return sock


def test_a_client_that_resets_is_one_line_in_the_commands_words():
    proc = subprocess.Popen([*cli_command(), "emulate", "--slcan-pty", "--live", "127.0.0.1:0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port = None
        line = ""
        while not line.startswith("sma-hil emulate: SLCAN on"):  # it listens, and it serves
            line = proc.stderr.readline()
            assert line, "emulate ended before it served"
            match = re.search(r"live view ws://127\.0\.0\.1:(\d+)", line)
            port = int(match.group(1)) if match else port
        assert port is not None
        sock = _handshake(port)
        host, local_port = sock.getsockname()
        client = f"{host}:{local_port}"
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        sock.close()                                         # a reset, not a close
        seen = []
        while not seen or client not in seen[-1]:            # the server noticed the client
            line = proc.stderr.readline()
            assert line, f"emulate ended; its lines: {seen}"
            seen.append(line.rstrip("\n"))
        proc.send_signal(signal.SIGINT)
        _, rest = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert seen[-1] == f"sma-hil emulate: live view: client {client} went away " \
                       "(Connection reset by peer)", seen
    assert not any("Error" in line for line in seen), seen
    assert proc.returncode == 130
    for line in [*seen, *rest.splitlines()]:
        assert line.startswith("sma-hil emulate: "), line
