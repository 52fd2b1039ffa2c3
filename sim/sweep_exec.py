"""Where sweep points run: a Dask distributed client, local or remote — one code path.

:func:`open_client` gives a :class:`distributed.Client`: with an address, the scheduler
already running there (``tcp://HOST:PORT``, e.g. started with ``dask scheduler`` and
``dask worker`` processes); without one, a :class:`distributed.LocalCluster` of worker
processes on 127.0.0.1 (one single-threaded worker per core by default; HTTP on a free loopback port).
:func:`run_tasks` then submits every task to :func:`sim.sweep_worker.run_point` through
that client, whichever it is, and hands each row back as it completes. A worker that
dies (the future raises instead of returning a row) gives the point an ``error`` row too.

Workers must import this checkout's ``sim`` (the cluster's workers run it from the same
tree); a point's task carries its validated scenario and configs, so workers read no file.
"""

from __future__ import annotations

import contextlib
import os
import socket
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from sim.sweep_spec import PointTask, SweepError
from sim.sweep_worker import METRIC_COLUMNS, run_point

#: Environment of local worker processes: one BLAS thread each (the workers are the parallelism).
WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def default_workers() -> int:
    """The cores this process may run on (its affinity mask)."""
    return max(1, len(os.sched_getaffinity(0)))


@contextlib.contextmanager
def open_client(cluster: str | None = None, workers: int | None = None) -> Iterator[Any]:
    """A Dask client on ``cluster`` (an address) or on a new local cluster of ``workers`` processes."""
    from distributed import Client, LocalCluster

    if cluster is not None:
        try:
            client = Client(cluster, timeout=30)
        except (OSError, TimeoutError) as exc:
            raise SweepError(f"--cluster {cluster}: cannot reach the Dask scheduler: {exc}") from exc
        with client:
            yield client
        return
    n = workers if workers is not None else default_workers()
    for key, value in WORKER_ENV.items():  # inherited by the worker processes
        os.environ.setdefault(key, value)
    with (
        LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address="127.0.0.1:0",  # its HTTP server: loopback, a free port
            silence_logs=40,
        ) as local,
        Client(local) as client,
    ):
        yield client


def _lost_row(task: PointTask, exc: BaseException) -> dict[str, Any]:
    return {
        "point": task.index,
        **task.params,
        "push_force_n": task.push_force_n,
        "push_t_start": None,
        **dict.fromkeys(METRIC_COLUMNS),
        "wall_s": None,
        "host": socket.gethostname(),
        "error": f"worker lost: {type(exc).__name__}: {exc}",
    }


def run_tasks(client: Any, tasks: Sequence[PointTask], on_row: Callable[[dict[str, Any]], None]) -> None:
    """Run every task on ``client``'s workers; ``on_row(row)`` in completion order, once per task."""
    from distributed import as_completed

    if not tasks:
        return
    futures = client.map(run_point, list(tasks), pure=False, key=[f"archer-point-{t.index}" for t in tasks])
    by_key = {f.key: t for f, t in zip(futures, tasks, strict=True)}
    for future in as_completed(futures):
        task = by_key[future.key]
        try:
            row = future.result()
        except Exception as exc:  # a lost worker loses its point, not the sweep
            row = _lost_row(task, exc)
        future.release()
        on_row(row)
