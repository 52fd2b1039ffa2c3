r"""Benchmark of the MPC update (``archer bench mpc``).

A stream of hopping states is generated in closed loop with the model's own
hybrid dynamics: a drop from 0.6 m with a small tilt, the MPC at ``rate_hz``,
its first input held over each period, integrated with the model layer's
Lie–Euler step (1 ms) and its guards and impact maps; the foot is driven like
the low level does (hold a 30 mm pre-compression in flight, released in stance),
so the robot hops and the stream holds both flight and stance states.

Measured per update, in the same run:

- ``update_ms``: wall time of :meth:`service.mpc.Mpc.update` (N = 20, 2 SQP passes
  by default);
- ``stages_ms``: the update's own per-stage times;
- ``kernel_floor_ms``: the time of only the Pinocchio derivative calls of the same
  update (replayed on the same linearization points: the dynamics derivatives of
  every node and the impact derivatives, for every SQP pass) plus OSQP's own
  update and solve times of its QPs (``QpSolution.osqp_ms``); ``ratio_to_floor`` =
  p50(update) / p50(floor) shows the Python overhead on top of the unavoidable kernels;
- ``update_paced_ms`` (beyond the contract): the same closed loop, continued for another
  ``updates`` at the service's cadence (``rate_hz``, sleeping between updates as the
  service does). On this 2-vCPU VM a thread woken on a CPU that halted while idle runs its
  update slower than one that just ran (measured: p50 4.6–5.1 vs 3.3–3.6 ms, p99 8.6–9.5 vs
  4.3–5.2 ms, same code and states); with the CPU polling when idle (the profiles'
  ``poll_idle_cpus``, which ``archer bench`` applies as root: :mod:`core.affinity`) the gap
  mostly closes (p50 3.2–4.3, p99 4.9–5.5 ms). The service's ``mpc/stats`` see these numbers.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from core import heap, so3
from core.params import Robot, load_robot
from service import dynamics
from service.config import MpcConfig, load_mpc_config
from service.model import FLIGHT, GROUND, TOUCHDOWN, RobotModel
from service.mpc import STAGES, Mpc
from service.mpc_horizon import LinearizationPoint
from service.native_osqp import NativeScreenedQpSolver
from service.reference import HoldReference

#: Pre-compression the simulated low level holds in flight, m (the reference's 30 mm).
FLIGHT_PRECOMPRESSION_M = 0.03
#: Integration step of the benchmark's plant, s.
PLANT_DT_S = 0.001


@dataclass
class PlantState:
    """The benchmark plant's state, with the attributes the MPC reads (``StateLike``)."""

    t: float
    position: np.ndarray
    quat_wxyz: np.ndarray
    velocity: np.ndarray
    angular_velocity_body: np.ndarray
    wheel_angles: np.ndarray
    wheel_speeds: np.ndarray
    foot_deflection: float
    foot_velocity: float
    contact: bool


