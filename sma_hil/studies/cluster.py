"""The Dask client studies run on, and identify too: a LocalCluster of worker processes on the
loopback interface, or any running scheduler."""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator, Sequence
from typing import Any

from ..errors import InputError


@contextlib.contextmanager
def connect(scheduler: str | None = None, workers: int | None = None
            ) -> Iterator[tuple[Any, str]]:
    """A dask.distributed client on the scheduler, or on a LocalCluster of single-thread
    processes on the loopback interface (no dashboard, no worker profiler); and what it is, in
    words."""
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise InputError(f"cannot reach the scheduler {scheduler}: {exc}") from None
        with client:
            n = len(client.scheduler_info()["workers"])
            yield client, f"the scheduler {scheduler} ({n} workers now)"
        return
    import dask

    n = workers or os.cpu_count() or 1
    # no dashboard, so no reader of the workers' statistical profiler (a few % of a cell); the
    # scheduler's HTTP server (health, metrics), which it starts anyway, on a free loopback
    # port rather than dask's 8787, where a second cluster's warned mid-progress that the port
    # was taken
    with dask.config.set({"distributed.worker.profile.enabled": False}), \
            LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                         dashboard_address=None, silence_logs=logging.ERROR,
                         scheduler_kwargs={"dashboard": False,
                                           "dashboard_address": "127.0.0.1:0"}) as cluster, \
            Client(cluster) as client:
        yield client, f"a local cluster of {n} worker process{'es' if n > 1 else ''}"


def worker_deaths(keys: Sequence[str], dask_scheduler: Any = None) -> dict[str, int]:
    """On the scheduler (``Client.run_on_scheduler``): how many times a worker died while it
    held each of these tasks (the scheduler's ``suspicious`` count)."""
    tasks = dask_scheduler.tasks
    return {k: tasks[k].suspicious for k in keys if k in tasks}
