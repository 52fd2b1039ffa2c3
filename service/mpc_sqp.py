"""The SQP passes of one MPC update (:meth:`service.mpc.Mpc.update`, step 3), two ways with the
same outcome:

- :func:`sqp_loop`, the reference: per pass :meth:`~service.mpc.Mpc.pass_qp` (the fused native
  pass or the Python builder), the solver and :meth:`~service.mpc.Mpc.rollout`;
- :func:`sqp_native`, the whole loop in one native call (:mod:`service.native_sqp`), taken when
  the fused pass would be on every pass (native rollout, pass and OSQP, no chart change).

Both stop at the first non-finite rollout or failed QP (saved by the update's archive) and book
their times in the update's stages (ms).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from service.mpc_horizon import Horizon, LinearizationPoint
from service.mpc_rollout import Rollout, add_rollout_time
from service.native_sqp import QP_FAILED, NativeSqp, SqpRun
from service.qp_problem import QpProblem, QpSolution
from service.schedule import Schedule
from service.status import QpStatus

if TYPE_CHECKING:
    from service.mpc import Mpc

#: Saves a QP that did not solve: (problem, primal warm start, status) → its file or "".
Archive = Callable[[QpProblem, np.ndarray, QpStatus], str]


def linearization_point(roll: Rollout, sched: Schedule) -> LinearizationPoint:
    """What a pass linearizes about: the rollout's knots and impacts (a rollout is never modified)."""
    impacts = {k: (str(sched.impacts[k]), qv[0], qv[1]) for k, qv in roll.pre.items()}
    return LinearizationPoint(sched.modes, roll.qs, roll.vs, roll.taus, impacts)


@dataclass
class SqpOutcome:
    """The passes of one update: ``good_passes`` (each followed by a finite rollout), the last
    QP's status (or ROLLOUT_NON_FINITE), OSQP iterations in all, the last residuals, the file of
    a QP that failed (or ""), the last good rollout ``roll`` and its ``inputs`` (n, 3) N·m. What
    each pass linearized, built and solved: :meth:`points`, :meth:`problems`, :meth:`solutions`
    (from the native call's buffers on first use)."""

    good_passes: int
    qp_status: QpStatus
    iterations: int
    residuals: tuple[float, float]
    qp_file: str
    roll: Rollout
    inputs: np.ndarray
    sched: Schedule
    run: SqpRun | None = None
    _points: list[LinearizationPoint] | None = field(default=None, repr=False)
    _problems: list[QpProblem] | None = field(default=None, repr=False)
    _solutions: list[QpSolution] | None = field(default=None, repr=False)

    def points(self) -> list[LinearizationPoint]:
        if self._points is None:
            run = self.run
            assert run is not None
            self._points = [linearization_point(run.rollout(k), self.sched) for k in range(run.solved)]
        return self._points

    def problems(self) -> list[QpProblem]:
        if self._problems is None:
            run = self.run
            assert run is not None
            self._problems = [run.problem(k) for k in range(run.solved)]
        return self._problems

    def solutions(self) -> list[QpSolution]:
        if self._solutions is None:
            run = self.run
            assert run is not None
            self._solutions = [run.solution(k) for k in range(run.solved)]
        return self._solutions


def sqp_loop(mpc: Mpc, h: Horizon, inputs: np.ndarray, stages: dict[str, float], archive: Archive) -> SqpOutcome:
    """The passes one by one (the reference)."""
    passes = mpc.config.sqp_iterations
    sched = h.sched
    tic = time.perf_counter()
    roll = mpc.rollout(h.q0, h.v0, inputs, h.forces, sched, passes > 0, h.bases)
    add_rollout_time(stages, roll, time.perf_counter() - tic)
    qp_status = QpStatus.NONE
    qp_file = ""
    iterations = 0
    residuals = (float("nan"), float("nan"))
    good_passes = 0
    points: list[LinearizationPoint] = []
    problems: list[QpProblem] = []
    solutions: list[QpSolution] = []
    for sqp_pass in range(passes):
        if not roll.finite():
            qp_status = QpStatus.ROLLOUT_NON_FINITE
            break
        prob, x0, point, sol = mpc.pass_qp(h, roll, inputs, stages)
        points.append(point)
        problems.append(prob)
        if sol is None:
            tic = time.perf_counter()
            sol = mpc.solver.solve(prob, x0=x0)
            stages["qp_solve"] += (time.perf_counter() - tic) * 1e3
        solutions.append(sol)
        qp_status = sol.status
        iterations += sol.iterations
        residuals = (sol.primal_residual, sol.dual_residual)
        if not sol.ok:
            qp_file = archive(prob, x0, sol.status)
            break
        candidate = np.minimum(np.maximum(mpc.builder.inputs(sol.x), -mpc.u_max), mpc.u_max)
        tic = time.perf_counter()
        last_pass = sqp_pass == passes - 1
        new_roll = mpc.rollout(h.q0, h.v0, candidate, h.forces, sched, not last_pass, h.bases)
        add_rollout_time(stages, new_roll, time.perf_counter() - tic)
        if not new_roll.finite():
            qp_status = QpStatus.ROLLOUT_NON_FINITE
            break
        inputs, roll = candidate, new_roll
        good_passes += 1
    return SqpOutcome(
        good_passes, qp_status, iterations, residuals, qp_file, roll, inputs, sched, None, points, problems, solutions
    )


def sqp_native(
    sqp: NativeSqp, mpc: Mpc, h: Horizon, inputs: np.ndarray, stages: dict[str, float], archive: Archive
) -> SqpOutcome:
    """The passes by one native call (the same kernels in :func:`sqp_loop`'s order)."""
    tic = time.perf_counter()
    mpc.set_pass_horizon(h)
    run = sqp.run(h.q0, h.v0, inputs, h.forces, h.sched.dts, h.bases, h.sched)
    wall_ms = (time.perf_counter() - tic) * 1e3
    passes = sqp.passes
    walls_ms = run.walls * 1e3
    for k in range(run.rollouts_run):
        linearize_ms = float(run.rollouts[k, -1]) * 1e3 if k < passes else 0.0
        stages["linearize"] += linearize_ms
        stages["rollout"] += float(walls_ms[k]) - linearize_ms
    glue_ms = wall_ms - float(walls_ms.sum())  # the call's Python and argument set-up
    for k in range(run.solved):
        model_ms, solve_ms = float(run.seconds[k, 0]) * 1e3, float(run.info[k, 4])
        stages["discretize"] += model_ms
        stages["qp_solve"] += solve_ms
        stages["qp_build"] += float(walls_ms[passes + 1 + k]) - model_ms - solve_ms
    stages["qp_build"] += glue_ms
    qp_file = ""
    if run.stop == QP_FAILED:
        k = run.detail
        qp_file = archive(run.problem(k), run.inputs(k).ravel().copy(), run.solution(k).status)
    good = run.good
    return SqpOutcome(
        good, run.qp_status, run.iterations, run.residuals, qp_file, run.rollout(good), run.inputs(good), h.sched, run
    )
