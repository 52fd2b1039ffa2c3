"""The flip benchmark (``archer bench flips``): the default flip request, pitch and roll, over seeds.

Each run is the request as an operator sends it by default: ``[trajectory] kind = "flip"``,
``axis``, armed ``at`` = 1 s, no ``height`` (the stack fills in
:data:`core.feasibility.FLIP_HEIGHT_DEFAULT_M`), hopping in place from ``ci_flip_roll``'s start and
sensor noise, ``fixed:10`` plan delay, for ``duration_s`` (7.5 s: the turn near 1.7 s, then the
≥ 5 s of hopping :func:`sim.metrics.flip_completed` asks for). A seed draws what it draws in the
envelope (:mod:`sim.sweep_envelope`): the twin's model error (torso mass, torso inertia, spring
stiffness, wheel torque constant, each scale uniform in [1 − ``model_error_fraction``,
1 + ``model_error_fraction``] from :func:`~sim.sweep_envelope.model_error`) and the sensor noise
(the scenario ``seed``). ``model_error_fraction = 0`` leaves the seeds only their sensor noise
(then seed 0 is ``ci_flip_roll`` / the default-request form of ``ci_flip``).

A run is **flown** when its row has no error, the request was not refused, ``flip_completed`` is
true (≥ 330° turned, landed ≤ 20° tilted, ≥ 3 hops and ≥ 5 s after, no fall) and the supervisor
stayed RUNNING (:func:`stayed_running`). Every run goes through :mod:`sim.sweep_exec` (one Dask
client, all cores or ``cluster``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal

from lowlevel.config import load_lowlevel_config
from service.config import load_mpc_config
from sim.scenario import parse_scenario
from sim.sweep_envelope import model_error
from sim.sweep_exec import open_client, run_tasks
from sim.sweep_progress import ProgressBar
from sim.sweep_spec import PointTask

Axis = Literal["pitch", "roll"]


@dataclass(frozen=True)
class FlipBenchSpec:
    """The runs (see the module docstring): every axis × every seed; units s."""

    axes: tuple[Axis, ...] = ("pitch", "roll")
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    model_error_fraction: float = 0.1
    at_s: float = 1.0
    duration_s: float = 7.5
    limits: str = "sim"


DEFAULT = FlipBenchSpec()


def flip_task(spec: FlipBenchSpec, index: int, axis: Axis, seed: int) -> PointTask:
    """The run of the default ``axis`` flip request with ``seed``'s model error and sensor noise."""
    table: dict[str, Any] = {
        "scenario": {"name": f"flip_{axis}", "duration": spec.duration_s, "limits": spec.limits, "seed": seed},
        "trajectory": {"kind": "flip", "axis": axis, "at": spec.at_s},
        "sensors": {"imu_gyro_noise": 0.005, "imu_quat_noise": 0.002, "mocap_noise": 0.0005},
    }
    if spec.model_error_fraction > 0.0:
        table["model_error"] = model_error(seed, spec.model_error_fraction)
    return PointTask(
        index, {"axis": axis, "seed": seed}, parse_scenario(table, source=f"flip bench {axis} seed {seed}"),
        load_mpc_config(), load_lowlevel_config(), "mpc", "fixed:10", None,
    )  # fmt: skip


def stayed_running(transitions: list[list[Any]] | None) -> bool:
    """Whether the supervisor, once RUNNING, entered no other state (``[t, state, reason]`` rows)."""
    states = [row[1] for row in transitions or []]
    return "RUNNING" in states and all(s == "RUNNING" for s in states[states.index("RUNNING") :])


def _seed_result(row: dict[str, Any]) -> dict[str, Any]:
    running = stayed_running(row.get("supervisor_transitions"))
    flown = bool(row["error"] is None and row["refused"] is None and row["flip_completed"] is True and running)
    return {
        "seed": row["seed"],
        "flown": flown,
        "turned_deg": row["flip_turned_deg"],
        "landing_tilt_deg": row["flip_landing_tilt_deg"],
        "max_tilt_deg": row["max_tilt_deg"],
        "stayed_running": running,
        "fell": row["fell"],
        "t_fell": row["t_fell"],
        "hops_after": row["flip_hops_after"],
        "wheel_speed_max": row["flip_wheel_speed_max"],
        "refused": row["refused"],
        "error": row["error"],
    }


@dataclass(frozen=True)
class FlipBench:
    """Every run's row and the session's serial sum and wall time (s)."""

    spec: FlipBenchSpec
    rows: list[dict[str, Any]]
    serial_s: float
    wall_s: float

    def summary(self) -> dict[str, Any]:
        """The benchmark's JSON object (docs/benchmarks.md, ``flips``)."""
        by_axis: dict[str, Any] = {}
        for axis in self.spec.axes:
            seeds = [_seed_result(r) for r in sorted(self.rows, key=lambda r: int(r["seed"])) if r["axis"] == axis]
            by_axis[axis] = {"flown": sum(s["flown"] for s in seeds), "total": len(seeds), "seeds": seeds}
        return {
            "axes": by_axis,
            "flown": sum(a["flown"] for a in by_axis.values()),
            "total": len(self.rows),
            "limits": self.spec.limits,
            "model_error_fraction": self.spec.model_error_fraction,
            "duration_s": self.spec.duration_s,
            "serial_s": self.serial_s,
            "wall_s": self.wall_s,
        }


def run_flip_bench(
    spec: FlipBenchSpec, *, cluster: str | None = None, workers: int | None = None, progress: bool = False
) -> FlipBench:
    """Run every (axis, seed) at once on one Dask client; ``progress``: a bar on stderr."""
    tasks = [flip_task(spec, i, a, s) for i, (a, s) in enumerate((a, s) for a in spec.axes for s in spec.seeds)]
    rows: list[dict[str, Any]] = []
    bar = ProgressBar(len(tasks), enabled=progress)

    def on_row(row: dict[str, Any]) -> None:
        rows.append(row)
        bar.update(failed=row["error"] is not None)

    start = time.monotonic()
    with open_client(cluster, workers) as client:
        run_tasks(client, tasks, on_row)
    bar.close()
    rows.sort(key=lambda r: int(r["point"]))
    return FlipBench(spec, rows, sum(r["wall_s"] or 0.0 for r in rows), time.monotonic() - start)
