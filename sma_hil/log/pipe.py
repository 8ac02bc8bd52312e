"""The pipe from the recorder to its writer process: how messages travel between the two.

Each frame is :data:`FRAME_HEADER` (payload bytes, message count) and a pickle: first the
file's specification (a dict), then batches ``(messages, dropped per topic so far, latest
dropped log time, final)``. A message is a hand-off tuple ``(topic code, log time ns, *fields)``
(:mod:`sma_hil.log.schema`).

:class:`PipeSender` is the recorder's end; the writer process reads frames in
:mod:`sma_hil.log.writer`.
"""

from __future__ import annotations

import os
import pickle
import select
import struct
import time
from typing import Any

from .schema import TOPIC_NAMES

PICKLE_PROTOCOL = pickle.HIGHEST_PROTOCOL

#: The header of each frame: payload bytes, message count.
FRAME_HEADER = struct.Struct("<II")
#: The most messages pickled into one frame (bounds one hand-off's work).
MAX_FRAME_MESSAGES = 4096
#: Code of a message that could not be pickled, sent as ``(UNSENDABLE, topic code, reason)``.
UNSENDABLE = len(TOPIC_NAMES)


def sendable(items: list[tuple]) -> list[tuple]:
    """``items`` with each message that cannot be pickled replaced by an UNSENDABLE record."""
    out = []
    for item in items:
        try:
            pickle.dumps(item, PICKLE_PROTOCOL)
        except Exception as exc:  # any pickling failure: the writer counts it as invalid
            item = (UNSENDABLE, item[0], f"cannot be passed on: {type(exc).__name__}: {exc}")
        out.append(item)
    return out


class PipeSender:
    """The writer's input, the write end ``fd`` of its pipe: frames (:data:`FRAME_HEADER` and
    a pickle) written whole and in order, the messages put into frames counted (:attr:`sent`).
    A frame the pipe took only in part is pending until the rest is written. An
    :class:`OSError` other than a full pipe (the writer has gone) reaches the caller."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self._pending: memoryview | None = None
        self._pending_n = 0                 # messages in the pending frame
        self.sent = 0
        """Messages put into frames (written to the pipe, or pending)."""

    @property
    def open(self) -> bool:
        """Not closed (here, or by a broken pipe)."""
        return self.fd >= 0

    @property
    def idle(self) -> bool:
        """No frame is partly written."""
        return self._pending is None

    def _frame(self, payload: bytes, n: int) -> None:
        self._pending = memoryview(FRAME_HEADER.pack(len(payload), n) + payload)
        self._pending_n = n
        self.sent += n

    def spec(self, spec: dict[str, Any]) -> None:
        """Make the file's specification the pending frame (the first the writer reads)."""
        self._frame(pickle.dumps(spec, PICKLE_PROTOCOL), 0)

    def set_blocking(self, blocking: bool) -> None:
        """Make its writes block (back-pressure) or not (a full pipe raises BlockingIOError)."""
        os.set_blocking(self.fd, blocking)

    def _next(self, buf: list[tuple], dropped: list[int], drop_time_ns: int,
              final: bool = False) -> None:
        """Pickle the oldest messages of ``buf`` (at most ``MAX_FRAME_MESSAGES``) into the pending
        frame, with the drop counts so far; take them out of ``buf``."""
        n = min(len(buf), MAX_FRAME_MESSAGES)
        items = buf[:n]
        body = (items, tuple(dropped), drop_time_ns, final)
        try:
            payload = pickle.dumps(body, PICKLE_PROTOCOL)
        except Exception:  # some message cannot be pickled: send the rest, flag that one
            payload = pickle.dumps((sendable(items), *body[1:]), PICKLE_PROTOCOL)
        self._frame(payload, n)
        del buf[:n]

    def _write_pending(self) -> bool:
        """Write what the pipe takes of the pending frame; True when it is all written."""
        pending = self._pending
        if pending is None:
            return True
        n = os.write(self.fd, pending)
        if n < len(pending):
            self._pending = pending[n:]
            return False
        self._pending = None
        return True

    def write_some(self, buf: list[tuple], dropped: list[int], drop_time_ns: int) -> None:
        """Non-blocking: write frames of ``buf`` while the pipe takes them."""
        try:
            while self._pending is None or self._write_pending():
                if not buf:
                    return
                self._next(buf, dropped, drop_time_ns)
        except BlockingIOError:
            pass                        # the pipe is full: the rest waits for a later hand-off

    def write_all(self, buf: list[tuple], dropped: list[int], drop_time_ns: int) -> None:
        """Blocking (the descriptor is): write every message of ``buf``."""
        while True:
            while self._pending is not None:
                self._write_pending()
            if not buf:
                return
            self._next(buf, dropped, drop_time_ns)

    def write_final(self, buf: list[tuple], dropped: list[int], drop_time_ns: int,
                    deadline: float) -> bool:
        """Write every message of ``buf`` and then the final frame, waiting for the pipe at
        most until the monotonic time ``deadline``; True if it was all written."""
        os.set_blocking(self.fd, False)
        final = True
        while True:
            try:
                while self._pending is not None:
                    self._write_pending()
            except BlockingIOError:
                left = deadline - time.monotonic()
                if left <= 0 or not select.select([], [self.fd], [], left)[1]:
                    return False
                continue
            if buf:
                self._next(buf, dropped, drop_time_ns)
            elif final:
                self._next(buf, dropped, drop_time_ns, final=True)
                final = False
            else:
                return True

    def close(self) -> None:
        """Close the write end (the writer then sees its input end); forget a partial frame."""
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1
        self._pending = None
