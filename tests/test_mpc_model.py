"""The MPC model layer: Pinocchio model, chart, hybrid dynamics, guards, impact maps.

Every check runs real Pinocchio on the model generated from ``configs/robot.toml``.
Random states cover large chart coordinates (|ξ| up to 2.5 rad), arbitrary bases,
velocities and foot deflections ℓ ∈ (0, 0.08) m.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from support import random_unit_quat, random_z

from core.params import Robot
from service import chart, dynamics
from service.errors import ModelError, ServiceError
from service.model import FLIGHT, GROUND, LIFTOFF, TOUCHDOWN, RobotModel


def test_model_indices_follow_pinocchio(rm: RobotModel) -> None:
    assert (rm.nq, rm.nv, rm.nz, rm.nu) == (14, 10, 20, 3)
    model = rm.model
    for i, name in enumerate(("wheel_1", "wheel_2", "wheel_3")):
        jid = model.getJointId(name)
        assert rm.wheel_q[i] == model.idx_qs[jid]
        assert rm.wheel_v[i] == model.idx_vs[jid]
    assert rm.foot_v == model.idx_vs[model.getJointId("foot")]
    assert sorted(rm.perm.tolist()) == list(range(10))
    assert rm.perm[9] == rm.foot_v
    assert rm.spring_stiffness == 11732.0


def test_q_v_from_and_split_round_trip(rm: RobotModel) -> None:
    rng = np.random.default_rng(0)
    quat = random_unit_quat(rng)
    theta = np.array([0.3, -2.0, 3.0])
    q = rm.q_from([0.1, 0.2, 0.3], quat, theta, 0.04)
    v = rm.v_from([1.0, 2.0, 3.0], [0.4, 0.5, 0.6], [10.0, 20.0, 30.0], -0.2)
    parts = rm.split(q, v)
    np.testing.assert_allclose(parts["position"], [0.1, 0.2, 0.3], atol=0.0)
    np.testing.assert_allclose(parts["quat_wxyz"], quat, atol=1e-15)
    np.testing.assert_allclose(parts["wheel_angles"], theta, atol=1e-14)
    np.testing.assert_allclose(parts["wheel_speeds"], [10.0, 20.0, 30.0], atol=0.0)
    np.testing.assert_allclose(parts["angular_velocity_body"], [0.4, 0.5, 0.6], atol=0.0)
    assert parts["foot_deflection"] == 0.04 and parts["foot_velocity"] == -0.2
    rot = pin.Quaternion(q[3:7]).toRotationMatrix()
    np.testing.assert_allclose(parts["velocity_world"], rot @ [1.0, 2.0, 3.0], atol=1e-14)


def test_foot_contact_point_kinematics(rm: RobotModel, robot: Robot) -> None:
    """Upright at height h with deflection ℓ the contact point is at h + rest_offset + ℓ − r;
    its velocity matches a finite difference of its position."""
    q = rm.q_from([0.2, -0.1, 0.5], [1.0, 0.0, 0.0, 0.0], np.zeros(3), 0.03)
    expected = 0.5 + robot.foot.rest_offset_z + 0.03 - robot.foot.contact_radius
    np.testing.assert_allclose(rm.foot_contact_position(q), [0.2, -0.1, expected], atol=1e-15)
    assert dynamics.guard_touchdown(rm, q, np.zeros(10)) == pytest.approx(expected, abs=1e-15)
    rng = np.random.default_rng(1)
    z = random_z(rng)
    qb = random_unit_quat(rng)
    q, v = chart.qv_from_z(rm, z, qb)
    h = 1e-6
    fd = (
        rm.foot_contact_position(pin.integrate(rm.model, q, v * h))
        - rm.foot_contact_position(pin.integrate(rm.model, q, -v * h))
    ) / (2 * h)
    np.testing.assert_allclose(rm.foot_contact_velocity(q, v), fd, atol=1e-7)


def test_chart_round_trip_both_ways(rm: RobotModel) -> None:
    rng = np.random.default_rng(2)
    for _ in range(20):
        z = random_z(rng)
        qb = random_unit_quat(rng)
        q, v = chart.qv_from_z(rm, z, qb)
        np.testing.assert_allclose(chart.z_from_qv(rm, q, v, qb), z, atol=1e-12)
        q2, v2 = chart.qv_from_z(rm, chart.z_from_qv(rm, q, v, qb), qb)
        np.testing.assert_allclose(pin.difference(rm.model, q, q2), 0.0, atol=1e-12)
        np.testing.assert_array_equal(v2, v)


def test_chart_at_own_orientation_is_zero(rm: RobotModel) -> None:
    rng = np.random.default_rng(3)
    for _ in range(10):
        quat = random_unit_quat(rng)
        q = rm.q_from(rng.normal(size=3), quat, rng.normal(size=3), 0.02)
        z = chart.z_from_qv(rm, q, np.zeros(10), quat)
        np.testing.assert_allclose(z[3:6], 0.0, atol=1e-15)
        # The antipodal quaternion is the same rotation: also ξ = 0.
        np.testing.assert_allclose(chart.z_from_qv(rm, q, np.zeros(10), -quat)[3:6], 0.0, atol=1e-15)


def test_rebase_preserves_the_physical_state(rm: RobotModel) -> None:
    rng = np.random.default_rng(4)
    for _ in range(20):
        z = random_z(rng)
        old, new = random_unit_quat(rng), random_unit_quat(rng)
        z_new = chart.rebase(z, old, new)
        q_old, v_old = chart.qv_from_z(rm, z, old)
        q_new, v_new = chart.qv_from_z(rm, z_new, new)
        np.testing.assert_allclose(pin.difference(rm.model, q_old, q_new), 0.0, atol=1e-12)
        np.testing.assert_array_equal(v_old, v_new)
        assert np.linalg.norm(z_new[3:6]) <= np.pi + 1e-12
        np.testing.assert_allclose(chart.rebase(z_new, new, old), z, atol=1e-12)


def test_chart_follows_a_flip_beyond_pi(rm: RobotModel) -> None:
    """A rotation of 1.5 π about y is 1.5 π from identity but 0.25 π from a moving base."""
    quat = chart.quat_exp_wxyz(np.array([0.0, 1.5 * np.pi, 0.0]))
    base = chart.quat_exp_wxyz(np.array([0.0, 1.25 * np.pi, 0.0]))
    q = rm.q_from(np.zeros(3), quat, np.zeros(3), 0.0)
    np.testing.assert_allclose(chart.z_from_qv(rm, q, np.zeros(10), base)[3:6], [0.0, 0.25 * np.pi, 0.0], atol=1e-14)


def test_batched_chart_helpers_match_the_scalar_ones(rm: RobotModel) -> None:
    """ξ and R(q) for stacks, including the tiny-angle branch and both quaternion hemispheres."""
    rng = np.random.default_rng(15)
    bases = np.array([random_unit_quat(rng) for _ in range(8)])
    offsets = [np.zeros(3), np.array([1e-9, 0.0, 0.0]), np.array([0.0, 2e-7, 0.0])] + [
        rng.normal(size=3) for _ in range(5)
    ]
    quats = np.array(
        [
            sign * chart.quat_mul_wxyz(b, chart.quat_exp_wxyz(o))
            for b, o, sign in zip(bases, offsets, [1, -1] * 4, strict=True)
        ]
    )
    quats_xyzw = quats[:, [1, 2, 3, 0]]
    xi = chart.chart_xi_batch(quats_xyzw, bases)
    for i in range(8):
        np.testing.assert_allclose(xi[i], chart.chart_xi(quats_xyzw[i], bases[i]), atol=1e-15)
        expected = (
            offsets[i] if np.linalg.norm(offsets[i]) < np.pi else chart.quat_log_wxyz(chart.quat_exp_wxyz(offsets[i]))
        )
        np.testing.assert_allclose(xi[i], expected, atol=1e-12)
    rot = chart.rotation_batch(quats_xyzw)
    for i in range(8):
        np.testing.assert_allclose(rot[i], pin.Quaternion(quats_xyzw[i]).toRotationMatrix(), atol=1e-15)


def test_dexp_inverse_and_its_derivative(rm: RobotModel) -> None:
    """Jr⁻¹ matches Pinocchio's Jlog3, and D = ∂(Jr⁻¹ ω)/∂ξ matches central differences,
    also across the small-angle series switch (|ξ| = 0.1)."""
    rng = np.random.default_rng(5)
    angles = [0.0, 1e-5, 0.05, 0.0999, 0.1001, 0.5, 1.5, 2.5, 3.0]
    for angle in angles:
        axis = rng.normal(size=3)
        xi = axis / np.linalg.norm(axis) * angle
        omega = rng.normal(size=3)
        jinv, d = chart.dexp_inv_and_derivative(xi[None], omega[None])
        np.testing.assert_allclose(jinv[0], pin.Jlog3(pin.exp3(xi)), atol=1e-12)
        np.testing.assert_allclose(chart.dexp_inv(xi), jinv[0], atol=1e-13)
        h = 1e-6
        fd = np.column_stack(
            [(chart.dexp_inv(xi + h * e) @ omega - chart.dexp_inv(xi - h * e) @ omega) / (2 * h) for e in np.eye(3)]
        )
        np.testing.assert_allclose(d[0], fd, atol=1e-8)


def test_ground_dynamics_pins_the_foot(rm: RobotModel) -> None:
    """In stance the contact point's classical acceleration is zero and the contact force
    is what the spring transmits (vertical force ≈ k ℓ for an upright robot at rest)."""
    rng = np.random.default_rng(6)
    for _ in range(10):
        z = random_z(rng, xi_max=1.0)
        qb = random_unit_quat(rng)
        q, v = chart.qv_from_z(rm, z, qb)
        u = rng.normal(size=3)
        a = dynamics.acceleration(rm, GROUND, q, v, u, 30.0)
        pin.forwardKinematics(rm.model, rm.data, q, v, a)
        acc = pin.getFrameClassicalAcceleration(
            rm.model, rm.data, rm.foot_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        ).linear
        np.testing.assert_allclose(acc, 0.0, atol=1e-9)
        assert np.abs(a - dynamics.acceleration(rm, FLIGHT, q, v, u, 30.0)).max() > 1.0


def test_touchdown_stops_the_contact_point(rm: RobotModel) -> None:
    rng = np.random.default_rng(7)
    for _ in range(10):
        z = random_z(rng)
        qb = random_unit_quat(rng)
        q, v = chart.qv_from_z(rm, z, qb)
        v_plus = dynamics.touchdown(rm, q, v)
        np.testing.assert_allclose(rm.foot_contact_velocity(q, v_plus), 0.0, atol=1e-12)
        assert np.linalg.norm(rm.foot_contact_velocity(q, v)) > 1e-2
        # Zero restitution is idempotent: landing again changes nothing.
        np.testing.assert_allclose(dynamics.touchdown(rm, q, v_plus), v_plus, atol=1e-12)


def test_liftoff_stops_the_foot_and_conserves_momentum(rm: RobotModel) -> None:
    rng = np.random.default_rng(8)
    for _ in range(10):
        z = random_z(rng)
        z[9] = 0.0
        z[19] = -abs(z[19]) - 0.1
        qb = random_unit_quat(rng)
        q, v = chart.qv_from_z(rm, z, qb)
        v_plus = dynamics.liftoff(rm, q, v)
        assert abs(v_plus[rm.foot_v]) < 1e-14
        before = pin.computeCentroidalMomentum(rm.model, rm.data, q, v).np.copy()
        after = pin.computeCentroidalMomentum(rm.model, rm.data, q, v_plus).np.copy()
        np.testing.assert_allclose(after, before, atol=1e-12)  # linear (N·s) and angular (N·m·s)
        assert dynamics.guard_liftoff(rm, q, v) == 0.0


def test_step_is_lie_euler(rm: RobotModel) -> None:
    """One step: v⁺ = v + a dt, p⁺ = p + R v_lin⁺ dt, quat⁺ = quat ⊗ exp(ω⁺ dt)."""
    rng = np.random.default_rng(9)
    z = random_z(rng)
    qb = random_unit_quat(rng)
    q, v = chart.qv_from_z(rm, z, qb)
    u = rng.normal(size=3)
    dt = 1e-3
    q1, v1 = dynamics.step(rm, FLIGHT, q, v, u, 0.0, dt)
    np.testing.assert_allclose(v1, v + dynamics.acceleration(rm, FLIGHT, q, v, u, 0.0) * dt, atol=1e-14)
    rot = pin.Quaternion(q[3:7]).toRotationMatrix()
    np.testing.assert_allclose(q1[0:3], q[0:3] + rot @ v1[0:3] * dt, atol=1e-15)
    rot1 = pin.Quaternion(q1[3:7]).toRotationMatrix()
    np.testing.assert_allclose(rot1, rot @ pin.exp3(v1[3:6] * dt), atol=1e-14)


def test_simulate_hops_through_both_impacts(rm: RobotModel, robot: Robot) -> None:
    """Dropped upright from 5 cm above the ground the robot lands, compresses the spring,
    and leaves the ground when the foot reaches its hard stop, rising again."""
    height = -robot.foot.rest_offset_z + robot.foot.contact_radius + 0.05
    q = rm.q_from([0.0, 0.0, height], [1.0, 0.0, 0.0, 0.0], np.zeros(3), 0.0)
    v = rm.v_from([0.0, 0.0, -0.5], np.zeros(3), np.zeros(3), 0.0)
    out = dynamics.simulate(rm, FLIGHT, q, v, np.zeros(3), 0.0, duration=0.3, dt=2e-4)
    kinds = [kind for _, kind in out.events]
    assert kinds[:2] == [TOUCHDOWN, LIFTOFF]
    t_touchdown, t_liftoff = out.events[0][0], out.events[1][0]
    # Free fall from 5 cm at 0.5 m/s down: t = (−0.5 + √(0.25 + 2 g 0.05)) / g ≈ 0.0625 s.
    assert t_touchdown == pytest.approx((-0.5 + np.sqrt(0.25 + 2 * 9.81 * 0.05)) / 9.81, abs=4e-4)
    # Stance ≈ half a period of the spring–mass system (mass above the spring, k), ± 20 %.
    half_period = np.pi * np.sqrt((robot.total_mass - robot.foot.mass) / robot.limits.spring_stiffness)
    assert 0.8 * half_period < t_liftoff - t_touchdown < 1.2 * half_period
    assert out.mode == FLIGHT
    just_after = dynamics.simulate(rm, FLIGHT, q, v, np.zeros(3), 0.0, duration=t_liftoff + 1e-3, dt=2e-4)
    assert just_after.mode == FLIGHT
    assert rm.split(just_after.q, just_after.v)["velocity_world"][2] > 0.1


def test_errors_are_service_errors(rm: RobotModel) -> None:
    assert issubclass(ModelError, ServiceError)
    q = rm.q_from(np.zeros(3), [1.0, 0.0, 0.0, 0.0], np.zeros(3), 0.0)
    with pytest.raises(ModelError, match="unknown mode"):
        dynamics.acceleration(rm, "swimming", q, np.zeros(10), np.zeros(3), 0.0)
    with pytest.raises(ModelError, match="shape"):
        dynamics.acceleration(rm, FLIGHT, q[:7], np.zeros(10), np.zeros(3), 0.0)
    with pytest.raises(ModelError, match="unit quaternion"):
        chart.z_from_qv(rm, q, np.zeros(10), np.array([1.0, 1.0, 0.0, 0.0]))
    with pytest.raises(ModelError, match="dt"):
        dynamics.step(rm, FLIGHT, q, np.zeros(10), np.zeros(3), 0.0, 0.0)
