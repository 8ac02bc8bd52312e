"""The compiled kernel: the plant, both filters and a whole offline scenario, compiled with
numba from the same equations as the Python reference (:mod:`sma_hil.plant`,
:mod:`sma_hil.estimation`), which stays the oracle the kernel is tested against.

The backend is chosen once per process by the environment variable ``SMA_HIL_BACKEND``:
``compiled`` (the default) or ``python`` (the reference alone; numba is not imported). Where
the compiled backend cannot load (no numba for the platform, a broken install), the python
backend runs, after one line on stderr. :func:`backend` makes the choice and, for the compiled
backend, loads the plant's step; each compiled filter loads its own entry points when it is
built (:mod:`.warm`), so nothing compiles once a rig's stream has started. On a fresh install
the first load compiles (numba caches the machine code beside the sources).

Modules: :mod:`.layout` (the arrays the kernel works on, and their conversion to the
reference's objects), :mod:`.plant` (the model and its hysteresis memory), :mod:`.filters`
(the coupled and the paper filter) and :mod:`.scenario` (an offline run, plant to controller,
that does not return to Python per sample).
"""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

from ..errors import InputError

#: The environment variable that picks the backend.
ENV = "SMA_HIL_BACKEND"
BACKENDS = ("compiled", "python")

_chosen: str | None = None


def requested() -> str:
    """The backend ``SMA_HIL_BACKEND`` asks for (default ``compiled``)."""
    want = os.environ.get(ENV, "").strip() or "compiled"
    if want not in BACKENDS:
        raise InputError(f"{ENV}={want!r} is not a backend: use 'compiled' or 'python'")
    return want


def backend() -> str:
    """The backend this process runs, ``compiled`` or ``python``; the first call loads the
    compiled kernel (compiling it on a fresh install, loading numba's cache after)."""
    global _chosen
    if _chosen is None:
        want = requested()
        if want == "compiled":
            if _cold():
                print("sma-hil: compiling the kernel for this machine (its first run only: "
                      "about a minute)", file=sys.stderr, flush=True)
            try:
                from .warm import warm_plant

                warm_plant()
            except Exception as exc:  # noqa: BLE001 - any failure to load means: fall back
                reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(
                    exc).__name__
                print(f"sma-hil: warning: the compiled backend cannot load ({reason}); "
                      "running the python backend", file=sys.stderr)
                want = "python"
        _chosen = want
    return _chosen


def use(name: str | None) -> str:
    """Make this process run the backend ``name`` (``compiled`` or ``python``; None: the
    environment's again), as benchmarks and tests that compare the two do; returns the one
    that runs."""
    global _chosen
    if name is not None and name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r} (known: {', '.join(BACKENDS)})")
    _chosen = None
    if name == "python":
        _chosen = name
    elif name == "compiled":
        from .warm import warm_plant

        warm_plant()
        _chosen = name
    return backend()


def compiled() -> bool:
    """True when this process runs the compiled kernel."""
    return backend() == "compiled"


def _cold() -> bool:
    """True when numba has no cached machine code of the kernel beside its sources (a fresh
    install, or sources changed since), so the first load compiles."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return False
    here = Path(__file__).parent
    stamp = here / "__pycache__" / "kernel-sources.sha256"
    return not (stamp.is_file() and any(stamp.parent.glob("plant.plant_step-*.nbi")))


def drop_stale_cache() -> None:
    """Remove numba's cached machine code when any of the kernel's sources changed since it
    was written. numba checks only the source file of each cached function, not the files
    whose functions it compiled in (a scenario's run holds the filters' code): a changed
    filter would otherwise keep running its old code inside the scenario."""
    here = Path(__file__).parent
    digest = hashlib.sha256()
    for source in sorted(here.glob("*.py")):
        digest.update(source.read_bytes())
    cache = here / "__pycache__"
    stamp = cache / "kernel-sources.sha256"
    try:
        if stamp.read_text() == digest.hexdigest():
            return
    except OSError:
        pass
    try:
        for stale in (*cache.glob("*.nbi"), *cache.glob("*.nbc")):
            stale.unlink()
        cache.mkdir(exist_ok=True)
        stamp.write_text(digest.hexdigest())
    except OSError:   # a read-only install: numba keeps its cache elsewhere
        pass
