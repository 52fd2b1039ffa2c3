"""The screened QP solve in one native call (service.native_osqp, service/native_osqp.cpp) against
the osqp Python API path it replaces (service.qp_solver.ScreenedQpSolver, the same compiled OSQP),
on the MPC's own closed-loop QPs, a failing QP, and its fallbacks."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import msgspec
import numpy as np
import pytest
import scipy.sparse as sp

from core.params import load_robot
from service.bench import HoppingPlant
from service.config import OsqpConfig, load_mpc_config
from service.model import GROUND
from service.mpc import Mpc
from service.native import NativeError, library_path
from service.native_osqp import NativeScreenedQpSolver, open_solver
from service.qp_problem import CscArrays, QpProblem, QpSolution
from service.qp_solver import ScreenedQpSolver, solver_settings
from service.reference import HoldReference
from service.status import PlanStatus, QpStatus

ROBOT = load_robot("sim")
CONFIG = load_mpc_config()


@dataclass
class _Both:
    """The MPC's solver for the test: the native solve (what the MPC uses) and, on the same QP and
    warm start, the Python path's own solver state, both recorded."""

    native: NativeScreenedQpSolver
    python: ScreenedQpSolver
    pairs: list[tuple[QpSolution, QpSolution]] = field(default_factory=list)

    @property
    def settings(self) -> dict[str, object]:
        return self.native.settings

    def solve(self, problem: QpProblem, x0: np.ndarray | None = None) -> QpSolution:
        got = self.native.solve(problem, x0=x0)
        self.pairs.append((got, self.python.solve(problem, x0=x0)))
        return got


def _assert_same_solution(got: QpSolution, want: QpSolution, what: str) -> None:
    assert (got.status, got.ok, got.screened, got.iterations) == (want.status, want.ok, want.screened, want.iterations)
    assert got.x.shape == want.x.shape and got.y.shape == want.y.shape
    # the same OSQP on the same data and iterate: equal far inside its tolerance (eps 1e-6)
    np.testing.assert_allclose(got.x, want.x, rtol=0.0, atol=1e-12, err_msg=f"{what} x")
    np.testing.assert_allclose(got.y, want.y, rtol=0.0, atol=1e-12, err_msg=f"{what} y")
    assert got.primal_residual == pytest.approx(want.primal_residual, rel=1e-9, abs=1e-15)
    assert got.dual_residual == pytest.approx(want.dual_residual, rel=1e-9, abs=1e-15)


def test_the_native_solve_equals_the_python_path_on_both_passes_of_160_closed_loop_updates() -> None:
    """Both SQP passes of 160 closed-loop hopping updates (flight, stance, impacts): the native
    solve's status, iterations, screening, x and y equal the osqp Python API's, the solvers fed
    the same QPs and warm starts in the same order (so their warm iterates stay in step)."""
    m = Mpc(ROBOT, CONFIG)
    assert isinstance(m.solver, NativeScreenedQpSolver)
    both = _Both(m.solver, ScreenedQpSolver(m.solver.settings, m.builder.wheel_rows_start))
    m.solver = both  # type: ignore[assignment]
    plant = HoppingPlant(m.rm)
    reference = HoldReference((0.0, 0.0))
    stance = 0
    for _ in range(160):
        result = m.update(plant.state(), reference)
        assert result.status == PlanStatus.SOLVED
        stance += plant.mode == GROUND
        plant.advance(result.inputs[0], 1.0 / CONFIG.rate_hz)
    assert len(both.pairs) == 2 * 160 and stance > 5
    for k, (got, want) in enumerate(both.pairs):
        _assert_same_solution(got, want, f"QP {k}")
    assert sum(got.screened for got, _ in both.pairs) > 200
    assert both.native.setups == 1 and both.native.full_solves == both.python.full_solves


