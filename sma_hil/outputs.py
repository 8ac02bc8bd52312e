"""Output files the command line writes: never overwritten silently, never left half-written.

:func:`check` refuses an output that exists (unless ``force``), one whose directory does not
exist (unless it is the configured log directory, which a run creates), and one that is an
input of the same command. :func:`atomic` writes through a temporary file beside the target and
renames it into place only when the writing finished; an error or an interrupt removes it, so
the target is either the old file, the complete new one, or absent.

:class:`Interrupted` is what SIGINT and SIGTERM raise in a command outside a run's loop (the
run's loop handles both itself and stops at 0 V): the command line turns it into one line and
exit code 128 + the signal.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from .errors import InputError

if TYPE_CHECKING:
    from rich.console import Console


class Interrupted(BaseException):
    """SIGINT or SIGTERM arrived; ``signum`` says which."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise(signum: int, frame: object) -> None:
    raise Interrupted(signum)


@contextlib.contextmanager
def raise_on_signals() -> Iterator[None]:
    """Within the block SIGINT and SIGTERM raise :class:`Interrupted` (in the main thread; in
    another the handlers cannot be set and stay as they are)."""
    old = {}
    if threading.current_thread() is threading.main_thread():
        old = {sig: signal.signal(sig, _raise) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def check(path: str | Path, what: str, *, force: bool = False,
          inputs: tuple[str | Path, ...] = (), creatable_dir: str | Path | None = None) -> Path:
    """The output ``path`` if it may be written; else :class:`InputError` (one line).

    ``what`` names the option in the message (a placeholder of :mod:`sma_hil.errors`,
    ``"{log}"``, so that each front end reads its own words); ``inputs`` are the command's
    input files (an output may never be one of them, ``force`` or not); ``creatable_dir`` is
    a directory the command creates itself (the runs directory), so a missing one is fine.
    """
    out = Path(path)
    for source in inputs:
        src = Path(source)
        same = (src.exists() and out.exists() and os.path.samefile(src, out)) or \
            src.resolve() == out.resolve()
        if same:
            raise InputError(f"{what} {out} is the input file: it would be replaced by its own "
                             "output; name another file")
    if out.is_dir():
        raise InputError(f"{what} {out} is a directory")
    if out.exists() and not force:
        raise InputError(f"{what} {out} exists; give {{force}} to overwrite it")
    parent = out.parent
    if not parent.is_dir():
        made = creatable_dir is not None and parent.resolve() == Path(creatable_dir).resolve()
        if not made:
            raise InputError(f"{what} {out}: the directory {parent} does not exist")
    return out


@contextlib.contextmanager
def atomic(path: Path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; renamed onto ``path`` when the block ends
    normally, removed when it raises (an interrupt included)."""
    tmp = path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


#: The width of a console that is not a terminal: lines are never wrapped (a pipe to grep, a
#: file).
UNWRAPPED_COLUMNS = 10_000


def console(file: TextIO | None = None, **options: Any) -> Console:
    """A rich console on ``file`` (stdout) whose reader going away (``| head``) raises
    BrokenPipeError for the command line to handle; rich's own handler would exit with 1.
    Off a terminal its lines are not wrapped (rich's default there is 80 columns)."""
    from rich.console import Console

    class _Console(Console):
        def on_broken_pipe(self) -> None:
            raise BrokenPipeError

    target = sys.stdout if file is None else file
    if not target.isatty():
        options.setdefault("width", UNWRAPPED_COLUMNS)
    return _Console(file=file, **options)


@contextlib.contextmanager
def progress(total: float, description: str,
             show: bool | None = None) -> Iterator[Callable[[float], None]]:
    """A transient rich progress bar on stderr, shown only on a terminal (or as ``show``
    says); yields the function to report how much of ``total`` is done."""
    if show is None:
        show = sys.stderr.isatty()
    if not show:
        yield lambda done: None
        return
    from rich.console import Console
    from rich.progress import Progress

    with Progress(console=Console(stderr=True), transient=True) as bar:
        task = bar.add_task(description, total=total)
        yield lambda done: bar.update(task, completed=done)
