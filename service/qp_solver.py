r"""The OSQP executor of the MPC's QPs (:mod:`service.qp`): set up once per pattern, update
values, warm start; the screened solver that drops the rarely active wheel-rate rows.

Tolerances (``configs/mpc.toml``): eps_abs = eps_rel = 1e-6, check_termination 5.
On 300 QPs of a 150-update hopping run the warm-started u₀ differed from a 1e-10
solve by a median 4e-7 and at most 3.7e-4 N·m (at 1e-5: max 8e-5; at 1e-4: max
1.4e-3 N·m, the platform note's effect). The median QP stops at the first
termination check (5 iterations, p90 10), so the tight setting is nearly free;
checking every 5 instead of 10 iterations cut the solve stage by ≈ 0.1 ms.
One Ruiz scaling pass (``scaling = 1``) instead of OSQP's 10: a value update re-runs the
equilibration before refactoring, 0.22 → 0.13 ms per update on 200 of these QPs, with the
same warm-started iterations (9.9 vs 10.1) and u₀ closer to the tight solve (max 4e-5 vs
2e-4 N·m on 20 cold solves).
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import numpy as np
import osqp

from service.qp_problem import CscArrays, Formulation, QpProblem, QpSolution
from service.status import QpStatus

#: OSQP's infinity (bounds beyond it are clipped to it, as ``osqp.OSQP.update`` does).
_OSQP_INFTY = float(osqp.constant("OSQP_INFTY"))


#: OSQP ``scaling`` (Ruiz passes) per formulation when the config leaves it unset (module docstring).
QP_SCALING: dict[str, int] = {"condensed": 1, "sparse": 10}


def solver_settings(formulation: Formulation, settings: dict[str, Any]) -> dict[str, Any]:
    """``settings`` with the formulation's default ``scaling`` unless it sets one."""
    return {"scaling": QP_SCALING[formulation], **settings}


class QpSolver:
    """OSQP executor: set up once per sparsity pattern, then ``update`` values and warm start.

    ``settings`` are OSQP 1.1 setup keywords (``service.config.OsqpConfig.settings()``).
    The solver keeps OSQP's internal iterate between calls (warm start across
    SQP iterations and MPC updates); :meth:`solve` can override it with a guess.
    """

    def __init__(self, settings: dict[str, Any]):
        self.settings = dict(settings)
        self._solver: osqp.OSQP | None = None
        self._p_pattern: tuple[np.ndarray, np.ndarray] | None = None
        self._a_pattern: tuple[np.ndarray, np.ndarray] | None = None
        self._a_data: np.ndarray | None = None  # A's values in OSQP (a copy), to skip updating equal ones
        self.setups = 0
        #: value updates that left A as it was (its values equal the previous QP's)
        self.a_unchanged = 0

    def reset(self) -> None:
        """Forget the factorization and the warm start (the next solve sets up afresh)."""
        self._solver = None
        self._p_pattern = None
        self._a_pattern = None
        self._a_data = None

    def _same_pattern(self, problem: QpProblem) -> bool:
        if self._p_pattern is None or self._a_pattern is None:
            return False
        return _same(self._p_pattern, problem.P_csc) and _same(self._a_pattern, problem.A_csc)

    def solve(self, problem: QpProblem, x0: np.ndarray | None = None, y0: np.ndarray | None = None) -> QpSolution:
        """Solve ``problem``; ``x0``/``y0`` warm start (None keeps OSQP's previous iterate)."""
        start = time.perf_counter()
        solver = self._solver
        fresh = solver is None or not self._same_pattern(problem)
        if solver is None or fresh:
            solver = osqp.OSQP()
            solver.setup(problem.P, problem.q, problem.A, problem.l, problem.u, **self.settings)
            self._solver = solver
            self._p_pattern = (problem.P_csc.indices, problem.P_csc.indptr)
            self._a_pattern = (problem.A_csc.indices, problem.A_csc.indptr)
            self._a_data = problem.A_csc.data.copy()
            self.setups += 1
        ext = getattr(solver, "_solver", None)  # the compiled solver behind osqp.OSQP's Python wrapper
        if ext is None:
            if not fresh:
                solver.update(q=problem.q, l=problem.l, u=problem.u, Px=problem.P_csc.data, Ax=problem.A_csc.data)
            if x0 is not None or y0 is not None:
                solver.warm_start(x=x0, y=y0)
            res = solver.solve(raise_error=False)
            x_raw, y_raw, info = res.x, res.y, res.info
        else:
            # The wrapper's update/solve minus its per-call bookkeeping (constant look-ups, the
            # derivative cache, an info namespace): the same calls into the solver.
            # A's values are given only when they changed (the screened QP's input rows never do).
            if not fresh:
                ext.update_data_vec(
                    q=problem.q, l=np.maximum(problem.l, -_OSQP_INFTY), u=np.minimum(problem.u, _OSQP_INFTY)
                )
                a_data = problem.A_csc.data
                if self._a_data is not None and np.array_equal(a_data, self._a_data):
                    self.a_unchanged += 1
                    ext.update_data_mat(P_x=problem.P_csc.data, P_i=None, A_x=None, A_i=None)
                else:
                    self._a_data = a_data.copy()
                    ext.update_data_mat(P_x=problem.P_csc.data, P_i=None, A_x=a_data, A_i=None)
            if x0 is not None or y0 is not None:
                ext.warm_start(x0, y0)
            ext.solve()
            info = ext.info
            x_raw, y_raw = ext.solution.x, ext.solution.y
        solve_ms = (time.perf_counter() - start) * 1e3
        x = np.array(x_raw, dtype=float)
        y = np.array(y_raw, dtype=float)
        status = QpStatus.of_osqp(info.status_val)
        ok = status == QpStatus.SOLVED and bool(np.isfinite(x).all())
        prepare_s = info.setup_time if fresh else info.update_time
        osqp_ms = (prepare_s + info.solve_time + info.polish_time) * 1e3
        if not ok:
            # a failed solve leaves OSQP's iterate unusable as a warm start
            self.reset()
        return QpSolution(
            x=x,
            y=y,
            status=status,
            iterations=int(info.iter),
            primal_residual=float(info.prim_res),
            dual_residual=float(info.dual_res),
            solve_ms=solve_ms,
            ok=ok,
            osqp_ms=osqp_ms,
        )