class HoppingPlant:
    """The model's hybrid dynamics stepped at 1 ms with a low-level-like foot regulation."""

    def __init__(self, rm: RobotModel, tilt_rad: float = 0.05):
        self.rm = rm
        quat = so3.quat_from_rpy_wxyz(tilt_rad, -0.5 * tilt_rad, 0.0)
        self.q = rm.q_from(np.array([0.0, 0.0, 0.6]), quat, np.zeros(3), FLIGHT_PRECOMPRESSION_M)
        self.v = np.zeros(rm.nv)
        self.mode = FLIGHT
        self.t = 0.0

    def foot_force(self) -> float:
        """Cable force (N): PD toward the pre-compression in flight (pull only), released in stance."""
        if self.mode == GROUND:
            return 0.0
        rm = self.rm
        ell, ell_dot = self.q[rm.foot_q], self.v[rm.foot_v]
        f = rm.spring_stiffness * FLIGHT_PRECOMPRESSION_M + 2000.0 * (FLIGHT_PRECOMPRESSION_M - ell) - 40.0 * ell_dot
        return float(np.clip(f, 0.0, rm.robot.foot.cable_force_max))

    def advance(self, u: np.ndarray, duration: float) -> None:
        rm = self.rm
        steps = max(1, round(duration / PLANT_DT_S))
        for _ in range(steps):
            self.q, self.v = dynamics.step(rm, self.mode, self.q, self.v, u, self.foot_force(), PLANT_DT_S)
            self.t += PLANT_DT_S
            if self.mode == FLIGHT:
                if (
                    dynamics.guard_touchdown(rm, self.q, self.v) <= 0.0
                    and rm.foot_contact_velocity(self.q, self.v)[2] < 0
                ):
                    self.v = dynamics.touchdown(rm, self.q, self.v)
                    self.mode = GROUND
                elif self.q[rm.foot_q] < 0.0:
                    self.q[rm.foot_q] = 0.0
                    if self.v[rm.foot_v] < 0.0:
                        self.v = dynamics.liftoff(rm, self.q, self.v)
            elif self.q[rm.foot_q] <= 0.0 and self.v[rm.foot_v] < 0.0:
                self.q[rm.foot_q] = 0.0
                self.v = dynamics.liftoff(rm, self.q, self.v)
                self.mode = FLIGHT

    def state(self) -> PlantState:
        s = self.rm.split(self.q, self.v)
        return PlantState(
            t=self.t,
            position=np.asarray(s["position"]),
            quat_wxyz=np.asarray(s["quat_wxyz"]),
            velocity=np.asarray(s["velocity_world"]),
            angular_velocity_body=np.asarray(s["angular_velocity_body"]),
            wheel_angles=np.asarray(s["wheel_angles"]),
            wheel_speeds=np.asarray(s["wheel_speeds"]),
            foot_deflection=float(s["foot_deflection"]),
            foot_velocity=float(s["foot_velocity"]),
            contact=self.mode == GROUND,
        )


def kernel_ms(rm: RobotModel, points: list[LinearizationPoint]) -> float:
    """Time (ms) of only the Pinocchio derivative calls at the given linearization points."""
    model, data = rm.model, rm.data
    start = time.perf_counter()
    for point in points:
        for k in range(len(point.taus)):
            q, v, tau = point.qs[k], point.vs[k], point.taus[k]
            if point.modes[k] == FLIGHT:
                pin.computeABADerivatives(model, data, q, v, tau)
            else:
                pin.constraintDynamics(model, data, q, v, tau, rm.contact_models, rm.contact_datas, rm.prox_settings)
                pin.computeConstraintDynamicsDerivatives(
                    model, data, rm.contact_models, rm.contact_datas, rm.prox_settings
                )
        for kind, q, v in point.impacts.values():
            if kind == TOUCHDOWN:
                pin.impulseDynamics(model, data, q, v, rm.contact_models, rm.contact_datas, 0.0, rm.prox_settings)
                pin.computeImpulseDynamicsDerivatives(
                    model, data, rm.contact_models, rm.contact_datas, 0.0, rm.prox_settings
                )
            else:
                e = np.zeros(rm.nv)
                e[rm.foot_v] = 1.0
                pin.computeABADerivatives(rm.model_zero_gravity, rm.data_zero_gravity, q, np.zeros(rm.nv), e)
    return (time.perf_counter() - start) * 1e3


def _pct(values: list[float]) -> dict[str, float]:
    arr = np.asarray(values, dtype=float)
    return {"p50": round(float(np.percentile(arr, 50)), 4), "p99": round(float(np.percentile(arr, 99)), 4)}


@dataclass
class MpcBenchRun:
    """One benchmark run: the JSON-ready ``summary`` (:func:`run_mpc_bench`) and, per measured update
    of the unpaced stream, the plant's time ``t_s`` (s), ``update_ms``, ``floor_ms`` (its kernel
    floor), ``contact`` (the state was in stance) and ``impacts`` (impacts in the horizon of its
    first SQP pass); ``paced_ms`` for the paced stream."""

    summary: dict[str, Any]
    t_s: np.ndarray
    update_ms: np.ndarray
    floor_ms: np.ndarray
    contact: np.ndarray
    impacts: np.ndarray
    paced_ms: np.ndarray


