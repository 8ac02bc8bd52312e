"""Reading a run's MCAP log in tests, with the mcap library alone (independent of review)."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

from mcap.reader import make_reader


def read_topics(path: str | Path, validate_crcs: bool = True) -> dict[str, list[dict]]:
    """Every message of the log, decoded, by topic, in log order."""
    out: dict[str, list[dict]] = defaultdict(list)
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=validate_crcs)
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            out[channel.topic].append(json.loads(message.data))
    return out


def metadata(path: str | Path) -> dict[str, dict[str, str]]:
    with open(path, "rb") as fh:
        return {m.name: dict(m.metadata) for m in make_reader(fh).iter_metadata()}


def event_kinds(topics: dict[str, list[dict]]) -> list[str]:
    return [e["kind"] for e in topics.get("/events", [])]
