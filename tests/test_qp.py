"""The QP builder and executor (service.qp) on random stable affine systems, real OSQP."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.config import OsqpConfig
from service.qp import WHEEL_RATE_SLICE, QpBuilder, build_qp
from service.qp_problem import QpError, QpProblem
from service.qp_solver import QpSolver, RowSplit, ScreenedQpSolver, solve_once

N, NZ, NU = 20, 20, 3
WHEEL = 2.0
TIGHT = OsqpConfig(eps_abs=1e-10, eps_rel=1e-10, max_iter=200_000).settings()


def random_system(seed: int, n: int = N) -> dict[str, np.ndarray]:
    """A random stable (spectral radius < 1) affine system with a known state and targets."""
    rng = np.random.default_rng(seed)
    Ad = np.empty((n, NZ, NZ))
    for k in range(n):
        M = rng.normal(size=(NZ, NZ))
        Ad[k] = 0.95 * M / np.max(np.abs(np.linalg.eigvals(M)))
    Bd = 0.3 * rng.normal(size=(n, NZ, NU))
    cd = 0.05 * rng.normal(size=(n, NZ))
    Q = np.zeros((n, NZ, NZ))
    for k in range(n):
        Q[k] = np.diag(rng.uniform(0.0, 10.0, NZ))
        Q[k, 10:13, 10:13] += np.diag([1.0, 2.0, 3.0])
    return {
        "z0": rng.normal(size=NZ),
        "Ad": Ad,
        "Bd": Bd,
        "cd": cd,
        "Q": Q,
        "z_ref": rng.normal(size=(n, NZ)),
        "R": 1e-3 * np.eye(NU),
        "u_max": np.full(NU, 0.5),
        "wheel_lo": np.full((n, 3), -WHEEL),
        "wheel_hi": np.full((n, 3), WHEEL),
    }


def rollout(sysd: dict[str, np.ndarray], u: np.ndarray) -> np.ndarray:
    z = [sysd["z0"]]
    for k in range(len(u)):
        z.append(sysd["Ad"][k] @ z[-1] + sysd["Bd"][k] @ u[k] + sysd["cd"][k])
    return np.array(z)


def cost(sysd: dict[str, np.ndarray], u: np.ndarray) -> float:
    z = rollout(sysd, u)[1:]
    e = z - sysd["z_ref"]
    return float(np.einsum("ki,kij,kj->", e, sysd["Q"], e) + np.einsum("ki,ij,kj->", u, sysd["R"], u))


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
def test_condensed_prediction_is_the_affine_rollout(formulation: str) -> None:
    """predict: z_k = G_{k−1} u + g_{k−1} equals stepping the affine model, for any inputs; G is
    block lower triangular (z_k depends on u_0 … u_{k−1} only). Repeated calls do not alias."""
    sysd = random_system(11)
    builder = QpBuilder(formulation, N)  # type: ignore[arg-type]
    args = (sysd["z0"], sysd["Ad"], sysd["Bd"], sysd["cd"])
    G, g = builder.predict(*args)
    u = np.random.default_rng(12).normal(size=(N, 3))
    np.testing.assert_allclose(np.einsum("kij,j->ki", G, u.ravel()) + g, rollout(sysd, u)[1:], rtol=1e-12, atol=1e-12)
    for k in range(N):
        assert not G[k, :, 3 * (k + 1) :].any()
    G2, _ = builder.predict(sysd["z0"] + 1.0, *args[1:])
    np.testing.assert_array_equal(G2, G)  # G does not depend on z0, and the first result was not overwritten
    assert G2 is not G


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
def test_solution_satisfies_dynamics_and_bounds(formulation: str) -> None:
    sysd = random_system(8)  # a seed where input and wheel-rate bounds are both active
    builder = QpBuilder(formulation, N)  # type: ignore[arg-type]
    prob = builder.build(**sysd)
    sol = solve_once(prob, TIGHT)
    assert sol.ok, sol.status
    u = builder.inputs(sol.x)
    assert np.all(np.abs(u) <= 0.5 + 1e-6)
    z = rollout(sysd, u)
    w = z[1:, WHEEL_RATE_SLICE]
    assert np.all(np.abs(w) <= WHEEL + 1e-6)
    assert np.max(np.abs(w)) > WHEEL - 1e-4  # wheel-rate rows active too
    assert np.max(np.abs(u)) > 0.49  # the bounds are active: the test exercises them
    if formulation == "sparse":
        zs = sol.x[: N * NZ].reshape(N, NZ)
        np.testing.assert_allclose(zs, z[1:], atol=1e-6)
    # the objective OSQP minimized is the MPC cost up to a constant: a perturbation within bounds costs more
    rng = np.random.default_rng(0)
    base = cost(sysd, u)
    for _ in range(5):
        du = 1e-3 * rng.normal(size=u.shape)
        cand = np.clip(u + du, -0.5, 0.5)
        zc = rollout(sysd, cand)[1:, WHEEL_RATE_SLICE]
        if np.all(np.abs(zc) <= WHEEL):
            assert cost(sysd, cand) >= base - 1e-7


def test_condensed_and_sparse_agree() -> None:
    sysd = random_system(2)
    uc = QpBuilder("condensed", N).inputs(solve_once(build_qp("condensed", **sysd), TIGHT).x)
    us = QpBuilder("sparse", N).inputs(solve_once(build_qp("sparse", **sysd), TIGHT).x)
    np.testing.assert_allclose(uc, us, atol=1e-5)


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
def test_pattern_is_structural_and_update_reuses_setup(formulation: str) -> None:
    builder = QpBuilder(formulation, N)  # type: ignore[arg-type]
    a = builder.build(**random_system(3))
    sys_b = random_system(4)
    sys_b["Bd"][:, :, 0] = 0.0  # zeros in the values must not change the pattern
    b = builder.build(**sys_b)
    np.testing.assert_array_equal(a.P.indptr, b.P.indptr)
    np.testing.assert_array_equal(a.A.indices, b.A.indices)
    solver = QpSolver(TIGHT)
    solver.solve(a)
    sol_b = solver.solve(b)
    assert solver.setups == 1
    cold = solve_once(b, TIGHT)
    np.testing.assert_allclose(sol_b.x, cold.x, atol=1e-6)


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
def test_an_update_with_the_previous_constraint_values_keeps_them_and_new_ones_replace_them(formulation: str) -> None:
    """A value update gives OSQP A's values only when they changed: a QP whose A rows are the
    previous one's scaled (the input bounds halved, active) solves as its own cold solve, and a QP
    with A's values unchanged (a new cost) too, with A left as it was."""
    builder = QpBuilder(formulation, N)  # type: ignore[arg-type]
    a = builder.build(**random_system(3))
    solver = QpSolver(TIGHT)
    solver.solve(a)
    data = 2.0 * a.A_csc.data  # every row of A doubled: l ≤ 2 A x ≤ u
    halved = QpProblem(a.P_csc, a.q, type(a.A_csc)(data, a.A_csc.indices, a.A_csc.indptr, a.A_csc.shape), a.l, a.u)
    sol = solver.solve(halved)
    assert solver.a_unchanged == 0
    cold = solve_once(halved, TIGHT)
    np.testing.assert_allclose(sol.x, cold.x, atol=1e-6)
    assert np.max(np.abs(cold.x - solve_once(a, TIGHT).x)) > 1e-2  # the new A changed the solution
    new_cost = QpProblem(halved.P_csc, 2.0 * a.q, halved.A_csc, a.l, a.u)
    sol = solver.solve(new_cost)
    assert solver.a_unchanged == 1 and solver.setups == 1
    np.testing.assert_allclose(sol.x, solve_once(new_cost, TIGHT).x, atol=1e-6)


