"""sma-hil: hardware-in-the-loop runtime for shape-memory-alloy actuated rigs.

The Python API (:mod:`sma_hil.api`) is here at the top: :func:`run`, :func:`simulate`,
:func:`read_log`, :func:`review`, :func:`load_config`, with :class:`Config`, :class:`Run`
(the run's assembly, for more control) and :class:`Controller` (to bring your own). They load
on first use, so ``import sma_hil`` stays light (the recorder's writer process imports it).
"""

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version
from typing import Any

try:
    __version__ = version("sma-hil")
except PackageNotFoundError:
    __version__ = "0.0.0+source"

#: public name -> the module that defines it
_API = {"run": "api", "simulate": "api", "read_log": "api", "review": "api",
        "load_config": "api", "Config": "config", "Run": "session", "RunOptions": "session",
        "RunOutcome": "session", "Controller": "control", "InputError": "errors"}

__all__ = ["__version__", *_API]


def __getattr__(name: str) -> Any:
    if name not in _API:
        raise AttributeError(f"module 'sma_hil' has no attribute {name!r}")
    return getattr(import_module(f".{_API[name]}", __name__), name)


def __dir__() -> list[str]:
    return sorted(__all__)
