"""Opening CAN buses the python-can way, and the embedded virtual bus.

Every bus is a python-can :class:`can.BusABC`: SocketCAN for the rig and vcan, :class:`PairBus`
(an in-process link) for the embedded emulated rig, ``virtual`` where several ends share a
channel, ``slcan`` over a serial port or the emulator's pseudo-terminal, and any other
python-can interface. :func:`open_bus` takes python-can's conventions
(interface, channel, bitrate) and falls back to python-can's own configuration (environment,
``~/.canrc``); bad names become one-line :class:`InputError`.

For ``slcan`` it opens :class:`BufferedSlcanBus`: python-can's own slcan bus with a reader that
takes every available byte per system call and a writer that does not wait for the tty to
drain. python-can 4.6.1 reads one byte per call (about 190 us per frame on this machine, too
slow for three frames a millisecond; the same fix is merged upstream, python-can pull request
2028) and follows every frame sent with pyserial's flush, a tcdrain() that waits until the
device has taken the bytes (74 us median a frame on the pseudo-terminal here, 32 us without;
on USB serial adapters tcdrain has been measured at milliseconds).
"""

from __future__ import annotations

import errno
import os
import select
import termios
import threading
import time
import uuid
import weakref
from collections import deque
from collections.abc import Iterable

import can
import serial
from can.interfaces.slcan import slcanBus

from .. import config
from ..errors import InputError


class BufferedSlcanBus(slcanBus):
    """python-can's slcan bus, reading all available bytes at once (python-can PR 2028) and
    writing without waiting for the tty to drain (it drains once, at shutdown)."""

    def _write(self, string: str) -> None:
        data = string.encode() + self.LINE_TERMINATOR
        port = self.serialPortOrig
        fd = port.fileno()
        while data:
            try:
                data = data[os.write(fd, data):]
            except BlockingIOError:
                pass
            except OSError as exc:
                raise can.CanOperationError(f"could not write to serial device: {exc}",
                                            exc.errno) from exc
            if data and not select.select([], [fd], [], port.write_timeout)[1]:
                raise can.CanOperationError("could not write to serial device: timed out")

    def shutdown(self) -> None:
        try:
            self.serialPortOrig.flush()
        except (OSError, termios.error, serial.SerialException):
            pass                        # the device is gone: nothing left to drain
        super().shutdown()

    def _take_line(self) -> str | None:
        buf = self._buffer
        ends = [pos for pos in (buf.find(b"\r"), buf.find(b"\a")) if pos >= 0]
        if not ends:
            return None
        end = min(ends) + 1
        line = buf[:end].decode("ascii", errors="replace")
        del buf[:end]
        return line

    def _read(self, timeout: float | None) -> str | None:
        line = self._take_line()
        if line is not None:
            return line
        fd = self.serialPortOrig.fileno()
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            ready, _, _ = select.select([fd], [], [], remaining)
            if ready:
                try:
                    chunk = os.read(fd, 4096)
                except BlockingIOError:
                    chunk = b""
                except OSError as exc:
                    raise can.CanOperationError(f"could not read from serial device: {exc}",
                                                exc.errno) from exc
                if chunk:
                    self._buffer.extend(chunk)
                    line = self._take_line()
                    if line is not None:
                        return line
            if deadline is not None and time.monotonic() >= deadline:
                return None


class Frame(can.Message):
    """A can.Message that copies cheaply.

    python-can's virtual bus deep-copies every frame for every receiver; the generic deep copy
    of a Message costs about 8 us here (most of it copying the data bytearray), a direct copy
    about 1 us. Every other bus just reads the attributes.
    """

    __slots__ = ()

    @classmethod
    def standard(cls, arbitration_id: int, data: bytes) -> Frame:
        """A data frame with a standard id, as ``Frame(arbitration_id=..., data=...,
        is_extended_id=False)`` makes it, without can.Message's general constructor (a
        microsecond of argument checks; two such frames a lockstep cycle)."""
        frame = cls.__new__(cls)
        frame.timestamp = 0.0
        frame.arbitration_id = arbitration_id
        frame.is_extended_id = False
        frame.is_remote_frame = False
        frame.is_error_frame = False
        frame.channel = None
        frame.is_fd = False
        frame.is_rx = True
        frame.bitrate_switch = False
        frame.error_state_indicator = False
        frame.data = bytearray(data)
        frame.dlc = len(frame.data)
        return frame

    def __deepcopy__(self, memo: dict | None) -> Frame:
        return Frame(timestamp=self.timestamp, arbitration_id=self.arbitration_id,
                     is_extended_id=self.is_extended_id, is_remote_frame=self.is_remote_frame,
                     is_error_frame=self.is_error_frame, channel=self.channel, dlc=self.dlc,
                     data=bytearray(self.data), is_fd=self.is_fd, is_rx=self.is_rx,
                     bitrate_switch=self.bitrate_switch,
                     error_state_indicator=self.error_state_indicator)


