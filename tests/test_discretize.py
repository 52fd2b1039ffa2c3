"""Discretization (12): the batched matrix exponential and the one-step predictions.

- ``expm_batch`` equals ``scipy.linalg.expm`` matrix by matrix (1e-12 relative in the
  1-norm) on the MPC's own augmented matrices and on random ones of widely varying norm;
- the one-step prediction ``A_d z₀ + B_d u₀ + c_d`` of the expm discretization matches
  a fine RK4 integration (100 substeps, self-consistency < 1e-8) of the nonlinear chart
  dynamics over dt_flight = 0.01 s and dt_ground = 0.001 s. What remains is the O(dt²)
  error of freezing the linearization over the step. Measured over these seeds: flight
  ≤ 4e-3 of the step ‖z₁ − z₀‖∞ (the foot oscillates at ~180 rad/s in flight, 1.8 rad
  per step, which the exponential captures and Euler cannot), ground ≤ 3e-6 of it;
  bounds below have a ~2.5× margin. Euler's error is ≥ 50× larger in both modes.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from support import random_unit_quat, random_z

from service import chart, dynamics
from service.discretize import THETA_16, discretize, expm_batch
from service.errors import ModelError
from service.linearize import linearize_mode
from service.model import FLIGHT, GROUND, RobotModel


def horizon_models(rm: RobotModel, rng: np.random.Generator, n: int = 20):
    """Linearizations of n random nodes: the first 12 in flight (dt 0.01), the rest in stance (dt 0.001)."""
    modes = [FLIGHT if k < 12 else GROUND for k in range(n)]
    out: dict[str, list] = {"A": [], "B": [], "f": [], "z0": [], "u0": [], "dt": []}
    for mode in modes:
        z = random_z(rng, xi_max=1.0)
        qb = random_unit_quat(rng)
        u = rng.normal(size=3)
        q, v = chart.qv_from_z(rm, z, qb)
        A, B, f = linearize_mode(rm, mode, q, v, u, 0.0, qb)
        for key, value in zip(out, (A, B, f, z, u, 0.01 if mode == FLIGHT else 0.001), strict=True):
            out[key].append(value)
    return {key: np.array(value) for key, value in out.items()}


def rel_err_1(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b, 1) / np.linalg.norm(b, 1))


def test_theta_is_the_taylor_truncation_bound() -> None:
    tail = sum(THETA_16**k / math.factorial(k) for k in range(17, 60))
    assert tail <= 2.0**-53 * (1 + 1e-12)
    assert sum((THETA_16 * 1.001) ** k / math.factorial(k) for k in range(17, 60)) > 2.0**-53


def test_expm_batch_equals_scipy_on_mpc_matrices(rm: RobotModel) -> None:
    m = horizon_models(rm, np.random.default_rng(20))
    n = m["A"].shape[0]
    c = m["f"] - np.einsum("nij,nj->ni", m["A"], m["z0"]) - np.einsum("nij,nj->ni", m["B"], m["u0"])
    aug = np.zeros((n, 24, 24))
    aug[:, :20, :20] = m["A"] * m["dt"][:, None, None]
    aug[:, :20, 20:23] = m["B"] * m["dt"][:, None, None]
    aug[:, :20, 23] = c * m["dt"][:, None]
    ours = expm_batch(aug)
    for i in range(n):
        assert rel_err_1(ours[i], scipy.linalg.expm(aug[i])) < 1e-12


def test_expm_batch_equals_scipy_on_random_matrices() -> None:
    rng = np.random.default_rng(21)
    scales = np.array([0.0, 1e-8, 1e-3, 0.1, 0.5, 0.82, 1.0, 3.0, 10.0, 30.0])
    x = rng.normal(size=(scales.size, 24, 24)) * scales[:, None, None] / np.sqrt(24)
    ours = expm_batch(x)
    for i in range(scales.size):
        assert rel_err_1(ours[i], scipy.linalg.expm(x[i])) < 1e-12
    # Non-normal: d I + N with N strictly upper triangular (entries ~50, like the kinematic
    # couplings), where exp = e^d Σ_{k<10} Nᵏ/k! exactly. Here scipy itself is off by up to
    # ~1e-12 (the matrices are ill-conditioned); ours stays within 1e-13 of the exact value.
    nil = np.triu(rng.normal(size=(6, 10, 10)) * 50.0, 1)
    for i, e in enumerate(expm_batch(nil + np.eye(10) * 0.3)):
        exact = np.zeros((10, 10))
        power = np.eye(10)
        for k in range(10):
            exact += power / math.factorial(k)
            power = power @ nil[i]
        exact *= math.exp(0.3)
        assert rel_err_1(e, exact) < 1e-13
        assert rel_err_1(e, scipy.linalg.expm(nil[i] + np.eye(10) * 0.3)) < 1e-11
    np.testing.assert_array_equal(expm_batch(np.zeros((2, 5, 5))), np.broadcast_to(np.eye(5), (2, 5, 5)))


def test_discretize_blocks_and_euler(rm: RobotModel) -> None:
    m = horizon_models(rm, np.random.default_rng(22), n=4)
    Ad, Bd, cd = discretize(m["A"], m["B"], m["f"], m["z0"], m["u0"], m["dt"])
    assert Ad.shape == (4, 20, 20) and Bd.shape == (4, 20, 3) and cd.shape == (4, 20)
    for i in range(4):
        np.testing.assert_allclose(Ad[i], scipy.linalg.expm(m["A"][i] * m["dt"][i]), rtol=1e-12, atol=1e-12)
    Ae, Be, ce = discretize(m["A"], m["B"], m["f"], m["z0"], m["u0"], m["dt"], method="euler")
    h = m["dt"][:, None, None]
    np.testing.assert_allclose(Ae, np.eye(20) + m["A"] * h, atol=0.0)
    np.testing.assert_allclose(Be, m["B"] * h, atol=0.0)
    # Both reproduce the linearization point's own Euler increment: z0 + f dt to first order.
    pred = np.einsum("nij,nj->ni", Ae, m["z0"]) + np.einsum("nij,nj->ni", Be, m["u0"]) + ce
    np.testing.assert_allclose(pred, m["z0"] + m["f"] * m["dt"][:, None], rtol=1e-12, atol=1e-12)


def one_step_errors(
    rm: RobotModel, mode: str, z: np.ndarray, qb: np.ndarray, u: np.ndarray, dt: float
) -> tuple[float, float, float]:
    """(expm error, Euler error, step size) of the one-step prediction from the linearization
    at z against RK4 with 100 substeps, max-norm over the state."""
    q, v = chart.qv_from_z(rm, z, qb)
    A, B, f = linearize_mode(rm, mode, q, v, u, 0.0, qb)
    truth = dynamics.flow(rm, mode, z, u, 0.0, qb, dt, substeps=100)
    errors = []
    for method in ("expm", "euler"):
        Ad, Bd, cd = discretize(A[None], B[None], f[None], z[None], u[None], np.array([dt]), method=method)
        errors.append(float(np.abs(Ad[0] @ z + Bd[0] @ u + cd[0] - truth).max()))
    return errors[0], errors[1], float(np.abs(truth - z).max())


@pytest.mark.parametrize(
    ("mode", "dt", "bound", "min_ratio"), [(FLIGHT, 0.01, 2.5e-2, 3.5), (GROUND, 0.001, 2e-5, 7.0)]
)
def test_one_step_prediction_matches_fine_integration(
    rm: RobotModel, mode: str, dt: float, bound: float, min_ratio: float
) -> None:
    """The expm prediction's error is the local error of freezing the linearization,
    ∫₀^dt (F(z) − F_lin(z)) = O(dt³) (Euler's is O(dt²)): halving dt divides it by ~8
    (measured 7.9–8.0 in stance; 4.6–12 in flight, where the foot's 1.8 rad per step is
    not yet asymptotic). Measured relative to the step ‖z₁ − z₀‖∞ over these seeds:
    flight ≤ 1.1e-2 (worst at |ω| = 8 rad/s), ground ≤ 5.1e-6; Euler ≥ 60× worse."""
    rng = np.random.default_rng(23 if mode == FLIGHT else 24)
    for _ in range(6):
        z = random_z(rng)
        qb = random_unit_quat(rng)
        u = rng.normal(size=3)
        err_expm, err_euler, step = one_step_errors(rm, mode, z, qb, u, dt)
        assert err_expm < bound * step
        assert err_euler > 50.0 * err_expm
        err_half, _, _ = one_step_errors(rm, mode, z, qb, u, dt / 2)
        assert err_expm / err_half > min_ratio


def test_discretize_rejects_bad_input(rm: RobotModel) -> None:
    m = horizon_models(rm, np.random.default_rng(25), n=2)
    with pytest.raises(ModelError, match="method"):
        discretize(m["A"], m["B"], m["f"], m["z0"], m["u0"], m["dt"], method="rk4")
    with pytest.raises(ModelError, match="dt"):
        discretize(m["A"], m["B"], m["f"], m["z0"], m["u0"], np.array([0.01, 0.0]))
    with pytest.raises(ModelError, match="expected"):
        discretize(m["A"], m["B"], m["f"][:1], m["z0"], m["u0"], m["dt"])
    with pytest.raises(ModelError, match="square"):
        expm_batch(np.zeros((2, 3, 4)))