def run_mpc_bench(
    updates: int,
    warmup: int = 10,
    robot: Robot | None = None,
    config: MpcConfig | None = None,
) -> MpcBenchRun:
    """Run ``updates`` closed-loop MPC updates on the hopping plant, then ``updates`` more paced at
    ``rate_hz``: the JSON-ready summary and the per-update series (for
    :func:`service.bench_plot.plot_mpc_bench`).

    Extra summary keys beyond the contract: ``update_paced_ms`` (module docstring),
    ``stance_fraction`` (of measured updates), ``flagged`` (count), ``hops`` (touchdowns seen),
    ``max_tilt_deg``, ``formulation``, ``chart``, ``rollout`` (the rollout implementation).
    """
    robot = robot if robot is not None else load_robot("sim")
    config = config if config is not None else load_mpc_config()
    mpc = Mpc(robot, config)
    plant = HoppingPlant(mpc.rm)
    reference = HoldReference((0.0, 0.0))
    period = 1.0 / config.rate_hz
    t_s: list[float] = []
    update_ms: list[float] = []
    floor_ms: list[float] = []
    contact: list[bool] = []
    impacts: list[int] = []
    stage_ms: dict[str, list[float]] = {s: [] for s in STAGES}
    flagged = 0
    hops = 0
    max_tilt = 0.0
    was_ground = False
    heap.settle()  # as the service does before its loop (service/node.py)
    for i in range(updates + warmup):
        state = plant.state()
        tic = time.perf_counter()
        result = mpc.update(state, reference)
        elapsed = (time.perf_counter() - tic) * 1e3
        floor = kernel_ms(mpc.rm, mpc.last_points) + sum(s.osqp_ms for s in mpc.last_qp_solutions)
        if i >= warmup:
            t_s.append(state.t)
            update_ms.append(elapsed)
            floor_ms.append(floor)
            contact.append(bool(state.contact))
            impacts.append(len(mpc.last_points[0].impacts) if mpc.last_points else 0)
            for s in STAGES:
                stage_ms[s].append(result.stages_ms[s])
            flagged += int(result.flagged)
        plant.advance(result.inputs[0], period)
        if plant.mode == GROUND and not was_ground:
            hops += 1
        was_ground = plant.mode == GROUND
        max_tilt = max(max_tilt, math.degrees(so3.tilt_angle_wxyz(plant.state().quat_wxyz)))
    paced_ms: list[float] = []
    next_t = time.perf_counter()
    for _ in range(updates):
        next_t += period
        pause = next_t - time.perf_counter()
        if pause > 0.0:
            time.sleep(pause)
        state = plant.state()
        tic = time.perf_counter()
        result = mpc.update(state, reference)
        paced_ms.append((time.perf_counter() - tic) * 1e3)
        plant.advance(result.inputs[0], period)
    p50_update = float(np.percentile(update_ms, 50))
    p50_floor = float(np.percentile(floor_ms, 50))
    summary = {
        "update_ms": _pct(update_ms),
        "stages_ms": {s: _pct(v) for s, v in stage_ms.items()},
        "kernel_floor_ms": _pct(floor_ms),
        "ratio_to_floor": round(p50_update / p50_floor, 3) if p50_floor > 0 else None,
        "update_paced_ms": _pct(paced_ms),
        "N": config.horizon,
        "sqp_iterations": config.sqp_iterations,
        "updates": updates,
        "stance_fraction": round(sum(contact) / max(updates, 1), 3),
        "flagged": flagged,
        "hops": hops,
        "max_tilt_deg": round(max_tilt, 2),
        "formulation": config.formulation,
        "chart": config.chart,
        "rollout": config.rollout,
        "osqp": "native" if isinstance(mpc.solver, NativeScreenedQpSolver) else "python",
    }
    return MpcBenchRun(
        summary=summary,
        t_s=np.asarray(t_s),
        update_ms=np.asarray(update_ms),
        floor_ms=np.asarray(floor_ms),
        contact=np.asarray(contact, dtype=bool),
        impacts=np.asarray(impacts, dtype=int),
        paced_ms=np.asarray(paced_ms),
    )
