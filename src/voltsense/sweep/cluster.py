"""The Dask cluster a sweep runs on: a LocalCluster by default, or an existing scheduler.

Each worker is one process with one thread, and numerical libraries are held to one thread
in it (``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS``, ``MKL_NUM_THREADS`` = 1 in the workers'
environment, and :mod:`threadpoolctl` in every worker, those of an external cluster included):
a run is single-threaded, and the parallelism is across runs.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from typing import Any

from distributed import Client, LocalCluster
from distributed.diagnostics.plugin import WorkerPlugin

from voltsense.errors import ConfigError

__all__ = ["THREAD_ENV", "SingleThreadedNumerics", "open_client"]

#: Environment of each worker process: one BLAS/OpenMP thread.
THREAD_ENV: dict[str, str] = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
}


class SingleThreadedNumerics(WorkerPlugin):
    """Hold the worker's BLAS and OpenMP pools to one thread (and what it spawns, via the
    environment). Registered on every worker of the sweep's cluster."""

    name = "voltsense-single-threaded-numerics"

    def setup(self, worker: Any) -> None:
        os.environ.update(THREAD_ENV)
        from threadpoolctl import threadpool_limits

        self._limits = threadpool_limits(limits=1)


def default_workers() -> int:
    """One worker per core."""
    return os.cpu_count() or 1


@contextlib.contextmanager
def open_client(
    *, scheduler: str | None = None, workers: int | None = None, timeout_s: float = 30.0
) -> Iterator[Client]:
    """A Dask client on ``scheduler`` (``tcp://HOST:PORT``), or on a new LocalCluster of
    ``workers`` single-threaded processes (default: one per core) on the loopback interface.

    Raises
    ------
    ConfigError
        If both are given, ``workers < 1``, or the scheduler cannot be reached.
    """
    if scheduler is not None and workers is not None:
        raise ConfigError(
            "workers: the workers of an existing cluster are its own; give --scheduler or "
            "--workers, not both"
        )
    if workers is not None and workers < 1:
        raise ConfigError(f"workers: {workers} is out of range; allowed: >= 1")
    with contextlib.ExitStack() as stack:
        if scheduler is None:
            cluster = stack.enter_context(
                LocalCluster(
                    n_workers=workers or default_workers(),
                    threads_per_worker=1,
                    processes=True,
                    host="127.0.0.1",
                    dashboard_address=None,
                    # no dashboard; the scheduler's small HTTP server (health, metrics) on
                    # any free loopback port rather than 8787, which another cluster may hold
                    scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                    env=dict(THREAD_ENV),
                )
            )
            client = stack.enter_context(Client(cluster))
        else:
            try:
                client = stack.enter_context(Client(scheduler, timeout=timeout_s))
            except (OSError, TimeoutError) as exc:
                raise ConfigError(
                    f"scheduler: cannot reach {scheduler!r} within {timeout_s:g} s: {exc}"
                ) from None
        client.register_plugin(SingleThreadedNumerics())
        yield client