class RowSplit:
    """A fixed CSC pattern's rows split at ``m``: the rows above as a CSC pattern of their own,
    and the entries below for the product ``A[m:] x`` (index maps computed once per pattern)."""

    def __init__(self, a: CscArrays, m: int):
        rows = a.indices
        cols = np.repeat(np.arange(a.shape[1]), np.diff(a.indptr))
        top = rows < m
        self.m = m
        self.n_bottom = a.shape[0] - m
        self.pattern = (a.indices, a.indptr)
        self._top_take = np.flatnonzero(top)
        self._top_indices = rows[top]
        self._top_indptr = np.concatenate([[0], np.cumsum(np.bincount(cols[top], minlength=a.shape[1]))]).astype(
            np.int64
        )
        self._top_shape = (m, a.shape[1])
        self._bottom_take = np.flatnonzero(~top)
        self._bottom_rows = rows[~top] - m
        self._bottom_cols = cols[~top]

    def top(self, a: CscArrays) -> CscArrays:
        """Rows ``0 … m−1`` of ``a`` (of this pattern); the pattern arrays are shared between calls."""
        return CscArrays(np.take(a.data, self._top_take), self._top_indices, self._top_indptr, self._top_shape)

    def bottom_product(self, a: CscArrays, x: np.ndarray) -> np.ndarray:
        """``A[m:] @ x`` for ``a`` of this pattern."""
        weights = np.take(a.data, self._bottom_take) * np.take(x, self._bottom_cols)
        return np.bincount(self._bottom_rows, weights=weights, minlength=self.n_bottom)


class ScreenedQpSolver:
    """A :class:`QpSolver` for QPs whose rows from ``first_screened`` on are rarely active
    (the MPC's wheel-rate bounds): it first solves the QP without them; a solution that
    satisfies them is the full QP's solution too (the optimum of a relaxation that is
    feasible for the original), returned with ``screened = True`` and zero multipliers
    for those rows. Otherwise the full QP is solved (its own warm-started OSQP); the
    outcome then reports both solves' time and iterations.

    Measured (this machine, 300 MPC QPs of a hopping run, condensed, N = 20): 88 µs per
    warm-started solve without the 60 wheel rows vs 168 µs with them, same iterations;
    the bounds were never active.
    """

    def __init__(self, settings: dict[str, Any], first_screened: int):
        self.settings = dict(settings)
        self.first_screened = first_screened
        self.relaxed = QpSolver(settings)
        self.full = QpSolver(settings)
        self._split: RowSplit | None = None
        self.full_solves = 0

    def _row_split(self, a: CscArrays) -> RowSplit:
        split = self._split
        if split is None or not _same(split.pattern, a) or split.m != self.first_screened:
            split = self._split = RowSplit(a, self.first_screened)
        return split

    def solve(self, problem: QpProblem, x0: np.ndarray | None = None) -> QpSolution:
        """Solve ``problem`` (see the class docstring); ``x0`` warm-starts the primal."""
        m = self.first_screened
        if m >= problem.A_csc.shape[0]:
            return self.full.solve(problem, x0=x0)
        split = self._row_split(problem.A_csc)
        relaxed = QpProblem(problem.P_csc, problem.q, split.top(problem.A_csc), problem.l[:m], problem.u[:m])
        sol = self.relaxed.solve(relaxed, x0=x0)
        if sol.ok:
            ax = split.bottom_product(problem.A_csc, sol.x)
            if bool((ax >= problem.l[m:]).all()) and bool((ax <= problem.u[m:]).all()):
                y = np.concatenate([sol.y, np.zeros(split.n_bottom)])
                return replace(sol, y=y, screened=True)
        self.full_solves += 1
        full = self.full.solve(problem, x0=x0)
        return replace(
            full,
            iterations=full.iterations + sol.iterations,
            solve_ms=full.solve_ms + sol.solve_ms,
            osqp_ms=full.osqp_ms + sol.osqp_ms,
        )


def _same(pattern: tuple[np.ndarray, np.ndarray], m: CscArrays) -> bool:
    """``m`` has the pattern ``(indices, indptr)`` (the same objects, or equal arrays)."""
    indices, indptr = pattern
    if m.indices is indices and m.indptr is indptr:
        return True
    return np.array_equal(indptr, m.indptr) and np.array_equal(indices, m.indices)


def solve_once(problem: QpProblem, settings: dict[str, Any]) -> QpSolution:
    """Solve ``problem`` from a cold start with ``settings`` (tests, saved-QP replays)."""
    return QpSolver(settings).solve(problem)