class PairBus(can.BusABC):
    """One end of an in-process point-to-point CAN link: what one end sends, the other
    receives, in order, and nothing else (the embedded rig and its host).

    python-can's ``virtual`` bus serves any number of ends through a lock and a queue per
    receiver and deep-copies every frame; a lockstep cycle spent about a fifth of its time
    there. Here a send appends to the peer's deque (thread-safe, no lock) and wakes the peer
    only when it is blocked in ``recv``. The frame itself is handed over, not copied: a sender
    must not change a frame after sending it (the loop and the emulator send a fresh one each
    time). Filters apply as on any python-can bus. Make the two ends with :func:`pair`.
    """

    def __init__(self, channel: str,
                 can_filters: can.typechecking.CanFilters | None = None) -> None:
        self.channel_info = f"virtual pair {channel}"
        #: The link's name (both ends share it).
        self.channel = channel
        self._inbox: deque[can.Message] = deque()
        self._wake = threading.Event()
        self._waiting = False
        self._peer: PairBus | None = None
        super().__init__(channel=channel, can_filters=can_filters)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Hand ``msg`` to the other end, stamped with the wall clock (s) as python-can's
        virtual bus does; dropped if that end is shut down (no receiver on the wire)."""
        if self._is_shutdown:
            raise can.CanOperationError("the bus is shut down")
        peer = self._peer
        if peer is None or peer._is_shutdown:
            return
        msg.timestamp = time.time()
        msg.channel = self.channel
        peer._inbox.append(msg)
        if peer._waiting:
            peer._wake.set()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """python-can's recv; ``recv(timeout=0)`` without filters is answered from the queue
        at once (twice a cycle on each end: python-can's timing loop around it cost a fifth
        of a microsecond each)."""
        if timeout == 0 and self._filters is None and not self._is_shutdown:
            inbox = self._inbox
            return inbox.popleft() if inbox else None
        return super().recv(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        inbox = self._inbox
        while inbox:                            # filtered here, so recv(timeout=0) finds a
            msg = inbox.popleft()               # match queued behind other frames
            if self._filters is None or self._matches_filters(msg):
                return msg, True
        if self._is_shutdown:
            raise can.CanOperationError("the bus is shut down")
        if timeout == 0:
            return None, False
        self._wake.clear()
        self._waiting = True
        try:        # both again after the clear: a send or a shutdown may have come between
            if not inbox and not self._is_shutdown:
                self._wake.wait(timeout)
        finally:
            self._waiting = False
        return None, False                      # recv calls again while time is left

    def shutdown(self) -> None:
        """Close this end; a receiver blocked on it raises CanOperationError, as a recv on
        any shut python-can bus does."""
        super().shutdown()
        self._wake.set()


def pair(channel: str | None = None) -> tuple[PairBus, PairBus]:
    """The two ends (host, rig) of a fresh :class:`PairBus` link named ``channel`` (a fresh
    name when not given)."""
    name = channel or virtual_channel()
    host, rig = PairBus(name), PairBus(name)
    host._peer, rig._peer = rig, host
    return host, rig


def _is_pty(path: str) -> bool:
    return os.path.realpath(path).startswith("/dev/pts/")


#: The interface and channel each bus :func:`open_bus` opened was asked for, for
#: :func:`describe` (python-can's own channel_info differs between interfaces).
_OPENED: weakref.WeakKeyDictionary[can.BusABC, tuple[str, str]] = weakref.WeakKeyDictionary()


def virtual_channel() -> str:
    """A fresh channel name for an in-process virtual bus (isolates concurrent runs)."""
    return f"sma-hil-{uuid.uuid4().hex[:12]}"


def describe(bus: can.BusABC) -> str:
    """A one-line description of a bus for logs and the status line: its python-can interface
    and channel (``slcan /dev/pts/3``, ``socketcan vcan0``)."""
    name, channel = _OPENED.get(bus, (type(bus).__name__, bus.channel_info))
    return f"{name} {channel}"


#: What to do when python-can's own configuration names no bus.
NO_PYTHON_CAN_CONFIG = ("bus: python-can's configuration names no interface: set CAN_INTERFACE "
                        "and CAN_CHANNEL, or interface and channel under [default] in "
                        "~/.canrc, or name the bus with {interface}/{channel}")


def open_bus(interface: str | None, channel: str | None, bitrate: int | None,
             **kwargs) -> can.BusABC:
    """Open a python-can bus (pieces not given come from python-can's configuration: with no
    interface at all, the bus it names).

    Raises InputError (one line) for an unknown interface, a missing channel, a port that does
    not exist or cannot be opened.
    """
    config: dict = {}
    if interface:
        config["interface"] = interface
    if channel:
        config["channel"] = channel
    if bitrate:
        config["bitrate"] = bitrate
    try:
        resolved = can.util.load_config(config=config)
    except (can.CanInterfaceNotImplementedError, ValueError) as exc:
        if not interface:           # python-can's own configuration names no interface
            raise InputError(NO_PYTHON_CAN_CONFIG) from None
        raise InputError(f"bus: {exc}") from None
    name = resolved.get("interface")
    if not name:
        raise InputError(NO_PYTHON_CAN_CONFIG)
    if name not in can.interfaces.VALID_INTERFACES:
        known = ", ".join(sorted(can.interfaces.VALID_INTERFACES))
        raise InputError(f"bus: unknown interface {name!r} (python-can knows: {known})")
    chan = resolved.get("channel")
    try:
        if name == "slcan":
            if not chan:
                raise InputError("bus: slcan needs a channel (-c /dev/ttyACM0 or a pty path)")
            if _is_pty(str(chan)):
                kwargs.setdefault("sleep_after_open", 0.0)
            bus: can.BusABC = BufferedSlcanBus(channel=chan, bitrate=resolved.get("bitrate"),
                                               **kwargs)
        else:
            bus = can.Bus(**{**resolved, **kwargs})
        _OPENED[bus] = (name, str(chan) if chan else bus.channel_info)
        return bus
    except InputError:
        raise
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
        text = " ".join(str(exc).split()) or type(exc).__name__
        if name == "socketcan" and getattr(exc, "errno", None) == errno.EAFNOSUPPORT:
            text = ("this kernel has no CAN support (AF_CAN is not available: CONFIG_CAN is "
                    "off, or the can module is not loaded); tools/vcan/vcan-vm runs a command on a "
                    "VM's kernel that has it")
        raise InputError(f"bus: cannot open {name} channel {chan!r}: {text}") from None


def selection(bus: config.Bus) -> str:
    """Which bus a configuration asks for: ``embedded`` (none named: the emulated rig on an
    in-process virtual bus), ``named`` (the interface given) or ``python-can`` (python-can's
    own configuration, only when asked). A real rig is never reached by default: a
    ``~/.canrc`` naming the lab's adapter is used only with ``bus.python_can_config``."""
    if bus.python_can_config:
        if bus.interface or bus.channel:
            raise InputError("bus: {can_config} takes the bus from python-can's configuration; "
                             "drop {interface}/{channel}")
        return "python-can"
    if bus.interface:
        return "named"
    if bus.channel:
        raise InputError(f"bus: channel {bus.channel!r} without an interface: name it with "
                         "{interface}")
    return "embedded"


def accept_only(bus: can.BusABC, frame_ids: Iterable[int]) -> None:
    """Let only standard frames with ``frame_ids`` through: python-can's filters, which
    SocketCAN applies in the kernel (frames of other nodes on a shared bus never reach the
    process) and other interfaces in python-can's recv."""
    bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in frame_ids])


def open_selected(bus: config.Bus, receive_ids: Iterable[int] | None = None) -> can.BusABC:
    """Open the bus :func:`selection` names (not the embedded one), receiving only
    ``receive_ids`` when given."""
    if selection(bus) == "python-can":
        opened = open_bus(None, None, None)
    else:
        opened = open_bus(bus.interface, bus.channel or None, bus.bitrate or None)
    if receive_ids is not None:
        accept_only(opened, receive_ids)
    return opened
