"""The adapter side of SLCAN on a pseudo-terminal: a python-can bus for the emulated rig.

:class:`SlcanPtyBus` opens a pseudo-terminal and speaks SLCAN (the Lawicel ASCII protocol of
common USB-CAN adapters) on it, as the adapter would: the host opens the printed device path
with python-can's ``slcan`` interface (``sma-hil run -i slcan -c /dev/pts/N``), and frames flow
both ways across processes on a machine without kernel CAN.

Adapter semantics: frames are forwarded to the host only while the channel is open (between the
host's ``O``/``L`` and ``C`` commands, or until the host closes the device); a frame the host is
not reading fast enough is dropped and counted, as a real adapter's full buffer would, never
blocking the rig. Configuration commands are acknowledged with ``\\r``, unknown ones with
``\\a`` (BEL).
"""

from __future__ import annotations

import errno
import os
import select
import time
import tty

import can

_OK = b"\r"
_ERROR = b"\a"
_DISCONNECTED_POLL_S = 0.01


class SlcanPtyBus(can.BusABC):
    """A python-can bus that is the adapter end of an SLCAN pseudo-terminal.

    Like an adapter's serial port, the device has one client: two readers of it would share
    its bytes between them, each taking frames the other never sees.

    ``channel_info`` and :attr:`device` give the slave device path for the host to open.
    """

    def __init__(self, channel: str | None = None, **kwargs) -> None:
        self._master, slave = os.openpty()
        tty.setraw(slave)
        self.device = os.ttyname(slave)
        os.close(slave)
        os.set_blocking(self._master, False)
        self._buffer = bytearray()
        self._unsent = bytearray()
        self._pending: list[can.Message] = []
        self.is_open = False
        self.dropped_tx = 0
        self.rejected_rx = 0
        self.channel_info = f"SLCAN pty {self.device}"
        super().__init__(channel=self.device, **kwargs)

    def fileno(self) -> int:
        return self._master

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Forward a frame to the host (dropped and counted when the channel is closed or full)."""
        if not self.is_open:
            self.dropped_tx += 1
            return
        if msg.is_extended_id:
            head = f"T{msg.arbitration_id:08X}{msg.dlc:d}"
        else:
            head = f"t{msg.arbitration_id:03X}{msg.dlc:d}"
        line = (head + bytes(msg.data).hex().upper()).encode() + _OK
        if not self._write_line(line):
            self.dropped_tx += 1

    def _write_line(self, line: bytes) -> bool:
        """Put one whole line on the device, or none of it (False: dropped). A line the full
        device took only part of is finished before any other: a host never reads a piece of
        one line run into the next (that read as a bad hex payload)."""
        try:
            if self._unsent:
                del self._unsent[:os.write(self._master, self._unsent)]
                if self._unsent:
                    return False
            written = os.write(self._master, line)
        except BlockingIOError:
            return False
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            self.is_open = False
            self._unsent.clear()
            return False
        if written < len(line):
            self._unsent.extend(line[written:])
        return True

    def _reply(self, data: bytes) -> None:
        self._write_line(data)

    def _command(self, line: bytes) -> None:
        """Handle one host line (without its terminator)."""
        if not line:
            return
        kind = line[:1]
        if kind in (b"t", b"T", b"r", b"R"):
            msg = self._parse_frame(line)
            if msg is None:
                self.rejected_rx += 1
                self._reply(_ERROR)
            elif self.is_open:
                self._pending.append(msg)
            return
        if kind in (b"O", b"L"):
            self.is_open = True
        elif kind == b"C":
            self.is_open = False
        elif kind in (b"S", b"s", b"Z", b"X", b"W", b"M", b"m", b"Q"):
            pass
        elif kind == b"V":
            self._reply(b"V1013" + _OK)
            return
        elif kind == b"v":
            self._reply(b"vSMAHIL" + _OK)
            return
        elif kind == b"N":
            self._reply(b"NEMU1" + _OK)
            return
        elif kind == b"F":
            self._reply(b"F00" + _OK)
            return
        else:
            self._reply(_ERROR)
            return
        self._reply(_OK)

    @staticmethod
    def _parse_frame(line: bytes) -> can.Message | None:
        try:
            text = line.decode("ascii")
            extended = text[0] in "TR"
            id_len = 8 if extended else 3
            frame_id = int(text[1:1 + id_len], 16)
            dlc = int(text[1 + id_len])
            remote = text[0] in "rR"
            payload = b"" if remote else bytes.fromhex(text[2 + id_len:2 + id_len + 2 * dlc])
        except (UnicodeDecodeError, ValueError, IndexError):
            return None
        if dlc > 8 or (not remote and len(payload) != dlc):
            return None
        if frame_id > (0x1FFFFFFF if extended else 0x7FF):
            return None
        return can.Message(arbitration_id=frame_id, is_extended_id=extended, dlc=dlc,
                           data=payload, is_remote_frame=remote, timestamp=time.time())

    def _read_available(self) -> bool:
        """Read what the host wrote; False when no host holds the device open."""
        try:
            chunk = os.read(self._master, 4096)
        except BlockingIOError:
            return True
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            self.is_open = False
            self._buffer.clear()
            return False
        self._buffer.extend(chunk)
        while True:
            end = -1
            for term in (13, 10):
                pos = self._buffer.find(term)
                if pos >= 0 and (end < 0 or pos < end):
                    end = pos
            if end < 0:
                break
            line = bytes(self._buffer[:end])
            del self._buffer[:end + 1]
            self._command(line)
        return True

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._pending:
                return self._pending.pop(0), False
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            ready, _, _ = select.select([self._master], [], [], remaining)
            if ready and not self._read_available():
                pause = _DISCONNECTED_POLL_S if remaining is None else min(
                    _DISCONNECTED_POLL_S, remaining)
                time.sleep(pause)
            if self._pending:
                return self._pending.pop(0), False
            if deadline is not None and time.monotonic() >= deadline:
                return None, False

    def shutdown(self) -> None:
        super().shutdown()
        try:
            os.close(self._master)
        except OSError:
            pass