def test_saved_qp_round_trip_reproduces_the_solve(tmp_path: Path) -> None:
    prob = build_qp("condensed", **random_system(5))
    path = tmp_path / "qp.npz"
    prob.save(path)
    again = QpProblem.load(path)
    for name in ("q", "l", "u"):
        np.testing.assert_array_equal(getattr(prob, name), getattr(again, name))
    assert (prob.P != again.P).nnz == 0 and (prob.A != again.A).nnz == 0
    settings = OsqpConfig().settings()
    s1, s2 = solve_once(prob, settings), solve_once(again, settings)
    assert s1.status == s2.status and s1.iterations == s2.iterations
    np.testing.assert_array_equal(s1.x, s2.x)


def test_production_tolerance_first_input_matches_a_tight_solve() -> None:
    """u₀ at the configured tolerances vs a 1e-10 polished solve, warm-started like the MPC.

    Bound: 1e-3 N·m, i.e. < 0.01 % of the sim profile's 15 N·m and < 0.1 % of the
    hardware's 1.5 N·m — below the drives' torque resolution (‰ of rated torque).
    """
    prod = OsqpConfig().settings()
    builder = QpBuilder("condensed", N)
    solver = QpSolver(prod)
    worst = 0.0
    for seed in range(6):
        sysd = random_system(10 + seed)
        prob = builder.build(**sysd)
        sol = solver.solve(prob)  # warm from the previous problem, as in the MPC
        assert sol.ok, sol.status
        ref = solve_once(prob, TIGHT)
        worst = max(worst, float(np.max(np.abs(builder.inputs(sol.x)[0] - builder.inputs(ref.x)[0]))))
    assert worst < 1e-3


