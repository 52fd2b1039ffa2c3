"""Behaviour of the S³/SO(3) toolkit ``core.so3``.

Property tests (hypothesis, derandomized) check the group axioms, exp/log
inverses (also at angles 1e-9 and π − 1e-9 and quaternions with w ≈ 0),
Jacobians against central finite differences on the manifold, the conversion
round trips, slerp and Lie–Euler; cross-checks against Pinocchio and MuJoCo fix
the conventions to theirs.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core import so3
from core.errors import CoreError

PROPERTY = settings(deadline=None, max_examples=200, derandomize=True, database=None)
TOL = 1e-12
EYE3 = np.eye(3)

components = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False, allow_infinity=False)


@st.composite
def unit_quats(draw: st.DrawFn) -> np.ndarray:
    """A unit quaternion (w, x, y, z) from a non-degenerate 4-vector in the unit cube."""
    q = np.array([draw(components) for _ in range(4)])
    n = float(np.linalg.norm(q))
    if n < 1e-3:
        q = np.array([1.0, 0.0, 0.0, 0.0])
        n = 1.0
    return q / n


@st.composite
def rotation_vectors(draw: st.DrawFn, max_angle: float = math.pi - 1e-6) -> np.ndarray:
    """A rotation vector with an angle in [0, max_angle] about a random axis."""
    axis = np.array([draw(components) for _ in range(3)])
    n = float(np.linalg.norm(axis))
    if n < 1e-3:
        axis = np.array([0.0, 0.0, 1.0])
        n = 1.0
    angle = draw(st.floats(min_value=0.0, max_value=max_angle))
    return angle * axis / n


@st.composite
def vectors(draw: st.DrawFn, bound: float = 10.0) -> np.ndarray:
    """A 3-vector with entries in [−bound, bound]."""
    return np.array([draw(st.floats(min_value=-bound, max_value=bound)) for _ in range(3)])


def same_rotation(p: np.ndarray, q: np.ndarray, tol: float) -> bool:
    """Whether p = ±q component-wise within tol (equality on the double cover)."""
    return bool(min(np.max(np.abs(p - q)), np.max(np.abs(p + q))) <= tol)


# ----------------------------------------------------------------------------- group axioms


@PROPERTY
@given(unit_quats(), unit_quats(), unit_quats())
def test_product_is_associative(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> None:
    lhs = so3.quat_mul_wxyz(so3.quat_mul_wxyz(p, q), r)
    rhs = so3.quat_mul_wxyz(p, so3.quat_mul_wxyz(q, r))
    np.testing.assert_allclose(lhs, rhs, atol=TOL)


@PROPERTY
@given(unit_quats())
def test_identity_and_inverse(q: np.ndarray) -> None:
    e = so3.quat_identity_wxyz()
    np.testing.assert_array_equal(e, [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(so3.quat_mul_wxyz(e, q), q, atol=0.0)
    np.testing.assert_allclose(so3.quat_mul_wxyz(q, e), q, atol=0.0)
    np.testing.assert_allclose(so3.quat_mul_wxyz(q, so3.quat_inv_wxyz(q)), e, atol=TOL)
    np.testing.assert_allclose(so3.quat_mul_wxyz(so3.quat_conj_wxyz(q), q), e, atol=TOL)


@PROPERTY
@given(unit_quats(), st.floats(min_value=1e-3, max_value=1e3))
def test_inverse_of_non_unit_quaternion(q: np.ndarray, scale: float) -> None:
    scaled = scale * q
    np.testing.assert_allclose(so3.quat_mul_wxyz(so3.quat_inv_wxyz(scaled), scaled), [1.0, 0.0, 0.0, 0.0], atol=TOL)
    np.testing.assert_allclose(so3.quat_normalize_wxyz(scaled), q, atol=TOL)


@PROPERTY
@given(unit_quats(), unit_quats())
def test_product_preserves_norm_and_composes_matrices(p: np.ndarray, q: np.ndarray) -> None:
    pq = so3.quat_mul_wxyz(p, q)
    assert abs(np.linalg.norm(pq) - 1.0) <= TOL
    np.testing.assert_allclose(
        so3.quat_to_matrix_wxyz(pq), so3.quat_to_matrix_wxyz(p) @ so3.quat_to_matrix_wxyz(q), atol=TOL
    )


def test_hamilton_units() -> None:
    i, j, k = (np.eye(4)[n] for n in (1, 2, 3))
    np.testing.assert_array_equal(so3.quat_mul_wxyz(i, j), k)
    np.testing.assert_array_equal(so3.quat_mul_wxyz(j, k), i)
    np.testing.assert_array_equal(so3.quat_mul_wxyz(k, i), j)
    np.testing.assert_array_equal(so3.quat_mul_wxyz(so3.quat_mul_wxyz(i, j), k), [-1.0, 0.0, 0.0, 0.0])


@pytest.mark.parametrize(
    "bad",
    [np.zeros(4), np.array([np.nan, 0.0, 0.0, 1.0]), np.array([np.inf, 0.0, 0.0, 0.0])],
)
def test_degenerate_quaternions_raise(bad: np.ndarray) -> None:
    for fn in (
        so3.quat_normalize_wxyz,
        so3.quat_inv_wxyz,
        so3.quat_log_wxyz,
        so3.quat_to_matrix_wxyz,
        so3.quat_to_rpy_wxyz,
    ):
        with pytest.raises(so3.So3Error, match="quaternion"):
            fn(bad)
    with pytest.raises(so3.So3Error):
        so3.quat_rotate_wxyz(bad, np.ones(3))
    assert issubclass(so3.So3Error, CoreError)


def test_non_finite_matrix_raises() -> None:
    bad = np.eye(3)
    bad[1, 2] = np.nan
    with pytest.raises(so3.So3Error, match="non-finite"):
        so3.matrix_to_quat_wxyz(bad)


# ----------------------------------------------------------------------------- exp / log


@PROPERTY
@given(rotation_vectors())
def test_log_inverts_exp(phi: np.ndarray) -> None:
    q = so3.quat_exp_wxyz(phi)
    assert abs(np.linalg.norm(q) - 1.0) <= TOL
    assert q[0] >= 0.0
    np.testing.assert_allclose(so3.quat_log_wxyz(q), phi, atol=1e-9)
    np.testing.assert_allclose(so3.so3_log(so3.so3_exp(phi)), phi, atol=1e-8)


@PROPERTY
@given(unit_quats(), st.floats(min_value=0.5, max_value=2.0))
def test_exp_inverts_log_on_double_cover(q: np.ndarray, scale: float) -> None:
    for candidate in (q, -q):
        phi = so3.quat_log_wxyz(scale * candidate)
        assert np.linalg.norm(phi) <= math.pi + 1e-12
        assert same_rotation(so3.quat_exp_wxyz(phi), q, 1e-12)


@pytest.mark.parametrize(
    "angle",
    [0.0, 1e-300, 1e-12, 1e-9, 1e-6, 1e-4, 0.009999, 0.01, 0.010001, 1.0, math.pi - 1e-6, math.pi - 1e-9],
)
def test_exp_log_at_special_angles(angle: float) -> None:
    axis = np.array([0.48, -0.6, 0.64])
    phi = angle * axis
    q = so3.quat_exp_wxyz(phi)
    assert q == pytest.approx([math.cos(angle / 2), *(math.sin(angle / 2) * axis)], abs=4e-16)
    np.testing.assert_allclose(so3.quat_log_wxyz(q), phi, rtol=1e-9, atol=1e-300)
    R = so3.so3_exp(phi)
    np.testing.assert_allclose(R.T @ R, EYE3, atol=TOL)
    np.testing.assert_allclose(R, so3.quat_to_matrix_wxyz(q), atol=TOL)
    np.testing.assert_allclose(so3.so3_log(R), phi, rtol=1e-7, atol=1e-15)


def test_log_near_pi_and_w_slightly_negative() -> None:
    axis = np.array([0.0, 0.6, 0.8])
    for w in (1e-9, 0.0, -1e-9, -1e-6):
        v = math.sqrt(1.0 - w * w)
        q = np.array([w, *(v * axis)])
        phi = so3.quat_log_wxyz(q)
        theta = 2.0 * math.atan2(v, abs(w))
        assert np.linalg.norm(phi) == pytest.approx(theta, abs=1e-14)
        assert np.linalg.norm(phi) <= math.pi
        assert same_rotation(so3.quat_exp_wxyz(phi), q, 1e-14)
    # w < 0 moves to the other hemisphere: the axis flips, the angle stays ≤ π.
    q_neg = np.array([-1e-6, *(math.sqrt(1.0 - 1e-12) * axis)])
    assert np.dot(so3.quat_log_wxyz(q_neg), axis) < 0.0


def test_rotation_by_pi_matrix_log() -> None:
    axis = np.array([1.0, -2.0, 2.0]) / 3.0
    R = so3.so3_exp(math.pi * axis)
    phi = so3.so3_log(R)
    assert np.linalg.norm(phi) == pytest.approx(math.pi, abs=1e-12)
    np.testing.assert_allclose(np.abs(phi), math.pi * np.abs(axis), atol=1e-12)
    np.testing.assert_allclose(so3.so3_exp(phi), R, atol=1e-12)


@PROPERTY
@given(vectors(), vectors())
def test_skew_is_cross_product_and_unskew_inverts(v: np.ndarray, u: np.ndarray) -> None:
    S = so3.skew(v)
    np.testing.assert_allclose(S @ u, np.cross(v, u), atol=1e-12)
    np.testing.assert_array_equal(S, -S.T)
    np.testing.assert_array_equal(so3.unskew(S), v)


# ----------------------------------------------------------------------------- Jacobians


def _fd_right(phi: np.ndarray, h: float) -> np.ndarray:
    """Columns log(exp(φ)⁻¹ exp(φ + h e_i)) / h, central differences."""
    q = so3.quat_exp_wxyz(phi)
    cols = []
    for e in EYE3:
        plus = so3.quat_log_wxyz(so3.quat_mul_wxyz(so3.quat_conj_wxyz(q), so3.quat_exp_wxyz(phi + h * e)))
        minus = so3.quat_log_wxyz(so3.quat_mul_wxyz(so3.quat_conj_wxyz(q), so3.quat_exp_wxyz(phi - h * e)))
        cols.append((plus - minus) / (2.0 * h))
    return np.column_stack(cols)


def _fd_left(phi: np.ndarray, h: float) -> np.ndarray:
    """Columns log(exp(φ + h e_i) exp(φ)⁻¹) / h, central differences."""
    q_inv = so3.quat_conj_wxyz(so3.quat_exp_wxyz(phi))
    cols = []
    for e in EYE3:
        plus = so3.quat_log_wxyz(so3.quat_mul_wxyz(so3.quat_exp_wxyz(phi + h * e), q_inv))
        minus = so3.quat_log_wxyz(so3.quat_mul_wxyz(so3.quat_exp_wxyz(phi - h * e), q_inv))
        cols.append((plus - minus) / (2.0 * h))
    return np.column_stack(cols)


@PROPERTY
@given(rotation_vectors(max_angle=3.0))
def test_jacobians_match_finite_differences(phi: np.ndarray) -> None:
    h = 1e-6
    np.testing.assert_allclose(so3.right_jacobian(phi), _fd_right(phi, h), atol=1e-8)
    np.testing.assert_allclose(so3.left_jacobian(phi), _fd_left(phi, h), atol=1e-8)


@PROPERTY
@given(rotation_vectors(max_angle=3.0), vectors(bound=1.0))
def test_inverse_jacobians_are_log_derivatives(phi: np.ndarray, delta_dir: np.ndarray) -> None:
    """log(exp(φ) exp(h δ)) ≈ φ + h Jr⁻¹ δ and log(exp(h δ) exp(φ)) ≈ φ + h Jl⁻¹ δ."""
    h = 1e-6
    q = so3.quat_exp_wxyz(phi)
    d_plus, d_minus = so3.quat_exp_wxyz(h * delta_dir), so3.quat_exp_wxyz(-h * delta_dir)
    right = (so3.quat_log_wxyz(so3.quat_mul_wxyz(q, d_plus)) - so3.quat_log_wxyz(so3.quat_mul_wxyz(q, d_minus))) / (
        2.0 * h
    )
    left = (so3.quat_log_wxyz(so3.quat_mul_wxyz(d_plus, q)) - so3.quat_log_wxyz(so3.quat_mul_wxyz(d_minus, q))) / (
        2.0 * h
    )
    np.testing.assert_allclose(right, so3.right_jacobian_inv(phi) @ delta_dir, atol=1e-6)
    np.testing.assert_allclose(left, so3.left_jacobian_inv(phi) @ delta_dir, atol=1e-6)


@PROPERTY
@given(rotation_vectors())
def test_jacobian_identities(phi: np.ndarray) -> None:
    Jr, Jl = so3.right_jacobian(phi), so3.left_jacobian(phi)
    np.testing.assert_allclose(Jr @ so3.right_jacobian_inv(phi), EYE3, atol=1e-10)
    np.testing.assert_allclose(so3.right_jacobian_inv(phi) @ Jr, EYE3, atol=1e-10)
    np.testing.assert_allclose(Jl @ so3.left_jacobian_inv(phi), EYE3, atol=1e-10)
    np.testing.assert_allclose(Jl, so3.right_jacobian(-phi), atol=TOL)
    np.testing.assert_allclose(Jl, so3.so3_exp(phi) @ Jr, atol=TOL)
    np.testing.assert_allclose(so3.left_jacobian_inv(phi), so3.right_jacobian_inv(-phi), atol=TOL)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-4, 0.009999, 0.01, 0.010001, 0.5])
def test_jacobians_continuous_across_taylor_switch(angle: float) -> None:
    """Series and closed forms agree with Pinocchio at and around the small-angle switch."""
    phi = angle * np.array([0.48, -0.6, 0.64])
    np.testing.assert_allclose(so3.right_jacobian(phi), pin.Jexp3(phi), atol=1e-15)
    np.testing.assert_allclose(so3.right_jacobian_inv(phi), pin.Jlog3(pin.exp3(phi)), atol=1e-14)
    np.testing.assert_allclose(so3.so3_exp(phi), pin.exp3(phi), atol=1e-15)
    np.testing.assert_allclose(so3.right_jacobian(np.zeros(3)), EYE3, atol=0.0)


def test_inverse_jacobian_singular_at_two_pi() -> None:
    axis = np.array([0.0, 0.0, 1.0])
    near = so3.right_jacobian_inv((2.0 * math.pi - 1e-6) * axis)
    assert np.max(np.abs(near)) > 1e6
    assert np.linalg.cond(so3.right_jacobian(2.0 * math.pi * axis)) > 1e12


# ----------------------------------------------------------------------------- matrices, vectors


@PROPERTY
@given(unit_quats())
def test_matrix_quaternion_round_trip(q: np.ndarray) -> None:
    R = so3.quat_to_matrix_wxyz(q)
    np.testing.assert_allclose(R @ R.T, EYE3, atol=TOL)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=TOL)
    back = so3.matrix_to_quat_wxyz(R)
    assert back[0] >= 0.0
    assert same_rotation(back, q, 1e-12)
    np.testing.assert_allclose(so3.quat_to_matrix_wxyz(back), R, atol=TOL)
    np.testing.assert_allclose(so3.quat_to_matrix_wxyz(3.0 * q), R, atol=TOL)


@pytest.mark.parametrize(
    "q",
    [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
        [0.0, 0.6, 0.0, 0.8],
        [1e-9, 0.0, -math.sqrt(1.0 - 1e-18), 0.0],
    ],
)
def test_matrix_to_quat_every_shepperd_branch(q: list[float]) -> None:
    quat = np.array(q)
    back = so3.matrix_to_quat_wxyz(so3.quat_to_matrix_wxyz(quat))
    assert back[0] >= 0.0
    assert same_rotation(back, quat, 1e-12)


@PROPERTY
@given(unit_quats(), vectors())
def test_rotate_matches_matrix(q: np.ndarray, v: np.ndarray) -> None:
    np.testing.assert_allclose(so3.quat_rotate_wxyz(q, v), so3.quat_to_matrix_wxyz(q) @ v, atol=1e-12)
    pure = np.array([0.0, *v])
    sandwich = so3.quat_mul_wxyz(so3.quat_mul_wxyz(q, pure), so3.quat_conj_wxyz(q))
    np.testing.assert_allclose(so3.quat_rotate_wxyz(q, v), sandwich[1:], atol=1e-12)
    np.testing.assert_allclose(so3.quat_rotate_wxyz(2.5 * q, v), sandwich[1:], atol=1e-12)


@PROPERTY
@given(unit_quats())
def test_im_and_order_conversions(q: np.ndarray) -> None:
    np.testing.assert_array_equal(so3.quat_im_wxyz(q), q[1:])
    xyzw = so3.quat_wxyz_to_xyzw(q)
    np.testing.assert_array_equal(xyzw, [q[1], q[2], q[3], q[0]])
    np.testing.assert_array_equal(so3.quat_xyzw_to_wxyz(xyzw), q)


def test_im_is_attitude_error_direction() -> None:
    """Im(q_d* ⊗ q_a) points along the error rotation axis, with magnitude sin(θ/2)."""
    q_d = so3.quat_from_rpy_wxyz(0.1, -0.2, 0.3)
    err = np.array([0.02, 0.0, -0.01])
    q_a = so3.quat_mul_wxyz(q_d, so3.quat_exp_wxyz(err))
    im = so3.quat_im_wxyz(so3.quat_mul_wxyz(so3.quat_conj_wxyz(q_d), q_a))
    theta = float(np.linalg.norm(err))
    np.testing.assert_allclose(im, math.sin(theta / 2) * err / theta, atol=1e-15)


# ----------------------------------------------------------------------------- motion


@PROPERTY
@given(unit_quats(), unit_quats(), st.floats(min_value=0.0, max_value=1.0))
def test_slerp_shortest_path_constant_speed(q0: np.ndarray, q1: np.ndarray, s: float) -> None:
    total = so3.quat_distance_wxyz(q0, q1)
    assert total <= math.pi + 1e-12
    qs = so3.quat_slerp_wxyz(q0, q1, s)
    assert abs(np.linalg.norm(qs) - 1.0) <= TOL
    assert so3.quat_distance_wxyz(q0, qs) == pytest.approx(s * total, abs=1e-9)
    assert so3.quat_distance_wxyz(qs, q1) == pytest.approx((1.0 - s) * total, abs=1e-9)
    # the sign of q1 does not change the path
    assert same_rotation(so3.quat_slerp_wxyz(q0, -q1, s), qs, 1e-12)


@PROPERTY
@given(unit_quats(), unit_quats())
def test_slerp_endpoints(q0: np.ndarray, q1: np.ndarray) -> None:
    np.testing.assert_allclose(so3.quat_slerp_wxyz(q0, q1, 0.0), q0, atol=TOL)
    assert same_rotation(so3.quat_slerp_wxyz(q0, q1, 1.0), q1, 1e-12)


def test_slerp_nearly_equal_and_out_of_range() -> None:
    q0 = so3.quat_from_rpy_wxyz(0.3, 0.2, -0.1)
    q1 = so3.quat_mul_wxyz(q0, so3.quat_exp_wxyz(np.array([1e-12, 0.0, 0.0])))
    mid = so3.quat_slerp_wxyz(q0, q1, 0.5)
    np.testing.assert_allclose(mid, so3.quat_mul_wxyz(q0, so3.quat_exp_wxyz(np.array([5e-13, 0.0, 0.0]))), atol=1e-16)
    np.testing.assert_allclose(so3.quat_slerp_wxyz(q0, q0, 0.7), q0, atol=TOL)
    for s in (-0.1, 1.1, math.nan):
        with pytest.raises(so3.So3Error, match="outside"):
            so3.quat_slerp_wxyz(q0, q1, s)


@PROPERTY
@given(unit_quats(), vectors(bound=20.0), st.integers(min_value=1, max_value=50))
def test_lie_euler_matches_exact_exp_for_constant_rate(q: np.ndarray, omega: np.ndarray, steps: int) -> None:
    dt = 1e-3
    qk = q
    for _ in range(steps):
        qk = so3.quat_integrate_wxyz(qk, omega, dt)
    exact = so3.quat_mul_wxyz(q, so3.quat_exp_wxyz(omega * dt * steps))
    np.testing.assert_allclose(qk, exact, atol=1e-12)


def test_lie_euler_body_rate_convention() -> None:
    """A body-frame rate about body z, with the torso pitched, turns about the tilted axis."""
    q = so3.quat_from_rpy_wxyz(0.0, 0.5, 0.0)
    q_next = so3.quat_integrate_wxyz(q, np.array([0.0, 0.0, 1.0]), 0.1)
    world_axis = so3.quat_rotate_wxyz(q, np.array([0.0, 0.0, 1.0]))
    step = so3.quat_log_wxyz(so3.quat_mul_wxyz(q_next, so3.quat_conj_wxyz(q)))
    np.testing.assert_allclose(step, 0.1 * world_axis, atol=1e-14)


# ----------------------------------------------------------------------------- angles


@PROPERTY
@given(
    st.floats(min_value=-3.1, max_value=3.1),
    st.floats(min_value=-1.5, max_value=1.5),
    st.floats(min_value=-3.1, max_value=3.1),
)
def test_rpy_round_trip(roll: float, pitch: float, yaw: float) -> None:
    q = so3.quat_from_rpy_wxyz(roll, pitch, yaw)
    assert abs(np.linalg.norm(q) - 1.0) <= TOL
    rx, ry, rz = (so3.so3_exp(angle * EYE3[i]) for i, angle in enumerate((roll, pitch, yaw)))
    np.testing.assert_allclose(so3.quat_to_matrix_wxyz(q), rz @ ry @ rx, atol=TOL)
    back = so3.quat_to_rpy_wxyz(q)
    assert back == pytest.approx((roll, pitch, yaw), abs=1e-9)
    assert so3.quat_to_rpy_wxyz(-q) == pytest.approx((roll, pitch, yaw), abs=1e-9)


@pytest.mark.parametrize("pitch", [math.pi / 2, -math.pi / 2])
def test_rpy_at_gimbal_lock_reproduces_rotation(pitch: float) -> None:
    q = so3.quat_from_rpy_wxyz(0.4, pitch, -0.3)
    roll, pitch_back, yaw = so3.quat_to_rpy_wxyz(q)
    assert pitch_back == pytest.approx(pitch, abs=1e-7)
    assert yaw == 0.0
    assert so3.quat_distance_wxyz(so3.quat_from_rpy_wxyz(roll, pitch_back, yaw), q) <= 1e-7


@PROPERTY
@given(unit_quats())
def test_tilt_angle(q: np.ndarray) -> None:
    body_z_world = so3.quat_to_matrix_wxyz(q)[:, 2]
    expected = math.acos(max(-1.0, min(1.0, float(body_z_world[2]))))
    assert so3.tilt_angle_wxyz(q) == pytest.approx(expected, abs=1e-7)
    assert so3.tilt_angle_wxyz(-2.0 * q) == pytest.approx(so3.tilt_angle_wxyz(q), abs=TOL)


def test_tilt_angle_values() -> None:
    assert so3.tilt_angle_wxyz(so3.quat_from_rpy_wxyz(0.0, 0.0, 2.0)) == pytest.approx(0.0, abs=1e-15)
    assert so3.tilt_angle_wxyz(so3.quat_from_rpy_wxyz(0.0, 0.3, 1.0)) == pytest.approx(0.3, abs=1e-15)
    assert so3.tilt_angle_wxyz(so3.quat_from_rpy_wxyz(-1e-9, 0.0, 0.0)) == pytest.approx(1e-9, rel=1e-9)
    assert so3.tilt_angle_wxyz(np.array([0.0, 1.0, 0.0, 0.0])) == pytest.approx(math.pi, abs=1e-15)


@PROPERTY
@given(unit_quats(), rotation_vectors())
def test_distance_is_geodesic_and_sign_invariant(p: np.ndarray, phi: np.ndarray) -> None:
    q = so3.quat_mul_wxyz(p, so3.quat_exp_wxyz(phi))
    angle = float(np.linalg.norm(phi))
    for a, b in ((p, q), (-p, q), (p, -q), (q, p), (3.0 * p, 0.5 * q)):
        assert so3.quat_distance_wxyz(a, b) == pytest.approx(angle, abs=1e-9)
    assert so3.quat_distance_wxyz(p, p) == pytest.approx(0.0, abs=1e-15)


# ----------------------------------------------------------------------------- Pinocchio


@PROPERTY
@given(rotation_vectors(max_angle=math.pi - 1e-3))
def test_agrees_with_pinocchio(phi: np.ndarray) -> None:
    R = pin.exp3(phi)
    np.testing.assert_allclose(so3.so3_exp(phi), R, atol=TOL)
    np.testing.assert_allclose(so3.so3_log(R), pin.log3(R), atol=1e-10)
    np.testing.assert_allclose(so3.right_jacobian(phi), pin.Jexp3(phi), atol=TOL)
    np.testing.assert_allclose(so3.right_jacobian_inv(phi), pin.Jlog3(R), atol=1e-10)
    quat_xyzw = pin.exp3_quat(phi)
    q = so3.quat_exp_wxyz(phi)
    assert same_rotation(so3.quat_wxyz_to_xyzw(q), quat_xyzw, 1e-12)


@PROPERTY
@given(unit_quats(), unit_quats())
def test_agrees_with_pinocchio_quaternion(p: np.ndarray, q: np.ndarray) -> None:
    pin_p = pin.Quaternion(so3.quat_wxyz_to_xyzw(p))
    pin_q = pin.Quaternion(so3.quat_wxyz_to_xyzw(q))
    assert pin_p.w == p[0]
    np.testing.assert_allclose(so3.quat_to_matrix_wxyz(p), pin_p.matrix(), atol=TOL)
    np.testing.assert_allclose(so3.quat_xyzw_to_wxyz((pin_p * pin_q).coeffs()), so3.quat_mul_wxyz(p, q), atol=TOL)
    assert same_rotation(so3.quat_xyzw_to_wxyz(pin.Quaternion(pin_p.matrix()).coeffs()), p, 1e-12)


# ----------------------------------------------------------------------------- MuJoCo


@PROPERTY
@given(unit_quats(), unit_quats(), vectors())
def test_agrees_with_mujoco(p: np.ndarray, q: np.ndarray, v: np.ndarray) -> None:
    product = np.zeros(4)
    mujoco.mju_mulQuat(product, p, q)
    np.testing.assert_allclose(so3.quat_mul_wxyz(p, q), product, atol=TOL)

    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, p)
    np.testing.assert_allclose(so3.quat_to_matrix_wxyz(p), mat.reshape(3, 3), atol=TOL)

    rotated = np.zeros(3)
    mujoco.mju_rotVecQuat(rotated, v, p)
    np.testing.assert_allclose(so3.quat_rotate_wxyz(p, v), rotated, atol=1e-12)

    for candidate in (p, -p):
        velocity = np.zeros(3)
        mujoco.mju_quat2Vel(velocity, candidate, 1.0)
        phi = so3.quat_log_wxyz(candidate)
        if abs(p[0]) > 1e-6:
            np.testing.assert_allclose(phi, velocity, atol=1e-9)
        else:  # a half turn: +π n and −π n are the same rotation, either is a valid log
            assert np.linalg.norm(phi) == pytest.approx(np.linalg.norm(velocity), abs=1e-9)
            assert same_rotation(so3.quat_exp_wxyz(phi), so3.quat_exp_wxyz(velocity), 1e-9)


@PROPERTY
@given(rotation_vectors(), st.floats(min_value=1e-3, max_value=0.1))
def test_agrees_with_mujoco_axis_angle_and_velocity(phi: np.ndarray, dt: float) -> None:
    angle = float(np.linalg.norm(phi))
    axis = phi / angle if angle > 0.0 else np.array([1.0, 0.0, 0.0])
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, axis, angle)
    np.testing.assert_allclose(so3.quat_exp_wxyz(phi), quat, atol=TOL)
    velocity = np.zeros(3)
    mujoco.mju_quat2Vel(velocity, quat, dt)
    np.testing.assert_allclose(so3.quat_log_wxyz(quat) / dt, velocity, atol=1e-9 / dt)
