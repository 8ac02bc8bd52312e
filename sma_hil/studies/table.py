"""A study's resumable table, DIR/table.csv: one row per finished cell, appended whole."""

from __future__ import annotations

import csv
import fcntl
import io
import os
import signal
from collections.abc import Sequence
from pathlib import Path

from ..errors import InputError
from .spec import KEY, ROW_KEY, SPEC, Study

#: The table's file name in a study's directory.
TABLE = "table.csv"

class Table:
    """DIR/table.csv: a header, then one line per finished cell, appended whole (each line in
    one write with SIGINT and SIGTERM held off), so an interrupt leaves every row complete. A
    last line without its newline (a machine that died mid-write) is cut off when the table is
    read again, and its cell runs again. Rows are appended inside ``with table:``."""

    def __init__(self, path: Path, columns: Sequence[str]) -> None:
        self.path = path
        self.columns = tuple(columns)
        self._fd = -1

    def read(self) -> list[dict[str, str]]:
        """The rows already in the table (none if there is none); its header must be the
        study's columns."""
        if not self.path.exists():
            return []
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            data = data[:data.rfind(b"\n") + 1]
            with self.path.open("r+b") as fh:
                fh.truncate(len(data))
        if not data:
            return []
        reader = csv.DictReader(io.StringIO(data.decode("utf-8")))
        header = tuple(reader.fieldnames or ())
        if header != self.columns:
            if SPEC not in header and set(KEY) <= set(header):
                raise InputError(f"{self.path} is a table without the {SPEC} column (an older "
                                 "sma-hil's): its rows cannot tell a changed cell from its old "
                                 "self; give another --out, or remove the table to run every "
                                 "cell again")
            raise InputError(f"{self.path} holds a table with other columns (another study's?): "
                             "give another --out")
        return list(reader)

    def __enter__(self) -> Table:
        """Open the table to append, the only writer (a second study on the same directory is
        refused), its header written if it is new; :class:`InputError` (one line) if it cannot
        be opened."""
        try:
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        except OSError as exc:
            raise InputError(f"cannot write {self.path}: {exc.strerror or exc}") from None
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._fd)
            raise InputError(f"{self.path} is being written by another study: wait for it, or "
                             "give another --out") from None
        if os.fstat(self._fd).st_size == 0:
            self._write(self.columns)
        return self

    def __exit__(self, *exc: object) -> None:
        os.close(self._fd)

    def append(self, row: dict[str, str]) -> None:
        """Write one row, whole."""
        self._write([row[c] for c in self.columns])

    def _write(self, values: Sequence[str]) -> None:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(values)
        data = buf.getvalue().encode("utf-8")
        held = {signal.SIGINT, signal.SIGTERM}
        old = signal.pthread_sigmask(signal.SIG_BLOCK, held)
        try:
            while data:
                data = data[os.write(self._fd, data):]
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


def read_rows(study: Study, out_dir: Path) -> list[dict[str, str]]:
    """The rows of the study's cells, as the study file specifies them now, in ``out_dir``'s
    table, in the study's order."""
    return rows_of(study, Table(out_dir / TABLE, study.columns).read())


def rows_of(study: Study, rows: list[dict[str, str]]) -> list[dict[str, str]]:
    """The table's rows of this study's cells, in the study's order (so the summary does not
    depend on the order the cells finished in)."""
    by_key = {tuple(r[k] for k in ROW_KEY): r for r in rows}
    return [by_key[c.row_key()] for c in study.cells if c.row_key() in by_key]