def test_failed_solve_is_data_not_an_exception() -> None:
    sysd = random_system(6)
    prob = build_qp("condensed", **sysd)
    sol = solve_once(prob, OsqpConfig(max_iter=1).settings())
    assert not sol.ok
    assert sol.status != "solved"
    # an infeasible problem: wheel rates pinned to an unreachable value
    sysd["wheel_lo"] = np.full((N, 3), 50.0)
    sysd["wheel_hi"] = np.full((N, 3), 51.0)
    bad = solve_once(build_qp("condensed", **sysd), OsqpConfig().settings())
    assert not bad.ok and "infeasible" in bad.status


def test_shape_errors_name_the_argument() -> None:
    sysd = random_system(7)
    sysd["cd"] = sysd["cd"][:, :5]
    with pytest.raises(QpError, match="cd"):
        build_qp("condensed", **sysd)
    with pytest.raises(QpError, match="formulation"):
        QpBuilder("dense", N)  # type: ignore[arg-type]
    with pytest.raises(QpError, match=r"wheel_rates slice\(18, 21, None\) is not a contiguous slice of z \(nz = 20\)"):
        QpBuilder("condensed", N, wheel_rates=slice(18, 21))
    QpBuilder("condensed", N, wheel_rates=slice(18, 21), wheel_speed_constraints=False)  # no wheel rows: not used


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
def test_row_split_gives_the_top_rows_and_the_product_of_the_rest(formulation: str) -> None:
    builder = QpBuilder(formulation, N)  # type: ignore[arg-type]
    prob = builder.build(**random_system(3))
    m = builder.wheel_rows_start
    split = RowSplit(prob.A_csc, m)
    dense = prob.A.toarray()
    np.testing.assert_array_equal(split.top(prob.A_csc).matrix().toarray(), dense[:m])
    x = np.random.default_rng(1).normal(size=dense.shape[1])
    np.testing.assert_allclose(split.bottom_product(prob.A_csc, x), dense[m:] @ x, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
def test_screened_solver_skips_inactive_wheel_rows_and_solves_the_full_qp_when_one_is_active(
    formulation: str,
) -> None:
    builder = QpBuilder(formulation, N)  # type: ignore[arg-type]
    m = builder.wheel_rows_start
    loose = random_system(8)
    loose["wheel_lo"], loose["wheel_hi"] = loose["wheel_lo"] * 1e3, loose["wheel_hi"] * 1e3
    for sysd, screened in ((loose, True), (random_system(8), False)):  # seed 8: wheel rows active at ±2
        prob = builder.build(**sysd)
        solver = ScreenedQpSolver(TIGHT, m)
        sol = solver.solve(prob)
        full = solve_once(prob, TIGHT)
        assert sol.ok and sol.screened is screened and solver.full_solves == (0 if screened else 1)
        np.testing.assert_allclose(sol.x, full.x, atol=1e-6)
        assert sol.y.shape == full.y.shape
        if screened:
            np.testing.assert_array_equal(sol.y[m:], 0.0)
        else:
            w = rollout(sysd, builder.inputs(sol.x))[1:, WHEEL_RATE_SLICE]
            assert np.max(np.abs(w)) > WHEEL - 1e-4 and np.all(np.abs(w) <= WHEEL + 1e-6)
