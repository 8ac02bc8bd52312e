"""sma-hil: hardware-in-the-loop runtime for shape-memory-alloy actuated rigs."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("sma-hil")
except PackageNotFoundError:
    __version__ = "0.0.0+source"
