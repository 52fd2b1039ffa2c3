"""Linearizations (8), (10), (11) against finite differences on the manifold.

Each check perturbs the chart state z, maps it to (q, v) through the chart
(``qv_from_z``), evaluates the nonlinear function there (the chart vector field
``dynamics.vector_field`` for the modes, the impact map for the impacts) and maps
back, with 4th-order central differences (h = 1e-4; their truncation and
rounding error measured ≲ 3e-8 here). Tolerance: every entry within
``1e-6 · (1 + |entry|)`` and the whole matrix within 1e-7 relative (Frobenius).
Random states: |ξ| up to 2.5 rad about random bases, ℓ ∈ (0, 0.08) m, random
velocities (wheel rates up to ~100 rad/s), random wheel torques and cable forces.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import numpy as np
import pinocchio as pin
import pytest
from support import random_unit_quat, random_z

from service import chart, dynamics
from service.linearize import linearize_impact, linearize_mode, linearize_modes
from service.model import FLIGHT, GROUND, LIFTOFF, TOUCHDOWN, RobotModel

N_STATES = 20


def fd_jacobian(fun: Callable[[np.ndarray], np.ndarray], x: np.ndarray, h: float = 1e-4) -> np.ndarray:
    """4th-order central differences, one column per entry of x."""
    cols = []
    for e in np.eye(x.size):
        cols.append((-fun(x + 2 * h * e) + 8 * fun(x + h * e) - 8 * fun(x - h * e) + fun(x - 2 * h * e)) / (12 * h))
    return np.column_stack(cols)


def assert_jacobian_close(analytic: np.ndarray, numeric: np.ndarray) -> float:
    np.testing.assert_array_less(np.abs(analytic - numeric), 1e-6 * (1.0 + np.abs(numeric)))
    rel = float(np.linalg.norm(analytic - numeric) / np.linalg.norm(numeric))
    assert rel < 1e-7
    return rel


@pytest.mark.parametrize("mode", [FLIGHT, GROUND])
def test_mode_linearization_matches_finite_differences(rm: RobotModel, mode: str) -> None:
    rng = np.random.default_rng(10 if mode == FLIGHT else 11)
    for _ in range(N_STATES):
        z = random_z(rng)
        qb = random_unit_quat(rng)
        u = rng.normal(size=3) * 2.0
        foot_force = rng.uniform(0.0, 100.0)
        q, v = chart.qv_from_z(rm, z, qb)
        A, B, f = linearize_mode(rm, mode, q, v, u, foot_force, qb)
        np.testing.assert_allclose(f, dynamics.vector_field(rm, mode, z, u, foot_force, qb), rtol=1e-12, atol=1e-9)
        field = partial(dynamics.vector_field, rm, mode, foot_force_n=foot_force, quat_base_wxyz=qb)
        assert_jacobian_close(A, fd_jacobian(partial(field, u=u), z))
        assert_jacobian_close(B, fd_jacobian(partial(field, z), u))
        # Kinematic rows carry no input; the wheel angles do not enter the dynamics.
        np.testing.assert_array_equal(B[0:10], 0.0)
        np.testing.assert_allclose(A[10:20, 6:9], 0.0, atol=1e-9)


def test_ground_input_map_is_the_constrained_one(rm: RobotModel) -> None:
    """In stance B is ∂v̇/∂u of the constrained dynamics, not the unconstrained M⁻¹ (the
    reference implementation's defect): they differ by far more than the FD tolerance,
    and B annihilates the contact point's acceleration."""
    rng = np.random.default_rng(12)
    for _ in range(5):
        z = random_z(rng)
        qb = random_unit_quat(rng)
        q, v = chart.qv_from_z(rm, z, qb)
        _, B, _ = linearize_mode(rm, GROUND, q, v, np.zeros(3), 0.0, qb)
        minv = pin.computeMinverse(rm.model, rm.data, q)
        minv = np.triu(minv) + np.triu(minv, 1).T
        b_unconstrained = minv[rm.perm][:, rm.wheel_v]
        assert np.abs(B[10:20] - b_unconstrained).max() > 1.0
        _, B_flight, _ = linearize_mode(rm, FLIGHT, q, v, np.zeros(3), 0.0, qb)
        np.testing.assert_allclose(B_flight[10:20], b_unconstrained, atol=1e-9)
        # Contact point acceleration J v̇ is unchanged by a torque: J · B = 0.
        jac = pin.computeFrameJacobian(rm.model, rm.data, q, rm.foot_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(jac[0:3, rm.perm] @ B[10:20], 0.0, atol=1e-9)


@pytest.mark.parametrize("kind", [TOUCHDOWN, LIFTOFF])
def test_impact_linearization_matches_finite_differences(rm: RobotModel, kind: str) -> None:
    impact = dynamics.touchdown if kind == TOUCHDOWN else dynamics.liftoff
    rng = np.random.default_rng(13 if kind == TOUCHDOWN else 14)
    for _ in range(N_STATES):
        z = random_z(rng)
        qb = random_unit_quat(rng)
        q, v = chart.qv_from_z(rm, z, qb)

        def impact_in_chart(zz: np.ndarray, qb: np.ndarray = qb) -> np.ndarray:
            qq, vv = chart.qv_from_z(rm, zz, qb)
            return chart.z_from_qv(rm, qq, impact(rm, qq, vv), qb)

        J, z_plus = linearize_impact(rm, kind, q, v, qb)
        np.testing.assert_allclose(z_plus, impact_in_chart(z), atol=1e-12)
        assert_jacobian_close(J, fd_jacobian(impact_in_chart, z))
        np.testing.assert_array_equal(J[0:10], np.eye(20)[0:10])


def test_batched_linearization_equals_single_calls(rm: RobotModel) -> None:
    rng = np.random.default_rng(15)
    n = 8
    modes = [FLIGHT, GROUND] * (n // 2)
    zs = [random_z(rng) for _ in range(n)]
    bases = np.array([random_unit_quat(rng) for _ in range(n)])
    qv = [chart.qv_from_z(rm, z, b) for z, b in zip(zs, bases, strict=True)]
    q = np.array([x[0] for x in qv])
    v = np.array([x[1] for x in qv])
    u = rng.normal(size=(n, 3))
    ff = rng.uniform(0.0, 50.0, size=n)
    A, B, f = linearize_modes(rm, modes, q, v, u, ff, bases)
    for i in range(n):
        Ai, Bi, fi = linearize_mode(rm, modes[i], q[i], v[i], u[i], ff[i], bases[i])
        # Equal up to rounding (batched and single matrix products may round differently).
        np.testing.assert_allclose(A[i], Ai, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(B[i], Bi, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(f[i], fi, rtol=1e-12, atol=1e-12)


def test_batched_right_jacobian_equals_pinocchio() -> None:
    """Jr(ξ) used by the batched linearization (chart_jacobians) vs ``pin.Jexp3``, across the
    small-angle switch."""
    rng = np.random.default_rng(5)
    scales = np.array([0.0, 1e-9, 1e-5, 9e-4, 1.1e-3, 0.1, 1.0, 2.5, 3.1])
    xi = rng.normal(size=(scales.size, 3))
    xi = xi / np.linalg.norm(xi, axis=1, keepdims=True) * scales[:, None]
    jr = chart.chart_jacobians(xi, np.zeros_like(xi))[0]
    for i in range(scales.size):
        np.testing.assert_allclose(jr[i], pin.Jexp3(xi[i]), rtol=0.0, atol=1e-13)


def test_chart_jacobians_equal_their_separate_forms() -> None:
    """The linearization's one-pass (Jr, Jr⁻¹, D) equals ``pin.Jexp3`` and
    dexp_inv_and_derivative, across both small-angle switches (1e-3 and 0.1 rad)."""
    rng = np.random.default_rng(6)
    scales = np.array([0.0, 1e-9, 1e-5, 9e-4, 1.1e-3, 0.05, 0.1, 1.0, 2.5, 3.1, 5.0])
    xi = rng.normal(size=(scales.size, 3))
    xi = xi / np.linalg.norm(xi, axis=1, keepdims=True) * scales[:, None]
    omega = rng.normal(size=(scales.size, 3)) * 3.0
    jr, jinv, d = chart.chart_jacobians(xi, omega)
    jinv_ref, d_ref = chart.dexp_inv_and_derivative(xi, omega)
    np.testing.assert_allclose(jr, np.array([pin.Jexp3(x) for x in xi]), rtol=0.0, atol=1e-13)
    np.testing.assert_allclose(jinv, jinv_ref, rtol=0.0, atol=1e-14)
    np.testing.assert_allclose(d, d_ref, rtol=0.0, atol=1e-13)
    # and they are what they claim: Jr⁻¹ Jr = I
    np.testing.assert_allclose(jinv @ jr, np.broadcast_to(np.eye(3), jr.shape), atol=1e-12)
