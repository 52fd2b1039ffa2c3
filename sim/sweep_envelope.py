"""The robustness envelope (``archer bench envelope``): the largest lateral push the closed loop survives.

The fixed, published sweep (:data:`FULL`): hopping in place (``ci_hop``'s start and
sensor noise, ``fixed:10`` plan delay), a push of ``push_duration_s`` (0.1 s) on the torso
in each of 8 directions (0°, 45°, …, 315° in the world xy plane), at each of the 4 hop
phases (:mod:`sim.phases`: lift-off + 20 ms, apex, touchdown, mid-stance; the first such
event at or after 2 s), for each of 5 seeds. Seed ``s`` draws the twin's model error
(torso mass, torso inertia, spring stiffness, wheel torque constant), each scale uniform in
[0.9, 1.1] from ``numpy.random.default_rng(s)``, and seeds the sensor noise. A run lasts
5 s (≥ 2.3 s after the push); it survives when it does not fall (:mod:`sim.metrics`).

Per cell (direction, phase, seed), the largest survived impulse is found by bisection on
[0, ``impulse_max_ns``]: ``lo`` = 0 survives by assumption, ``hi`` = max falls by
assumption; each step runs the midpoint and moves ``lo`` (survived) or ``hi`` (fell, or the
run raised) until ``hi − lo ≤ tolerance_ns``; the cell's figure is ``lo``. A direction's
figure is the minimum over its phases and seeds; ``min`` is the minimum over directions.
Every step of every cell runs at once through :mod:`sim.sweep_exec` (one Dask client).

**Resume** (``table``, :mod:`sim.sweep_table`): every finished run's row is appended and flushed
to the CSV table, keyed by :func:`spec_hash` (the spec and the loaded MPC and lowlevel configs;
not the code: remove the table after changing it) and by its point, ``cell index × steps + step``.
A cell's bisection depends only on its own earlier steps' outcomes, so a re-run replays each
cell's cached steps in order (the same midpoints, the same moves) and runs only the steps after
the last cached one (a step whose worker died is run again): the summary equals an uninterrupted
run's (``serial_s`` counts this session's runs only).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from lowlevel.config import load_lowlevel_config
from service.config import load_mpc_config
from sim.phases import PHASES, Phase
from sim.scenario import parse_scenario
from sim.sweep_exec import open_client, run_tasks
from sim.sweep_plots import plot_largest_impulse
from sim.sweep_progress import ProgressBar
from sim.sweep_spec import PointTask, push_force
from sim.sweep_table import Table, columns

LIFTOFF_DELAY_S = 0.02
#: How a lost worker's row's ``error`` begins (:mod:`sim.sweep_exec`): such a row is run again on resume.
LOST_PREFIX = "worker lost:"
#: The table's parameter columns (:func:`sim.sweep_table.columns`).
ENVELOPE_AXES = ("direction_deg", "phase", "seed", "impulse_ns")


@dataclass(frozen=True)
class EnvelopeSpec:
    """The envelope's sweep (see the module docstring); units deg, N·s, s."""

    directions_deg: tuple[float, ...] = tuple(45.0 * i for i in range(8))
    phases: tuple[Phase, ...] = PHASES
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    impulse_max_ns: float = 40.0
    tolerance_ns: float = 1.0
    model_error_fraction: float = 0.1
    push_duration_s: float = 0.1
    push_after_s: float = 2.0
    duration_s: float = 5.0
    limits: str = "sim"

    @property
    def steps(self) -> int:
        """Bisection steps per cell: ⌈log2(impulse_max / tolerance)⌉."""
        return max(1, math.ceil(math.log2(self.impulse_max_ns / self.tolerance_ns)))


FULL = EnvelopeSpec()
#: ``--quick``: 4 directions, 2 phases, 1 seed, 4 N·s resolution on [0, 32] (3 steps): 24 runs.
QUICK = EnvelopeSpec(
    directions_deg=(0.0, 90.0, 180.0, 270.0), phases=("apex", "touchdown"), seeds=(0,), impulse_max_ns=32.0,
    tolerance_ns=4.0,
)  # fmt: skip


