"""The pipe from the recorder to its writer process: how messages travel between the two.

Each frame is :data:`FRAME_HEADER` (payload bytes, message count) and a pickle: first the
file's specification (a dict), then batches ``(messages, dropped per topic so far, latest
dropped log time, final)``. A message is a hand-off tuple ``(topic code, log time ns, *fields)``
(:mod:`sma_hil.log.schema`).
"""

from __future__ import annotations

import pickle
import struct

from .schema import TOPIC_NAMES

PICKLE_PROTOCOL = pickle.HIGHEST_PROTOCOL

#: The header of each frame: payload bytes, message count.
FRAME_HEADER = struct.Struct("<II")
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
