"""One MPC update's outcome (:class:`MpcResult`: the plan and its statistics) and the previous
plan shifted in time (:func:`shift_plan`, the flagged plan of a failed update)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.status import PlanStatus, QpStatus


def _rows(a: np.ndarray) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(r) for r in np.asarray(a, dtype=float).tolist())


@dataclass
class MpcResult:
    """One MPC update's plan and statistics.

    Per knot (N+1): ``times`` absolute robot times (s), ``modes``, ``positions`` (world,
    m), ``quats_wxyz`` (body → world), ``velocities`` (world, m/s),
    ``angular_velocities_body`` (rad/s). Per interval (N): ``inputs`` wheel torques
    (N·m). ``status``: ``"solved"``, ``"partial"`` (a later SQP pass failed; the last
    good inputs kept), ``"shifted"`` (the previous plan shifted in time) or
    ``"fallback"`` (zero-input rollout: no previous plan). ``flagged`` is True for
    ``"shifted"`` and ``"fallback"``. ``solve_ms`` wall time of the update (ms),
    ``stages_ms`` per stage summed over SQP passes, ``iterations`` OSQP iterations
    summed, residuals of the last QP.
    """

    t: float
    times: np.ndarray
    modes: tuple[str, ...]
    positions: np.ndarray
    quats_wxyz: np.ndarray
    velocities: np.ndarray
    angular_velocities_body: np.ndarray
    inputs: np.ndarray
    status: PlanStatus
    flagged: bool
    qp_status: QpStatus
    iterations: int
    primal_residual: float
    dual_residual: float
    solve_ms: float
    stages_ms: dict[str, float]
    sqp_iterations: int
    deadline: float
    #: the file of this update's QP that did not solve (:class:`service.qp_archive.QpArchive`), or ""
    qp_file: str = ""

    def plan_fields(self) -> dict[str, Any]:
        """Exactly the wire ``Plan`` fields (plain Python floats and tuples)."""
        return {
            "t": float(self.t),
            "times": tuple(float(x) for x in self.times),
            "modes": tuple(self.modes),
            "positions": _rows(self.positions),
            "quats_wxyz": _rows(self.quats_wxyz),
            "velocities": _rows(self.velocities),
            "angular_velocities_body": _rows(self.angular_velocities_body),
            "inputs": _rows(self.inputs),
            "status": self.status.value,
            "flagged": bool(self.flagged),
            "deadline": float(self.deadline),
        }

    def stats_fields(self) -> dict[str, Any]:
        """The ``MpcStats`` fields this update determines (non-finite residuals → None)."""

        def finite(x: float) -> float | None:
            return float(x) if math.isfinite(x) and x >= 0.0 else None

        return {
            "solve_ms": float(self.solve_ms),
            "stages_ms": {k: float(v) for k, v in self.stages_ms.items()},
            "status": self.status.value,
            "qp_status": self.qp_status.value,
            "iterations": int(self.iterations),
            "sqp_iterations": int(self.sqp_iterations),
            "primal_residual": finite(self.primal_residual),
            "dual_residual": finite(self.dual_residual),
            "flagged": bool(self.flagged),
        }


def shift_plan(prev: MpcResult, t: float) -> MpcResult:
    """``prev`` advanced to time ``t``: knots before the interval containing t dropped, the
    end padded by repeating the last knot (at the last step length) with zero inputs;
    ``status = "shifted"``, ``flagged = True``."""
    n = len(prev.inputs)
    i0 = int(np.clip(np.searchsorted(prev.times, t, side="right") - 1, 0, n))
    keep = n + 1 - i0
    last_dt = float(prev.times[-1] - prev.times[-2]) if n >= 1 else 0.01
    times = np.concatenate([prev.times[i0:], prev.times[-1] + last_dt * np.arange(1, i0 + 1)])

    def pad(a: np.ndarray) -> np.ndarray:
        return np.concatenate([a[i0:], np.repeat(a[-1:], n + 1 - keep, axis=0)])

    modes = tuple(prev.modes[i0:]) + (prev.modes[-1],) * i0
    inputs = np.concatenate([prev.inputs[i0:], np.zeros((i0, 3))])
    return MpcResult(
        t=t,
        times=times,
        modes=modes,
        positions=pad(prev.positions),
        quats_wxyz=pad(prev.quats_wxyz),
        velocities=pad(prev.velocities),
        angular_velocities_body=pad(prev.angular_velocities_body),
        inputs=inputs,
        status=PlanStatus.SHIFTED,
        flagged=True,
        qp_status=prev.qp_status,
        iterations=0,
        primal_residual=math.nan,
        dual_residual=math.nan,
        solve_ms=0.0,
        stages_ms=dict(prev.stages_ms),
        sqp_iterations=prev.sqp_iterations,
        deadline=prev.deadline,
    )