def model_error(seed: int, fraction: float) -> dict[str, float]:
    """The seed's ``[model_error]`` table: four scales uniform in [1 − fraction, 1 + fraction]."""
    rng = np.random.default_rng(seed)
    keys = ("torso_mass_scale", "torso_inertia_scale", "spring_stiffness_scale", "wheel_torque_scale")
    return {k: float(v) for k, v in zip(keys, 1.0 + fraction * rng.uniform(-1.0, 1.0, 4), strict=True)}


@dataclass
class Cell:
    """One (direction, phase, seed) bisection: ``lo`` survived, ``hi`` fell (N·s), the runs it took."""

    direction_deg: float
    phase: Phase
    seed: int
    lo: float
    hi: float
    runs: int = 0
    errors: list[str] = field(default_factory=list)


def _task(spec: EnvelopeSpec, cell: Cell, index: int, impulse_ns: float) -> PointTask:
    table: dict[str, Any] = {
        "scenario": {"name": "envelope", "duration": spec.duration_s, "limits": spec.limits, "seed": cell.seed},
        "initial": {"rpy": [0.02, -0.02, 0.0]},
        "setpoints": [{"t": 0.0, "position": [0.0, 0.0]}],
        "sensors": {"imu_gyro_noise": 0.005, "imu_quat_noise": 0.002, "mocap_noise": 0.0005},
        "model_error": model_error(cell.seed, spec.model_error_fraction),
        "disturbances": [
            {
                "phase": cell.phase,
                "after": spec.push_after_s,
                "delay": LIFTOFF_DELAY_S if cell.phase == "liftoff" else 0.0,
                "duration": spec.push_duration_s,
                "force": list(push_force(impulse_ns, spec.push_duration_s, cell.direction_deg)),
            }
        ],
    }
    params: dict[str, float | int | str] = {
        "direction_deg": cell.direction_deg, "phase": cell.phase, "seed": cell.seed, "impulse_ns": impulse_ns,
    }  # fmt: skip
    return PointTask(
        index, params, parse_scenario(table, source="envelope"), load_mpc_config(), load_lowlevel_config(),
        "mpc", "fixed:10", impulse_ns / spec.push_duration_s,
    )  # fmt: skip


@dataclass(frozen=True)
class Envelope:
    """The bisections' result: the cells, every run's row, the session's serial sum and wall time (s), and how
    many of the rows came from the table (not run again)."""

    spec: EnvelopeSpec
    cells: list[Cell]
    rows: list[dict[str, Any]]
    serial_s: float
    wall_s: float
    from_table: int = 0

    def by_direction(self) -> dict[float, float]:
        """Per direction (deg): the minimum over phases and seeds of the cells' largest survived impulse."""
        return {d: min(c.lo for c in self.cells if c.direction_deg == d) for d in self.spec.directions_deg}

    def by_phase(self) -> dict[str, float]:
        """Per phase: the minimum over directions and seeds."""
        return {p: min(c.lo for c in self.cells if c.phase == p) for p in self.spec.phases}

    def summary(self) -> dict[str, Any]:
        """The benchmark's JSON object (docs/benchmarks.md, ``envelope``)."""
        by_direction = self.by_direction()
        return {
            "largest_survived_impulse_ns": {
                "min": min(by_direction.values()),
                "by_direction": {f"{d:g}": v for d, v in by_direction.items()},
                "by_phase": self.by_phase(),
            },
            "limits": self.spec.limits,
            "points": len(self.rows),
            "seeds": len(self.spec.seeds),
            "phases": list(self.spec.phases),
            "tolerance_ns": self.spec.tolerance_ns,
            "impulse_max_ns": self.spec.impulse_max_ns,
            "failed": sum(1 for r in self.rows if r.get("error") is not None),
            "from_table": self.from_table,
            "serial_s": self.serial_s,
            "wall_s": self.wall_s,
        }


def spec_hash(spec: EnvelopeSpec) -> str:
    """The table key of ``spec``'s runs: the first 16 hex digits of the SHA-256 of the spec and of the
    MPC and lowlevel configs every run loads (a tuning change is a new key, a code change is not)."""
    h = hashlib.sha256(json.dumps(dataclasses.asdict(spec), sort_keys=True).encode())
    h.update(msgspec.json.encode(load_mpc_config()))
    h.update(msgspec.json.encode(load_lowlevel_config()))
    return h.hexdigest()[:16]


