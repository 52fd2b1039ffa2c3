"""The 1 kHz code's float shortcuts (per component in Python floats instead of 3- and 4-element arrays)
give the bits of the array formulas they replaced: the attitude law and its limits, the estimator's
propagation, the plan tracker's slerp (one arc per interval, never another plan's), the encoder
quantizer; and the reading check takes a backend's arrays without converting them."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from core import so3
from core.params import Robot
from core.so3 import quat_slerp_arc_wxyz, quat_slerp_at_wxyz, quat_slerp_wxyz
from lowlevel.attitude import AttitudeController, body_torque_to_wheel_torques, wheel_torques_to_body_torque
from lowlevel.backends.base import MocapFix, SensorReading
from lowlevel.config import AttitudeConfig, EstimatorConfig
from lowlevel.controller import reading_fault
from lowlevel.estimator import Estimator
from lowlevel.plan_tracker import PlanTracker
from sim.sensors import quantize, quantize_float, quantize_vector
from sim.twin import Twin


def _unit(rng: np.random.Generator, n: int = 4) -> np.ndarray:
    q = rng.normal(size=n)
    return q / np.linalg.norm(q)


def _array_command(
    law: AttitudeController,
    quat_d: np.ndarray,
    rate_d: np.ndarray,
    quat_a: np.ndarray,
    rate_a: np.ndarray,
    speeds: np.ndarray,
    u_ff: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, bool, bool]:
    """The attitude law as the arrays computed it before the float path (the reference)."""
    q_err = so3.quat_mul_wxyz(so3.quat_conj_wxyz(quat_d), quat_a)
    error = (-1.0 if q_err[0] < 0.0 else 1.0) * q_err[1:4]
    u_body = -law.kp * error - law.kd * (rate_a - rate_d)
    tau = body_torque_to_wheel_torques(u_body, law.axes_matrix)
    if u_ff is not None:
        tau = tau + u_ff
    peak = float(np.abs(tau).max())
    saturated = not peak <= law.torque_max
    if saturated:
        tau = tau * (law.torque_max / peak)
    over = (np.abs(speeds) >= law.speed_max) & (tau * speeds > 0.0)
    if over.any():
        tau = np.where(over, 0.0, tau)
    return tau, wheel_torques_to_body_torque(tau, law.axes_matrix), saturated, bool(over.any())


def test_the_attitude_law_in_floats_gives_the_array_formulas_bits(robot: Robot) -> None:
    law = AttitudeController(
        AttitudeConfig(), robot.wheels.axes_matrix, robot.limits.wheel_torque_max, robot.limits.wheel_speed_max
    )
    rng = np.random.default_rng(11)
    flags = set()
    for i in range(400):
        quat_d, quat_a = _unit(rng), _unit(rng)
        if i % 4 == 0:  # near the desired attitude, as tracking mostly is
            quat_a = so3.quat_normalize_wxyz(quat_d + rng.normal(0.0, 1e-3, 4))
        rate_d, rate_a = rng.normal(0.0, 3.0, 3), rng.normal(0.0, 3.0, 3)
        speeds = rng.choice([-1.2, -1.0, -0.3, 0.0, 0.3, 1.0, 1.2], 3) * law.speed_max
        u_ff = None if i % 3 == 0 else rng.normal(0.0, law.torque_max, 3)
        expected = _array_command(law, quat_d, rate_d, quat_a, rate_a, speeds, u_ff)
        got = law.command(quat_d, rate_d, quat_a, rate_a, speeds, u_ff)
        assert got.wheel_torques_nm.tobytes() == expected[0].tobytes()
        assert got.body_torque_nm.tobytes() == expected[1].tobytes()
        assert (got.saturated, got.speed_limited) == expected[2:]
        flags.add(expected[2:])
    assert flags == {(False, False), (True, False), (False, True), (True, True)}  # every limit path was taken


def test_a_nan_feedforward_still_comes_out_nan_and_saturated(robot: Robot) -> None:
    """NumPy's max propagates NaN (the float max alone would not): the command stays all-NaN, which the
    controller turns into its zero command."""
    law = AttitudeController(
        AttitudeConfig(), robot.wheels.axes_matrix, robot.limits.wheel_torque_max, robot.limits.wheel_speed_max
    )
    upright, zero = np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3)
    for u_ff in (np.array([np.nan, 0.0, 0.0]), np.array([0.0, 0.0, np.nan])):
        got = law.command(upright, zero, upright, zero, zero, u_ff)
        assert got.saturated and np.isnan(got.wheel_torques_nm).all()


def test_the_slerp_arc_gives_quat_slerp_wxyz_bits() -> None:
    rng = np.random.default_rng(4)
    for _ in range(200):
        q0, q1 = 2.0 * _unit(rng), _unit(rng)  # an unnormalized start too
        if rng.random() < 0.3:
            q1 = so3.quat_normalize_wxyz(q0 + rng.normal(0.0, 1e-4, 4))  # the small-angle series
        arc = quat_slerp_arc_wxyz(q0, q1)
        q0_unit = so3.quat_normalize_wxyz(q0)
        delta = so3.quat_log_wxyz(so3.quat_mul_wxyz(so3.quat_conj_wxyz(q0_unit), q1))
        for s in (0.0, 0.25, float(rng.random()), 1.0):
            expected = so3.quat_normalize_wxyz(so3.quat_mul_wxyz(q0_unit, so3.quat_exp_wxyz(s * delta)))
            assert quat_slerp_at_wxyz(arc, s).tobytes() == expected.tobytes()
            assert quat_slerp_wxyz(q0, q1, s).tobytes() == expected.tobytes()


class _Plan:
    """A plan of ``quats`` at knots 10 ms apart from ``t0`` s (the PlanLike fields)."""

    def __init__(self, t0: float, quats: np.ndarray, rates: np.ndarray) -> None:
        n = quats.shape[0] - 1
        self.t = t0
        self.times = [t0 + 0.01 * k for k in range(n + 1)]
        self.modes = ["flight"] * (n + 1)
        self.quats_wxyz = quats.tolist()
        self.angular_velocities_body = rates.tolist()
        self.inputs = np.zeros((n, 3)).tolist()
        self.deadline = t0 + 1.0
        self.flagged = False


def test_the_tracker_samples_each_plan_with_its_own_arcs() -> None:
    """Every sample is ``quat_slerp_wxyz`` of the held plan's knots: an interval sampled again reuses its
    arc, and a new plan (other knots, same interval index) never gets the old plan's; the interval is
    NumPy's ``searchsorted`` one and the rate the array interpolation's bits."""
    rng = np.random.default_rng(8)
    tracker = PlanTracker(max_age=1.0)
    for plan_number in range(3):
        quats = np.array([_unit(rng) for _ in range(6)])
        rates = rng.normal(0.0, 5.0, (6, 3))
        plan = _Plan(0.0, quats, rates)
        tracker.set_plan(plan, received_t=0.0)
        times = plan.times
        norms = quats / np.linalg.norm(quats, axis=1)[:, None]
        array_times = np.asarray(times)
        for tau in (-0.001, 0.0, 0.0101, 0.0133, 0.0177, 0.0133, 0.02, 0.031, 0.0499, 0.05):
            sample = tracker.sample(tau)
            assert sample is not None, (plan_number, tau)
            k = 0 if tau <= times[0] else min(int(array_times.searchsorted(tau, side="right")) - 1, 4)
            s = 0.0 if tau <= times[0] else min(1.0, max(0.0, (tau - array_times[k]) / (times[k + 1] - times[k])))
            assert sample.index == k, (plan_number, tau)
            expected = quat_slerp_wxyz(norms[k], norms[k + 1], s)
            assert sample.quat_wxyz.tobytes() == expected.tobytes(), (plan_number, tau)
            rate = (1.0 - s) * rates[k] + s * rates[k + 1]
            assert sample.angular_velocity_body.tobytes() == rate.tobytes(), (plan_number, tau)


@pytest.mark.parametrize("step", [2.0 * np.pi / 4096, 1e-3 / 8.0, 0.25])
def test_the_float_quantizer_gives_numpys_bits(step: float) -> None:
    rng = np.random.default_rng(2)
    halves = step * (np.arange(-6, 7) + 0.5)  # exactly halfway: to even, as np.rint
    values = np.concatenate(
        [halves, rng.normal(0.0, 50.0 * step, 300), [0.0, -0.0, -0.2 * step, 0.2 * step, 1e300, -1e300, 3.0e15 * step]]
    )
    for value in values.tolist():
        expected = quantize(value, step)
        got = quantize_float(value, step)
        assert np.float64(got).tobytes() == np.float64(expected).tobytes(), value
    assert quantize_vector(values, step).tobytes() == quantize(values, step).tobytes()
    for special in (np.inf, -np.inf, np.nan):  # NumPy's answer (no OverflowError / ValueError from round)
        assert np.float64(quantize_float(special, step)).tobytes() == np.float64(quantize(special, step)).tobytes()


class _ArrayPropagation(Estimator):
    """The estimator with its propagation as the arrays computed it before the float path."""

    def _propagate(self, dt: float) -> None:
        acc = np.array([0.0, 0.0, -self.gravity])
        if self._contact:
            leg_force = max(0.0, self.stiffness * self._excess)
            acc = acc + so3.quat_rotate_wxyz(self._q, np.array([0.0, 0.0, leg_force / self.mass]))
        self._p = self._p + self._v * dt + 0.5 * acc * dt * dt
        self._v = self._v + acc * dt
        if self._contact and self.config.stance_velocity_tau > 0.0:
            d = np.array([0.0, 0.0, self.foot_offset_z + self._deflection])
            v_leg = -so3.quat_rotate_wxyz(
                self._q, np.cross(self._omega, d) + np.array([0.0, 0.0, self._deflection_rate])
            )
            gain = dt / (self.config.stance_velocity_tau + dt)
            self._v = self._v + gain * (v_leg - self._v)


def test_the_estimators_float_propagation_gives_the_array_formulas_bits(robot: Robot) -> None:
    """Hops of synthetic readings (flight and stance, mocap every 8 ms): every estimate bit-equal."""
    fast = Estimator(robot, EstimatorConfig(), dt=0.001)
    reference = _ArrayPropagation(robot, EstimatorConfig(), dt=0.001)
    rng = np.random.default_rng(6)
    offset = np.asarray(robot.sensors.mocap_marker_offset)
    contacts = 0
    for k in range(1500):
        t = 0.001 * k
        quat = so3.quat_normalize_wxyz(np.array([1.0, *rng.normal(0.0, 0.05, 3)]))
        phase = (k % 300) / 300.0
        deflection = 0.04 * max(0.0, np.sin(2.0 * np.pi * phase)) + 1e-4 * rng.normal()
        mocap = None
        if k % 8 == 0:
            mocap = MocapFix(np.array([0.1, 0.0, 0.5]) + so3.quat_rotate_wxyz(quat, offset), t - 0.004, 0.004)
        reading = SensorReading(
            t_s=t,
            quat_wxyz=quat,
            angular_velocity_body=rng.normal(0.0, 1.0, 3),
            wheel_angles_rad=rng.normal(0.0, 1.0, 3),
            wheel_speeds_rad_s=rng.normal(0.0, 10.0, 3),
            foot_deflection_m=float(deflection),
            mocap=mocap,
        )
        force = 40.0 * phase
        got, expected = fast.update(reading, t, force), reference.update(reading, t, force)
        contacts += got.contact
        for name in ("position", "quat_wxyz", "velocity", "angular_velocity_body", "wheel_angles", "wheel_speeds"):
            assert getattr(got, name).tobytes() == getattr(expected, name).tobytes(), (k, name)
        assert (got.contact, got.foot_velocity, got.spring_stiffness) == (
            expected.contact,
            expected.foot_velocity,
            expected.spring_stiffness,
        )
    assert 0 < contacts < 1500 and got.position_valid  # both phases and the mocap fusion were exercised


def test_the_estimate_keeps_its_own_copy_of_the_readings_wheels(robot: Robot) -> None:
    estimator = Estimator(robot, EstimatorConfig(), dt=0.001)
    angles, speeds = np.array([0.1, 0.2, 0.3]), np.array([1.0, 2.0, 3.0])
    reading = SensorReading(0.0, np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), angles, speeds, 0.0)
    estimate = estimator.update(reading, 0.0, 0.0)
    angles[:] = 9.0  # the backend reuses its buffers
    speeds[:] = 9.0
    assert estimate.wheel_angles.tolist() == [0.1, 0.2, 0.3] and estimate.wheel_speeds.tolist() == [1.0, 2.0, 3.0]


@pytest.mark.parametrize(
    "quat",
    [
        [1.0, 0.0, 0.0, 0.0],  # a list
        np.array([[1.0], [0.0], [0.0], [0.0]]),  # 2-D: flattened as before
        np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32),
        np.array([9.0, 1.0, 9.0, 0.0, 9.0, 0.0, 9.0, 0.0])[1::2],  # a strided view (a MuJoCo qpos slice)
    ],
)
def test_the_reading_check_takes_any_vector_form(quat: object) -> None:
    base = SensorReading(0.0, np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), np.zeros(3), np.zeros(3), 0.0)
    assert reading_fault(replace(base, quat_wxyz=quat), 0.0) is None  # type: ignore[arg-type]
    assert reading_fault(replace(base, quat_wxyz=0.1 * np.asarray(quat)), 0.0) == (
        "quat_wxyz is not a rotation (|q| = 0.1)"
    )


def test_a_truth_sample_keeps_its_values_after_the_twin_steps_on(robot: Robot) -> None:
    """The twin's truth is copies (its wheel arrays by fancy indexing), never views of MuJoCo's state."""
    twin = Twin(robot)
    twin.reset(np.array([0.0, 0.0, 0.3]), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), np.array([0.0, 0.0, 2.0]))
    truth = twin.truth()
    frozen = {name: np.array(getattr(truth, name)) for name in ("position", "wheel_angles", "wheel_speeds")}
    for _ in range(50):
        twin.step(np.array([0.05, -0.05, 0.05]), 0.0)
    after = twin.truth()
    for name, value in frozen.items():
        assert getattr(truth, name).tobytes() == value.tobytes(), name
        assert getattr(after, name).tobytes() != value.tobytes(), name  # the twin did move