@pytest.mark.parametrize("wheel_rows", [True, False])
def test_the_fused_pass_and_solve_equals_the_python_solve_on_150_closed_loop_updates(wheel_rows: bool) -> None:
    """The MPC's own path (each pass's QP built and solved in one native call) against the same
    MPC solving with the osqp Python API, fed the same 150 closed-loop states: on both passes the
    same status, iterations and screening, x and y equal, the plans equal, and the solve booked
    under "qp_solve". Without wheel-rate rows nothing is screened (the full QP only)."""
    cfg = msgspec.structs.replace(CONFIG, wheel_speed_constraints=wheel_rows)
    m, ref = Mpc(ROBOT, cfg), Mpc(ROBOT, msgspec.structs.replace(cfg, native_osqp=False))
    assert isinstance(m.solver, NativeScreenedQpSolver) and type(ref.solver) is ScreenedQpSolver
    plant = HoppingPlant(m.rm)
    reference = HoldReference((0.0, 0.0))
    impacts = 0
    for k in range(150):
        state = plant.state()
        got, want = m.update(state, reference), ref.update(state, reference)
        assert got.status == want.status == PlanStatus.SOLVED and got.stages_ms["qp_solve"] > 0.0
        assert len(m.last_qp_solutions) == len(ref.last_qp_solutions) == 2
        for p, (a, b) in enumerate(zip(m.last_qp_solutions, ref.last_qp_solutions, strict=True)):
            _assert_same_solution(a, b, f"update {k} pass {p}")
        np.testing.assert_allclose(got.inputs, want.inputs, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(got.positions, want.positions, rtol=0.0, atol=1e-12)
        impacts += bool(m.last_points[0].impacts)
        plant.advance(got.inputs[0], 1.0 / CONFIG.rate_hz)
    assert impacts > 20 and m.solver.setups == 1 and m.solver.full_solves == ref.solver.full_solves == 0
    assert all(sol.screened == wheel_rows for sol in m.last_qp_solutions)
    assert m._pass is not None and m._pass.solved == 2 * 150  # every pass built and solved in one call


def _wheel_active_qp(m: Mpc) -> tuple[QpProblem, np.ndarray]:
    """An MPC QP whose wheel-rate rows are tightened to zero width around 0: the relaxed solution
    violates them, so the full QP is solved."""
    plant = HoppingPlant(m.rm)
    m.update(plant.state(), HoldReference((0.0, 0.0)))
    prob = m.last_qp_problems[0]
    w0 = m.builder.wheel_rows_start
    ax = prob.A @ m.last_qp_solutions[0].x
    l, u = prob.l.copy(), prob.u.copy()
    l[w0:] = ax[w0:] + 0.5
    u[w0:] = ax[w0:] + 1.0
    return QpProblem(prob.P_csc, prob.q, prob.A_csc, l, u), m.builder.inputs(m.last_qp_solutions[0].x).ravel()


def test_a_screened_row_that_binds_solves_the_full_qp_the_same_way() -> None:
    m = Mpc(ROBOT, CONFIG)
    prob, x0 = _wheel_active_qp(m)
    settings = solver_settings("condensed", CONFIG.osqp.settings())
    native = NativeScreenedQpSolver(settings, m.builder.wheel_rows_start)
    python = ScreenedQpSolver(settings, m.builder.wheel_rows_start)
    for _ in range(2):  # a setup, then a value update
        got, want = native.solve(prob, x0=x0), python.solve(prob, x0=x0)
        _assert_same_solution(got, want, "full QP")
        assert not got.screened and got.y.shape == (prob.A_csc.shape[0],)
    assert native.full_solves == python.full_solves == 2


def _infeasible() -> QpProblem:
    """x₀ ≥ 1 and x₀ ≤ 0 in the unscreened rows: primal infeasible."""
    A = sp.csc_matrix(np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
    return QpProblem.from_matrices(
        sp.csc_matrix(np.eye(2)), np.zeros(2), A, np.array([1.0, -np.inf, -1.0]), np.array([np.inf, 0.0, 1.0])
    )


@pytest.mark.parametrize("first_screened", [2, 3])
def test_a_qp_that_does_not_solve_reports_the_python_paths_status(first_screened: int) -> None:
    """An infeasible QP (screened or not), and an MPC QP cut at one iteration: the same status,
    not ok, and the next solve sets up afresh in both."""
    settings = OsqpConfig().settings()
    native = NativeScreenedQpSolver(settings, first_screened)
    python = ScreenedQpSolver(settings, first_screened)
    for _ in range(2):
        got, want = native.solve(_infeasible()), python.solve(_infeasible())
        assert got.status == want.status == QpStatus.PRIMAL_INFEASIBLE and not got.ok
        _assert_same_solution(got, want, "infeasible")
    # a failed solve is not a warm start: every solve set its solver(s) up afresh
    assert native.setups == python.relaxed.setups + python.full.setups == (4 if first_screened == 2 else 2)
    cut = msgspec.structs.replace(CONFIG, osqp=OsqpConfig(max_iter=1))
    m, ref = Mpc(ROBOT, cut), Mpc(ROBOT, msgspec.structs.replace(cut, native_osqp=False))
    assert isinstance(m.solver, NativeScreenedQpSolver) and type(ref.solver) is ScreenedQpSolver
    state = HoppingPlant(m.rm).state()
    res, res_ref = m.update(state, HoldReference((0.0, 0.0))), ref.update(state, HoldReference((0.0, 0.0)))
    assert res.status == res_ref.status == PlanStatus.FALLBACK
    assert res.qp_status == res_ref.qp_status == QpStatus.MAX_ITER_REACHED
    _assert_same_solution(m.last_qp_solutions[0], ref.last_qp_solutions[0], "max_iter 1")


def test_a_missing_extension_or_setting_falls_back_with_a_log_line(caplog: pytest.LogCaptureFixture) -> None:
    settings = OsqpConfig().settings()
    with pytest.raises(NativeError, match="dlopen"):
        NativeScreenedQpSolver(settings, 1, osqp_path="/nonexistent/ext_builtin.so")
    with pytest.raises(NativeError, match="no symbol osqp_set_default_settings"):
        NativeScreenedQpSolver(settings, 1, osqp_path=str(library_path()))  # loadable, without OSQP
    with pytest.raises(NativeError, match="'rho'"):
        NativeScreenedQpSolver({**settings, "rho": 0.2}, 1)
    with caplog.at_level(logging.WARNING, logger="service.native_osqp"):
        assert open_solver({**settings, "rho": 0.2}, 1) is None
        assert open_solver(settings, 1, osqp_path="/nonexistent/ext_builtin.so") is None
    lines = [r.getMessage() for r in caplog.records]
    prefix = "native OSQP unavailable, solving with the osqp Python API"
    assert len(lines) == 2 and all(line.startswith(prefix) for line in lines)
    assert "'rho'" in lines[0] and "dlopen(/nonexistent/ext_builtin.so)" in lines[1]
    m = Mpc(ROBOT, msgspec.structs.replace(CONFIG, native_osqp=False))
    assert type(m.solver) is ScreenedQpSolver
    m.config = CONFIG
    assert isinstance(m.solver, NativeScreenedQpSolver)


def test_bad_vectors_and_patterns_are_refused() -> None:
    native = NativeScreenedQpSolver(OsqpConfig().settings(), 2)
    prob = _infeasible()
    with pytest.raises(NativeError, match="do not fit"):
        native.solve(QpProblem(prob.P_csc, np.zeros(3), prob.A_csc, prob.l, prob.u))
    with pytest.raises(NativeError, match="warm start of 3"):
        native.solve(prob, x0=np.zeros(3))
    bad = CscArrays(prob.A_csc.data, prob.A_csc.indices + 5, prob.A_csc.indptr, prob.A_csc.shape)
    with pytest.raises(NativeError, match="not a CSC pattern"):
        native.solve(QpProblem(prob.P_csc, prob.q, bad, prob.l, prob.u))
    assert native.solve(prob).status == QpStatus.PRIMAL_INFEASIBLE  # the session still works
