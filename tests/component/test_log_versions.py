"""The log says honestly what wrote it: the package's version as pyproject.toml gives it and
the log format's version, which docs/LOG.md's Versions table names with the package version
that writes it; every topic of that format is in a run's log."""

from __future__ import annotations

import re
import tomllib

from mcap.reader import make_reader
from support import REPO

import sma_hil
from sma_hil import config
from sma_hil.log.schema import LOG_FORMAT, METADATA_NAME
from sma_hil.runtime import session


def test_a_logs_metadata_carries_the_package_and_the_format_version(tmp_path):
    path = tmp_path / "run.mcap"
    session.execute(config.Config(), session.RunOptions(log=str(path), lockstep=True,
                                                        duration_s=0.05))
    with path.open("rb") as fh:
        reader = make_reader(fh)
        (meta,) = [m for m in reader.iter_metadata() if m.name == METADATA_NAME]
        topics = {c.topic for c in reader.get_summary().channels.values()}
    package = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    assert meta.metadata["version"] == sma_hil.__version__ == package
    assert meta.metadata["log_format"] == str(LOG_FORMAT)
    assert {"/rig/command", "/events", "/events/log"} <= topics      # format 3's topics


def test_log_md_names_the_current_format_with_the_version_that_writes_it():
    text = (REPO / "docs" / "LOG.md").read_text()
    rows = re.findall(r"^\| (\d+) \| sma-hil ([0-9.]+)", text, re.M)
    assert (str(LOG_FORMAT), sma_hil.__version__) in rows, rows
    assert max(int(n) for n, _ in rows) == LOG_FORMAT
