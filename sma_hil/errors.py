"""The one exception family the command line turns into one line and exit code 2, and the
options its messages name in the words of whoever called: the command line's flags
(``--log``, ``--force``) or the Python API's arguments (``log=``, ``force=True``).

A message names an option by a placeholder: ``{log}``, ``{force}``, or with the value it
takes, ``{controller=pid}``. ``str(error)`` renders it for the API (the library is called from
Python: ``log=``, ``force=True``, ``controller="pid"``); :meth:`InputError.for_cli` for the
command line (``--log``, ``--force``, ``--controller pid``)::

    raise InputError("{log} runs/a.mcap exists; give {force} to overwrite it")
    # API: log= runs/a.mcap exists; give force=True to overwrite it
    # CLI: --log runs/a.mcap exists; give --force to overwrite it
"""

from __future__ import annotations

import re
from dataclasses import dataclass


@dataclass(frozen=True)
class Option:
    """One option as the two front ends name it."""

    #: the command line's flag: ``--log``, ``-i``
    cli: str
    #: the API's argument: ``log``, ``interface``
    api: str
    #: an on/off option: ``--force`` alone, ``force=True``
    switch: bool = False

    def words(self, cli: bool, value: str | None = None) -> str:
        """The option (with ``value``, when given) for the command line or the API."""
        if cli:
            return self.cli if value is None else f"{self.cli} {value}"
        if self.switch:
            return f"{self.api}=True"
        return f"{self.api}=" if value is None else f"{self.api}={value!r}"


#: Every option a library message may name, by its placeholder's name.
OPTIONS = {
    "log": Option("--log", "log"),
    "force": Option("--force", "force", switch=True),
    "faults": Option("--faults", "faults"),
    "profile": Option("--profile", "profile"),
    "reference": Option("--reference", "reference"),
    "controller": Option("--controller", "controller"),
    "live": Option("--live", "live_view"),
    "can_config": Option("--can-config", "can_config", switch=True),
    "interface": Option("-i", "interface"),
    "channel": Option("-c", "channel"),
    "slcan_pty": Option("--slcan-pty", "slcan_pty", switch=True),
    "out": Option("--out", "out"),
    "plot": Option("--plot", "plot"),
}

_PLACEHOLDER = re.compile(r"\{(\w+)(?:=([^{}]*))?\}")


def render(message: str, cli: bool) -> str:
    """``message`` with its option placeholders in the command line's words (``cli``) or the
    API's; text in braces that names no option is left as it is."""
    def word(match: re.Match[str]) -> str:
        option = OPTIONS.get(match.group(1))
        return match.group(0) if option is None else option.words(cli, match.group(2))

    return _PLACEHOLDER.sub(word, message)


class InputError(Exception):
    """Bad input from the user (a file, an option, a specification); the message is one line.
    ``str()`` is in the API's words, :meth:`for_cli` in the command line's (module
    docstring)."""

    def __init__(self, message: str) -> None:
        super().__init__(message)
        #: the message with its option placeholders
        self.message = message

    def __str__(self) -> str:
        return render(self.message, cli=False)

    def for_cli(self) -> str:
        """The message in the command line's words."""
        return render(self.message, cli=True)
