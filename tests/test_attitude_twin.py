"""The sign of the wheel-torque mapping, proven in the MuJoCo twin.

Gravity off, the robot floating 1 m above the floor, tilted 0.3 rad about a
horizontal axis between roll and pitch, at rest. The lowlevel PD alone
(``u_body = −Kp Im(q_d* ⊗ q_a) − Kd ω``, q_d upright) mapped with
``τ = −Aᵀ u_body`` brings it upright; the opposite mapping (the reference
simulator's sign error) does not.
"""

from __future__ import annotations

import numpy as np
import pytest

from core import so3
from core.params import Robot
from lowlevel.attitude import AttitudeController, body_torque_to_wheel_torques, wheel_torques_to_body_torque
from lowlevel.config import AttitudeConfig
from sim.twin import Twin

TILT_AXIS = np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)
UPRIGHT = np.array([1.0, 0.0, 0.0, 0.0])


def run_pd(robot: Robot, mapping_sign: float, duration_s: float = 2.0) -> list[float]:
    """Tilt (rad) after every 1 ms step with wheel torques ``τ = mapping_sign · Aᵀ u_body``."""
    twin = Twin(robot, gravity=False)
    law = AttitudeController(
        AttitudeConfig(), robot.wheels.axes_matrix, robot.limits.wheel_torque_max, robot.limits.wheel_speed_max
    )
    reading = twin.reset(position=(0.0, 0.0, 1.0), quat_wxyz=so3.quat_exp_wxyz(0.3 * TILT_AXIS))
    tilts = []
    for _ in range(round(duration_s / twin.dt)):
        u_body = law.body_torque(UPRIGHT, np.zeros(3), reading.imu_quat_wxyz, reading.imu_gyro_body)
        reading = twin.step(mapping_sign * (robot.wheels.axes_matrix.T @ u_body), 0.0)
        tilts.append(so3.tilt_angle_wxyz(twin.truth().quat_wxyz))
    return tilts


@pytest.mark.parametrize("profile", ["sim", "hardware"])
def test_minus_a_transpose_brings_the_robot_upright(profile: str, robot: Robot, robot_hw: Robot) -> None:
    r = robot if profile == "sim" else robot_hw
    tilts = run_pd(r, -1.0)
    assert tilts[0] == pytest.approx(0.3, abs=0.01)
    assert tilts[-1] < 0.01
    assert max(tilts) <= 0.3 + 1e-3  # no overshoot beyond the initial tilt


def test_plus_a_transpose_does_not_converge(robot: Robot) -> None:
    tilts = run_pd(robot, +1.0)
    assert max(tilts) > 1.0
    # it tumbles (or stalls tilted at the wheel-speed limit): still beyond the initial tilt at the end
    assert max(tilts[-500:]) > 0.3


def test_mapping_functions_realize_the_body_torque(robot: Robot) -> None:
    """``τ = −Aᵀ u`` is the mapping the controller uses; its image on the torso is ``−A τ = u``."""
    rng = np.random.default_rng(3)
    for _ in range(5):
        u = rng.normal(size=3)
        tau = body_torque_to_wheel_torques(u, robot.wheels.axes_matrix)
        np.testing.assert_allclose(tau, -robot.wheels.axes_matrix.T @ u)
        np.testing.assert_allclose(wheel_torques_to_body_torque(tau, robot.wheels.axes_matrix), u, atol=1e-12)


def test_wheel_torque_reacts_on_the_torso_as_minus_a(robot: Robot) -> None:
    """A torque on wheel 1 alone spins the torso about −a₁ (the convention the mapping rests on)."""
    twin = Twin(robot, gravity=False)
    twin.reset(position=(0.0, 0.0, 1.0))
    for _ in range(10):
        twin.step(np.array([0.5, 0.0, 0.0]), 0.0)
    truth = twin.truth()
    a1 = robot.wheels.axes_matrix[:, 0]
    assert truth.wheel_speeds[0] > 0.0  # the wheel spins up about +a₁
    # the torso turns the other way (not exactly along −a₁: its inertia is not isotropic)
    assert float(truth.angular_velocity_body @ a1) / np.linalg.norm(truth.angular_velocity_body) < -0.8