def _point(spec: EnvelopeSpec, cell_index: int, cell: Cell) -> int:
    """The table's point of ``cell``'s next step: ``cell index × steps + step``."""
    return cell_index * spec.steps + cell.runs


def _open(spec: EnvelopeSpec, cell: Cell) -> bool:
    return cell.hi - cell.lo > spec.tolerance_ns + 1e-9


def _apply(cell: Cell, row: dict[str, Any]) -> None:
    """Move ``cell``'s bracket by one step's row: ``lo`` up when it survived, ``hi`` down otherwise."""
    cell.runs += 1
    impulse = float(row["impulse_ns"])
    if row["error"] is None and row["fell"] is False:
        cell.lo = impulse
    else:
        cell.hi = impulse
        if row["error"] is not None:
            cell.errors.append(str(row["error"]))


def replay_cached(spec: EnvelopeSpec, cells: list[Cell], done: dict[int, dict[str, Any]]) -> list[dict[str, Any]]:
    """Advance every cell through its cached steps, in order; the rows used."""
    used: list[dict[str, Any]] = []
    for i, cell in enumerate(cells):
        while _open(spec, cell) and (row := done.get(_point(spec, i, cell))) is not None:
            if float(row["impulse_ns"]) != 0.5 * (cell.lo + cell.hi):
                break  # not this bisection's step (cannot happen with the same hash): run it again
            if str(row["error"] or "").startswith(LOST_PREFIX):
                break  # the worker died, not the run (not deterministic): run it again
            _apply(cell, row)
            used.append(row)
    return used


def run_envelope(
    spec: EnvelopeSpec,
    *,
    cluster: str | None = None,
    workers: int | None = None,
    progress: bool = False,
    table: Path | None = None,
) -> Envelope:
    """Bisect every cell (all open cells' next steps at once, :data:`~EnvelopeSpec.steps` rounds at most);
    ``table``: the resume table (see the module docstring; ``None``: nothing kept); ``progress``: a line
    saying how many runs came from the table, then a bar on stderr over the runs (cells × steps)."""
    cells = [
        Cell(d, p, s, 0.0, spec.impulse_max_ns) for d in spec.directions_deg for p in spec.phases for s in spec.seeds
    ]
    key = spec_hash(spec)
    with contextlib.ExitStack() as stack:
        store = stack.enter_context(Table(table, columns(ENVELOPE_AXES), key)) if table is not None else None
        rows = replay_cached(spec, cells, store.done if store is not None else {})
        cached = len(rows)
        total = len(cells) * spec.steps
        if progress and table is not None:
            print(
                f"envelope: {cached} of {total} runs from the table {table} (spec {key}); {total - cached} to run",
                file=sys.stderr, flush=True,
            )  # fmt: skip
        bar = ProgressBar(total, skipped=cached, enabled=progress)
        serial = 0.0
        start = time.monotonic()
        round_rows: list[dict[str, Any]] = []

        def on_row(row: dict[str, Any]) -> None:
            nonlocal serial
            if store is not None:
                store.append({"sweep": "envelope", **row})
            serial += row["wall_s"] or 0.0
            bar.update(failed=row["error"] is not None)
            round_rows.append(row)

        if any(_open(spec, c) for c in cells):
            client = stack.enter_context(open_client(cluster, workers))
            while open_cells := [(i, c) for i, c in enumerate(cells) if _open(spec, c)]:
                tasks = [_task(spec, c, _point(spec, i, c), 0.5 * (c.lo + c.hi)) for i, c in open_cells]
                by_point = {t.index: c for t, (_, c) in zip(tasks, open_cells, strict=True)}
                round_rows.clear()
                run_tasks(client, tasks, on_row)
                for row in round_rows:
                    _apply(by_point[int(row["point"])], row)
                rows.extend(round_rows)
        bar.close()
    rows.sort(key=lambda r: int(r["point"]))
    return Envelope(spec, cells, rows, serial, time.monotonic() - start, cached)


def write_envelope_figure(envelope: Envelope, path: Path) -> Path:
    """The per-direction figure (polar bars, N·s) of the envelope."""
    s = envelope.spec
    title = f"archer bench envelope: {s.limits} limits, min over {len(s.phases)} phases × {len(s.seeds)} seeds"
    return plot_largest_impulse(envelope.by_direction(), path, title)
