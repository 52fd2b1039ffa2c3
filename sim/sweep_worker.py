"""The function every sweep worker runs: one point (:class:`~sim.sweep_spec.PointTask`) → one table row.

The same function runs in a local Dask worker process and on a remote cluster's
worker (:mod:`sim.sweep_exec`); it reads no file (the task carries the validated
scenario and configs) and never raises for the point's own failure: an exception
becomes the row's ``error`` (``"Type: message"``) with empty metrics, so one bad point
never loses the others.
"""

from __future__ import annotations

import socket
import time
from typing import Any

import numpy as np

from sim.harness import DelayModel, RunOptions, run_scenario
from sim.metrics import FLIP_KEYS, METRIC_KEYS
from sim.sweep_spec import PointTask

#: Columns every row has after the parameters: the push as applied, the metrics, then the run's own.
PUSH_COLUMNS = ("push_force_n", "push_t_start")
METRIC_COLUMNS = (*METRIC_KEYS, *FLIP_KEYS)
RUN_COLUMNS = ("wall_s", "host", "error")
#: Columns that depend on the machine's speed or placement (not compared across runs).
TIMING_COLUMNS = frozenset({"mpc_solve_ms_p50", "mpc_solve_ms_p99", "realtime_factor", "wall_s", "host"})


def run_point(task: PointTask) -> dict[str, Any]:
    """Run one point; its row (parameters, push, metrics, ``wall_s`` s, ``host``, ``error``)."""
    row: dict[str, Any] = {"point": task.index, **task.params, "push_force_n": task.push_force_n}
    start = time.perf_counter()
    try:
        options = RunOptions(controller=task.controller, delay=DelayModel.parse(task.delay))
        result = run_scenario(task.scenario, options, mpc_config=task.mpc_config, lowlevel_config=task.lowlevel_config)
        pushed = np.flatnonzero(np.any(result.log.disturbance != 0.0, axis=1))
        row["push_t_start"] = float(result.log.t[pushed[0]]) if pushed.size else None
        row.update({k: result.metrics.get(k) for k in METRIC_COLUMNS})
        row["error"] = None
    except Exception as exc:  # the point's failure is its result; the sweep goes on
        row["push_t_start"] = None
        row.update(dict.fromkeys(METRIC_COLUMNS))
        row["error"] = f"{type(exc).__name__}: {exc}"
    row["wall_s"] = time.perf_counter() - start
    row["host"] = socket.gethostname()
    return row
