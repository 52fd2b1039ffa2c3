"""``archer sim sweep SWEEP.toml``: many scenario runs over a parameter grid, on all cores or a Dask cluster.

:func:`run_sweep` loads nothing itself: give it a :class:`~sim.sweep_spec.Sweep`
(:func:`~sim.sweep_spec.load_sweep`). It validates every point, skips the points the
table (``OUT/results.csv``, :mod:`sim.sweep_table`) already holds for the same sweep
hash, runs the others through :mod:`sim.sweep_exec` (a local Dask cluster, or the
scheduler at ``cluster``: the same worker function, :func:`sim.sweep_worker.run_point`),
appends each row as it arrives (with a progress bar on stderr), and draws the figures
(:mod:`sim.sweep_plots`) from every row of this sweep.

``serial_s`` is the sum of the runs' own wall times (what one core would have taken,
this session's runs only), ``wall_s`` the session's wall time; their ratio is the
speed-up the pool gave.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sim.sweep_exec import open_client, run_tasks
from sim.sweep_plots import write_sweep_figures
from sim.sweep_progress import ProgressBar
from sim.sweep_spec import Sweep, build_tasks
from sim.sweep_table import Table, columns

TABLE_NAME = "results.csv"


@dataclass(frozen=True)
class SweepReport:
    """A finished sweep: its rows in point order, the table and figure paths, and the session's timing."""

    rows: list[dict[str, Any]]
    table: Path
    figures: list[Path]
    ran: int
    skipped: int
    failed: int
    serial_s: float
    wall_s: float

    @property
    def speedup(self) -> float | None:
        """``serial_s / wall_s`` (``None`` when nothing ran)."""
        return self.serial_s / self.wall_s if self.ran and self.wall_s > 0 else None


def run_sweep(
    sweep: Sweep,
    out_dir: Path,
    *,
    cluster: str | None = None,
    workers: int | None = None,
    progress: bool = True,
    figures: bool = True,
) -> SweepReport:
    """Run the sweep's missing points into ``out_dir`` (see the module docstring)."""
    tasks = build_tasks(sweep)
    start = time.monotonic()
    serial = 0.0
    failed = 0
    with Table(out_dir / TABLE_NAME, columns(sweep.axes), sweep.hash) as table:
        todo = [t for t in tasks if t.index not in table.done]
        skipped = len(tasks) - len(todo)
        bar = ProgressBar(len(tasks), skipped=skipped, enabled=progress)

        def on_row(row: dict[str, Any]) -> None:
            nonlocal serial, failed
            table.append({"sweep": sweep.name, **row})
            serial += row["wall_s"] or 0.0
            failed += row["error"] is not None
            bar.update(failed=row["error"] is not None)

        if todo:
            with open_client(cluster, workers) as client:
                run_tasks(client, todo, on_row)
        bar.close()
        rows = [table.done[t.index] for t in tasks]
    wall = time.monotonic() - start
    paths = write_sweep_figures(rows, out_dir, title=sweep.name) if figures else []
    return SweepReport(rows, out_dir / TABLE_NAME, paths, len(todo), skipped, failed, serial, wall)
