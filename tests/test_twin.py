"""The MuJoCo twin: landing and contact, actuator limits, disturbances, model error, sensors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core import so3
from core.params import Robot
from sim.errors import SimError
from sim.sensors import SensorConfig, SensorReading
from sim.twin import ModelError, Twin


def test_drop_lands_on_the_foot_and_reports_contact(robot: Robot) -> None:
    twin = Twin(robot)
    twin.reset(position=(0.0, 0.0, 0.5))
    assert not twin.truth().contact
    contacts, heights, deflections = [], [], []
    for _ in range(400):
        twin.step(np.zeros(3), 0.0)
        truth = twin.truth()
        contacts.append(truth.contact)
        heights.append(truth.position[2])
        deflections.append(truth.foot_deflection)
    contact = np.array(contacts)
    first = int(np.argmax(contact))
    # free fall of the 0.12 m gap between foot sphere and floor: t = sqrt(2 h / g) ≈ 0.156 s
    assert first * twin.dt == pytest.approx(math.sqrt(2 * 0.12 / robot.gravity), abs=0.01)
    stance = contact[first : first + 50]
    assert np.all(stance)
    # in stance the spring compresses and the torso sinks below its free length above the floor
    assert max(deflections[first : first + 80]) > 0.02
    assert min(heights) < -robot.foot.rest_offset_z + robot.foot.contact_radius - 0.02


def test_wheel_torque_and_foot_force_limits(robot: Robot) -> None:
    twin = Twin(robot, gravity=False)
    twin.reset(position=(0.0, 0.0, 1.0))
    twin.step(np.array([100.0, -100.0, 3.0]), -50.0)
    truth = twin.truth()
    np.testing.assert_allclose(truth.wheel_torques_applied, [15.0, -15.0, 3.0])
    assert truth.foot_force_applied == 0.0
    twin.step(np.zeros(3), 1e4)
    assert twin.truth().foot_force_applied == pytest.approx(robot.foot.cable_force_max)
    twin.step(np.zeros(3), 120.0)
    assert twin.truth().foot_force_applied == pytest.approx(120.0)


def test_wheel_speed_limit_stops_accelerating_torque(robot: Robot) -> None:
    twin = Twin(robot, gravity=False)
    twin.reset(position=(0.0, 0.0, 1.0))
    for _ in range(1000):
        twin.step(np.array([15.0, 0.0, 0.0]), 0.0)
        if twin.truth().wheel_speeds[0] >= robot.limits.wheel_speed_max:
            break
    twin.step(np.array([15.0, 0.0, 0.0]), 0.0)
    truth = twin.truth()
    speed = truth.wheel_speeds[0]
    assert robot.limits.wheel_speed_max <= speed < robot.limits.wheel_speed_max + 20.0
    assert truth.wheel_torques_applied[0] == 0.0
    twin.step(np.array([-15.0, 0.0, 0.0]), 0.0)  # braking is always allowed
    assert twin.truth().wheel_torques_applied[0] == -15.0


def test_hardware_profile_torque_limit(robot_hw: Robot) -> None:
    twin = Twin(robot_hw, gravity=False)
    twin.reset(position=(0.0, 0.0, 1.0))
    twin.step(np.array([100.0, -100.0, 0.0]), 0.0)
    np.testing.assert_allclose(twin.truth().wheel_torques_applied, [1.5, -1.5, 0.0])


def test_disturbance_changes_velocity_by_impulse_over_mass(robot: Robot) -> None:
    twin = Twin(robot, gravity=False)
    twin.add_disturbance(0.1, 0.25, (100.0, 0.0, -40.0))
    twin.reset(position=(0.0, 0.0, 1.0))
    velocities = []
    for _ in range(400):
        twin.step(np.zeros(3), 0.0)
        velocities.append(twin.truth().velocity.copy())
    v = np.array(velocities)
    np.testing.assert_allclose(v[90], 0.0, atol=1e-9)  # nothing before t_start
    expected = np.array([100.0, 0.0, -40.0]) * 0.15 / twin.total_mass
    np.testing.assert_allclose(v[300], expected, rtol=0.03, atol=0.02)
    np.testing.assert_allclose(v[399], v[300], atol=0.02)  # nothing after t_end


def test_model_error_changes_mass_and_spring(robot: Robot) -> None:
    twin = Twin(robot, model_error=ModelError(torso_mass_scale=1.2, spring_stiffness_scale=0.5))
    assert twin.total_mass == pytest.approx(robot.total_mass + 0.2 * robot.torso.mass)
    foot_joint = twin.model.joint("foot").id
    assert twin.model.jnt_stiffness[foot_joint] == pytest.approx(0.5 * robot.limits.spring_stiffness)
    assert twin.nominal_robot is robot


def test_bad_commands_raise_sim_errors(robot: Robot) -> None:
    twin = Twin(robot)
    with pytest.raises(SimError):
        twin.step(np.array([np.nan, 0.0, 0.0]), 0.0)
    with pytest.raises(SimError):
        twin.step(np.zeros(2), 0.0)
    with pytest.raises(SimError):
        twin.reset(quat_wxyz=(0.0, 0.0, 0.0, 0.0))


def test_encoders_are_quantized(robot: Robot) -> None:
    twin = Twin(robot, gravity=False)
    twin.reset(position=(0.0, 0.0, 1.0))
    wheel_step = 2 * math.pi / robot.actuators.wheel_encoder_counts_per_rev
    foot_step = 1e-3 / robot.foot.encoder_counts_per_mm
    readings: list[SensorReading] = []
    for _ in range(100):
        readings.append(twin.step(np.array([0.002, 0.0, 0.0]), 40.0))
    angles = np.array([r.wheel_angles[0] for r in readings])
    deflections = np.array([r.foot_deflection for r in readings])
    np.testing.assert_allclose(angles / wheel_step, np.round(angles / wheel_step), atol=1e-6)
    np.testing.assert_allclose(deflections / foot_step, np.round(deflections / foot_step), atol=1e-6)
    # the quantization is visible: the angle climbs in whole counts, so slow motion shows repeated values
    counts = np.round(angles / wheel_step)
    assert np.all(np.diff(counts) >= 0) and len(np.unique(counts)) < len(counts)
    truth = twin.truth()
    assert abs(readings[-1].wheel_angles[0] - truth.wheel_angles[0]) <= wheel_step / 2 + 1e-12
    # speed from the encoder difference is a whole number of counts per step
    speeds = np.array([r.wheel_speeds[0] for r in readings[1:]])
    per_step = speeds * twin.dt / wheel_step
    np.testing.assert_allclose(per_step, np.round(per_step), atol=1e-6)


def test_mocap_latency_and_rate(robot: Robot) -> None:
    latency = 0.02
    twin = Twin(robot, sensors=SensorConfig(mocap_latency=latency, mocap_rate_hz=120.0))
    twin.reset(position=(0.0, 0.0, 0.6), quat_wxyz=so3.quat_from_rpy_wxyz(0.1, 0.0, 0.0))
    marker_truth: dict[float, np.ndarray] = {}
    delivered: list[tuple[float, float, np.ndarray]] = []
    for _ in range(200):
        truth = twin.truth()
        marker_truth[round(truth.t, 6)] = twin.sensors.marker_position(truth.position, truth.quat_wxyz)
        reading = twin.step(np.zeros(3), 0.0)
        truth = twin.truth()
        marker_truth[round(truth.t, 6)] = twin.sensors.marker_position(truth.position, truth.quat_wxyz)
        # the sensor model's marker is MuJoCo's mocap_marker site
        np.testing.assert_allclose(marker_truth[round(truth.t, 6)], twin.data.site("mocap_marker").xpos, atol=1e-12)
        if reading.mocap_position is not None:
            assert reading.mocap_fresh and reading.mocap_t is not None
            delivered.append((reading.t, reading.mocap_t, reading.mocap_position))
    assert delivered, "no mocap sample delivered"
    for t_read, t_sample, position in delivered:
        assert t_read - t_sample == pytest.approx(latency, abs=twin.dt / 2)
        np.testing.assert_allclose(position, marker_truth[round(t_sample, 6)], atol=1e-12)
    sample_times = np.array([d[1] for d in delivered])
    assert np.diff(sample_times) == pytest.approx(np.full(len(sample_times) - 1, 1 / 120), abs=twin.dt)
    # the robot falls, so a delayed sample lags the present by ≈ v · latency
    last_t, _, last_position = delivered[-1]
    assert last_position[2] > marker_truth[round(last_t, 6)][2] + 0.01


def noisy_twin(robot: Robot, seed: int) -> Twin:
    sensors = SensorConfig(imu_gyro_noise=0.01, imu_gyro_bias=0.005, imu_quat_noise=0.002, mocap_noise=0.001)
    return Twin(robot, seed=seed, sensors=sensors, gravity=False)


def collect_gyro(twin: Twin, steps: int = 50) -> np.ndarray:
    twin.reset(position=(0.0, 0.0, 1.0))
    return np.array([twin.step(np.zeros(3), 0.0).imu_gyro_body for _ in range(steps)])


def test_seeded_noise_is_reproducible(robot: Robot) -> None:
    a = collect_gyro(noisy_twin(robot, seed=7))
    b = collect_gyro(noisy_twin(robot, seed=7))
    c = collect_gyro(noisy_twin(robot, seed=8))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    # the robot is at rest: the readings are bias + white noise of the configured size
    assert 0.005 < float(np.std(a - a.mean(axis=0))) < 0.02
    twin = noisy_twin(robot, seed=7)
    first = collect_gyro(twin)
    np.testing.assert_array_equal(first, collect_gyro(twin))  # reset restarts the stream


def test_ideal_sensors_report_the_truth(robot: Robot) -> None:
    twin = Twin(robot, sensors=SensorConfig(quantize=False, wheel_speed_source="drive"))
    reading = twin.reset(
        position=(0.1, -0.2, 0.7),
        quat_wxyz=so3.quat_from_rpy_wxyz(0.2, -0.1, 0.5),
        angular_velocity_body=(0.3, 0.2, -0.1),
    )
    for _ in range(5):
        reading = twin.step(np.array([0.1, -0.2, 0.3]), 20.0)
    truth = twin.truth()
    np.testing.assert_allclose(reading.imu_quat_wxyz, truth.quat_wxyz, atol=1e-12)
    np.testing.assert_allclose(reading.imu_gyro_body, truth.angular_velocity_body, atol=1e-12)
    np.testing.assert_allclose(reading.wheel_angles, truth.wheel_angles, atol=1e-12)
    np.testing.assert_allclose(reading.wheel_speeds, truth.wheel_speeds, atol=1e-12)
    assert reading.foot_deflection == pytest.approx(truth.foot_deflection, abs=1e-12)
