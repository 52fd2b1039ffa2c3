"""The lowlevel logic: attitude hold, plan tracking, limits, faults, estimation, foot, and hopping in the twin.

The controller only ever sees the sensor readings; the twin's truth is used
here to judge it (that is what these tests are for).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import msgspec
import numpy as np
import pytest
from support import reading_at

from core import messages, so3
from core.errors import ConfigError
from core.params import Robot
from core.trajectory import FLIP_DURATION_S
from lowlevel.attitude import limit_wheel_speed, saturate_keep_direction, wheel_torques_to_body_torque
from lowlevel.backends.base import MocapFix
from lowlevel.config import EstimatorConfig, FootConfig, LowlevelConfig, load_lowlevel_config
from lowlevel.controller import LowlevelController
from lowlevel.errors import LowlevelError, PlanError
from lowlevel.estimator import Estimator
from lowlevel.foot import FootController, smoothstep
from lowlevel.loop import LowlevelLoop
from lowlevel.plan_tracker import PlanTracker
from lowlevel.supervisor import ARMED, RUNNING, SAFE, SupervisorConfig
from sim.sensors import SensorConfig
from sim.twin import Twin
from sim.twin_backend import TwinBackend, twin_reading


@pytest.fixture(scope="module")
def config() -> LowlevelConfig:
    return load_lowlevel_config()


def make_plan(
    t0: float,
    *,
    n: int = 4,
    dt: float = 0.01,
    quats: list[np.ndarray] | None = None,
    rates: list[np.ndarray] | None = None,
    inputs: list[np.ndarray] | None = None,
    deadline: float | None = None,
    flagged: bool = False,
) -> messages.Plan:
    """A wire ``Plan`` starting at robot time ``t0`` with ``n`` intervals of ``dt`` s."""
    quats = quats if quats is not None else [np.array([1.0, 0.0, 0.0, 0.0])] * (n + 1)
    rates = rates if rates is not None else [np.zeros(3)] * (n + 1)
    inputs = inputs if inputs is not None else [np.zeros(3)] * n
    flight: messages.Mode = "flight"
    modes = (flight,) * (n + 1)
    return messages.Plan(
        t=t0,
        times=tuple(t0 + k * dt for k in range(n + 1)),
        modes=modes,
        positions=((0.0, 0.0, 0.5),) * (n + 1),
        quats_wxyz=tuple(messages.as_quat_wxyz(q) for q in quats),
        velocities=((0.0, 0.0, 0.0),) * (n + 1),
        angular_velocities_body=tuple(messages.as_vec3(w) for w in rates),
        inputs=tuple(messages.as_vec3(u) for u in inputs),
        status="solved",
        flagged=flagged,
        deadline=deadline if deadline is not None else t0 + 0.03,
    )


# --------------------------------------------------------------------------- config


def test_config_file_loads_with_the_documented_defaults(config: LowlevelConfig) -> None:
    assert config.rate_hz == 1000.0 and config.state_rate_hz == 200.0
    assert config.plan_deadline == 0.03 and config.safe_timeout == 1.0
    assert (config.attitude.kp_roll_pitch, config.attitude.kd_roll_pitch) == (120.0, 4.0)
    assert (config.attitude.kp_yaw, config.attitude.kd_yaw) == (15.0, 1.0)
    assert config.foot.target_compression == 0.03
    assert load_lowlevel_config(overrides=["lowlevel.rate_hz=500"]).rate_hz == 500.0


@pytest.mark.parametrize(
    "override",
    ["lowlevel.rate_hz=-1", "lowlevel.estimator.contact_off=0.01", "lowlevel.foot.bogus=1", "lowlevel.kp=3"],
)
def test_invalid_config_is_rejected(override: str) -> None:
    with pytest.raises(ConfigError):
        load_lowlevel_config(overrides=[override])


# --------------------------------------------------------------------------- limits


def test_saturation_keeps_the_direction(robot: Robot) -> None:
    tau, saturated = saturate_keep_direction(np.array([30.0, -15.0, 7.5]), 15.0)
    assert saturated
    np.testing.assert_allclose(tau, [15.0, -7.5, 3.75])
    axes = robot.wheels.axes_matrix
    u_before = wheel_torques_to_body_torque(np.array([30.0, -15.0, 7.5]), axes)
    u_after = wheel_torques_to_body_torque(tau, axes)
    cosine = float(u_before @ u_after) / (np.linalg.norm(u_before) * np.linalg.norm(u_after))
    assert cosine == pytest.approx(1.0, abs=1e-12)
    same, saturated = saturate_keep_direction(np.array([1.0, -2.0, 3.0]), 15.0)
    assert not saturated
    np.testing.assert_allclose(same, [1.0, -2.0, 3.0])


def test_wheel_speed_limit_only_blocks_speeding_up() -> None:
    tau, limited = limit_wheel_speed(np.array([1.0, 1.0, -1.0]), np.array([600.0, -650.0, -700.0]), 600.0)
    assert limited
    np.testing.assert_allclose(tau, [0.0, 1.0, 0.0])


# --------------------------------------------------------------------------- plan tracker


def test_plan_interpolation_slerps_quaternions_and_holds_inputs() -> None:
    q1 = so3.quat_exp_wxyz(np.array([0.0, 0.0, 0.4]))
    plan = make_plan(
        1.0,
        n=2,
        quats=[np.array([1.0, 0.0, 0.0, 0.0]), q1, q1],
        rates=[np.zeros(3), np.array([2.0, 0.0, 0.0]), np.zeros(3)],
        inputs=[np.array([0.1, 0.2, 0.3]), np.array([-1.0, 0.0, 1.0])],
        deadline=1.02,
    )
    tracker = PlanTracker(max_age=0.03)
    tracker.set_plan(plan)
    mid = tracker.sample(1.005)
    assert mid is not None and mid.index == 0
    np.testing.assert_allclose(mid.quat_wxyz, so3.quat_exp_wxyz(np.array([0.0, 0.0, 0.2])), atol=1e-12)
    np.testing.assert_allclose(mid.angular_velocity_body, [1.0, 0.0, 0.0], atol=1e-12)
    assert mid.age == pytest.approx(0.005)
    for tau in (1.0, 1.003, 1.0099):  # zero-order hold over the first interval
        s = tracker.sample(tau)
        assert s is not None
        np.testing.assert_allclose(s.wheel_torques_nm, [0.1, 0.2, 0.3])
    second = tracker.sample(1.01)
    assert second is not None and second.index == 1
    np.testing.assert_allclose(second.wheel_torques_nm, [-1.0, 0.0, 1.0])
    np.testing.assert_allclose(second.quat_wxyz, q1, atol=1e-12)


def test_stale_and_flagged_plans_are_not_tracked() -> None:
    tracker = PlanTracker(max_age=0.03)
    assert tracker.sample(0.0) is None
    tracker.set_plan(make_plan(0.0, n=20, deadline=0.03))
    assert tracker.sample(0.02) is not None
    assert tracker.sample(0.031) is None  # past the plan's deadline
    tracker.set_plan(make_plan(0.0, n=20, deadline=10.0))
    assert tracker.sample(0.031) is None  # older than max_age
    tracker.set_plan(make_plan(0.0, n=2, deadline=10.0))
    tracker.max_age = 10.0
    assert tracker.sample(0.025) is None  # past the last knot
    tracker.set_plan(make_plan(0.0, flagged=True))
    assert tracker.sample(0.001) is None and tracker.is_stale(0.001)


def test_malformed_plan_is_rejected_and_the_old_one_kept() -> None:
    @dataclass
    class BadPlan:
        t: float = 0.0
        times: tuple[float, ...] = (0.0, 0.01, 0.005)
        modes: tuple[str, ...] = ("flight",) * 3
        quats_wxyz: tuple[tuple[float, ...], ...] = ((1.0, 0.0, 0.0, 0.0),) * 3
        angular_velocities_body: tuple[tuple[float, ...], ...] = ((0.0, 0.0, 0.0),) * 3
        inputs: tuple[tuple[float, ...], ...] = ((0.0, 0.0, 0.0),) * 2
        deadline: float = 0.03
        flagged: bool = False

    tracker = PlanTracker(max_age=0.03)
    tracker.set_plan(make_plan(0.0))
    with pytest.raises(PlanError) as info:
        tracker.set_plan(BadPlan())
    assert isinstance(info.value, LowlevelError)
    assert tracker.sample(0.01) is not None and tracker.plans_rejected == 1


# --------------------------------------------------------------------------- controller


def test_controller_without_plan_holds_upright_at_the_latched_heading(robot: Robot, config: LowlevelConfig) -> None:
    twin = Twin(robot, gravity=False)
    controller = LowlevelController(robot, config)
    yaw = 0.5
    reading = twin.reset(position=(0.0, 0.0, 1.0), quat_wxyz=so3.quat_from_rpy_wxyz(0.2, -0.15, yaw))
    modes = set()
    for _ in range(2000):
        command = controller.step(twin_reading(reading), twin.t)
        modes.add(command.info.mode)
        reading = twin.step(command.wheel_torques_nm, command.foot_force_n)
    quat = twin.truth().quat_wxyz
    assert modes == {"hold"}
    assert so3.tilt_angle_wxyz(quat) < 0.01
    assert so3.quat_to_rpy_wxyz(quat)[2] == pytest.approx(yaw, abs=0.02)


def test_controller_tracks_a_fresh_plan_and_ignores_a_stale_one(robot: Robot, config: LowlevelConfig) -> None:
    controller = LowlevelController(robot, config)
    u_ff = np.array([0.3, -0.2, 0.1])
    controller.set_plan(make_plan(0.0, n=10, inputs=[u_ff] * 10, deadline=0.03))
    fresh = controller.step(reading_at(0.005), 0.005)
    assert fresh.info.mode == "plan" and fresh.info.plan_age == pytest.approx(0.005)
    np.testing.assert_allclose(fresh.wheel_torques_nm, u_ff, atol=1e-12)  # upright at rest: PD term is 0
    stale = controller.step(reading_at(0.05), 0.05)
    assert stale.info.mode == "hold"
    np.testing.assert_allclose(stale.wheel_torques_nm, 0.0, atol=1e-12)  # no feed-forward


def test_plan_attitude_error_produces_the_restoring_torque(robot: Robot, config: LowlevelConfig) -> None:
    controller = LowlevelController(robot, config)
    target = so3.quat_exp_wxyz(np.array([0.1, 0.0, 0.0]))
    controller.set_plan(make_plan(0.0, quats=[target] * 5, deadline=0.03))
    command = controller.step(reading_at(0.001), 0.001)
    u_body = wheel_torques_to_body_torque(command.wheel_torques_nm, robot.wheels.axes_matrix)
    # q_d* ⊗ q_a = exp(−0.1 e_x): u = −Kp Im(...) = +120 sin(0.05) about +x
    np.testing.assert_allclose(u_body, [120.0 * math.sin(0.05), 0.0, 0.0], atol=1e-9)


@pytest.mark.parametrize(
    "bad",
    [
        {"angular_velocity_body": np.array([np.nan, 0.0, 0.0])},
        {"quat_wxyz": np.zeros(4)},
        {"quat_wxyz": np.array([1.0, 0.0, np.inf, 0.0])},
        {"wheel_speeds_rad_s": np.array([0.0, np.nan, 0.0])},
        {"foot_deflection_m": float("nan")},
        {"wheel_angles_rad": np.zeros(2)},
        {"angular_velocity_body": None},
    ],
)
def test_bad_readings_give_zero_command_and_a_fault(robot: Robot, config: LowlevelConfig, bad: dict) -> None:
    controller = LowlevelController(robot, config)
    controller.step(reading_at(0.0, quat_wxyz=so3.quat_from_rpy_wxyz(0.3, 0.0, 0.0)), 0.0)
    command = controller.step(reading_at(0.001, **bad), 0.001)
    assert command.info.mode == "fault" and command.info.fault
    np.testing.assert_array_equal(command.wheel_torques_nm, 0.0)
    assert command.foot_force_n == 0.0 and controller.faults == 1
    recovered = controller.step(reading_at(0.002, quat_wxyz=so3.quat_from_rpy_wxyz(0.3, 0.0, 0.0)), 0.002)
    assert recovered.info.mode == "hold" and np.any(recovered.wheel_torques_nm != 0.0)


def test_non_finite_time_is_a_fault(robot: Robot, config: LowlevelConfig) -> None:
    command = LowlevelController(robot, config).step(reading_at(0.0), float("nan"))
    assert command.info.mode == "fault"


def test_loop_statistics_count_overruns(robot: Robot, config: LowlevelConfig) -> None:
    controller = LowlevelController(robot, config)
    times = [0.001 * k for k in range(100)]
    times += [times[-1] + 0.05]  # a 50 ms stall
    times += [times[-1] + 0.001 * k for k in range(1, 50)]
    for t in times:
        controller.step(reading_at(t), t)
    stats = controller.loop_stats()
    assert stats.cycles == len(times) and stats.overruns == 1
    assert stats.period_ms_p50 == pytest.approx(1.0, abs=1e-6)
    assert stats.period_ms_max == pytest.approx(50.0, abs=1e-6)


# --------------------------------------------------------------------------- estimator and foot


def test_contact_detection_has_hysteresis(robot: Robot) -> None:
    estimator = Estimator(robot, EstimatorConfig(contact_on=0.003, contact_off=0.001), dt=0.001)
    t = 0.0
    flags = []
    for deflection in (0.0, 0.002, 0.004, 0.002, 0.0015, 0.0005, 0.002):
        for _ in range(30):  # let the filtered ℓ̇ settle
            t += 0.001
            estimate = estimator.update(reading_at(t, foot_deflection_m=deflection), t, 0.0)
        flags.append(estimate.contact)
    assert flags == [False, False, True, True, True, False, False]


def test_no_new_contact_right_after_liftoff(robot: Robot) -> None:
    """A rebound within ``contact_min_flight`` of lift-off is not a touchdown; a later one is."""
    estimator = Estimator(robot, EstimatorConfig(contact_min_flight=0.03), dt=0.001)
    t = 0.0
    for deflection, steps in ((0.01, 20), (0.0, 5)):
        for _ in range(steps):
            t += 0.001
            estimate = estimator.update(reading_at(t, foot_deflection_m=deflection), t, 0.0)
    assert not estimate.contact
    rebound = []
    for _ in range(40):
        t += 0.001
        rebound.append(estimator.update(reading_at(t, foot_deflection_m=0.005), t, 0.0).contact)
    first = rebound.index(True)
    assert 20 <= first <= 30  # suppressed until 30 ms after the lift-off (which was ≈ 5 ms before the rebound)


def test_cable_preload_is_not_mistaken_for_contact(robot: Robot) -> None:
    """30 mm held by the cable (f = k ℓ) is flight; the same 30 mm with a slack cable is stance."""
    k = robot.limits.spring_stiffness
    estimator = Estimator(robot, EstimatorConfig(), dt=0.001)
    for i in range(50):
        held = estimator.update(reading_at(0.001 * i, foot_deflection_m=0.03), 0.001 * i, k * 0.03)
    assert not held.contact
    slack = estimator.update(reading_at(0.05, foot_deflection_m=0.03), 0.05, 0.0)
    assert slack.contact


def _held_preload(
    robot: Robot, *, stiffness_scale: float, torso_z: float, steps: int = 200, mocap: bool = True
) -> tuple[Estimator, list[bool]]:
    """An upright robot at ``torso_z`` (m) whose cable pulls in the model's 30 mm pre-load force
    ``k ℓ*`` (the foot controller's 80 ms smooth ramp from a slack cable) on a spring
    ``stiffness_scale`` × k, the foot following quasi-statically (ℓ = f / k_true). Mocap at 1 kHz."""
    k = robot.limits.spring_stiffness
    marker = np.array([0.0, 0.0, torso_z]) + np.asarray(robot.sensors.mocap_marker_offset)
    estimator = Estimator(robot, EstimatorConfig(), dt=0.001)
    flags = []
    for i in range(steps):
        t = 0.001 * i
        force = k * 0.03 * smoothstep(i / 80.0)[0]
        reading = reading_at(
            t, foot_deflection_m=force / (stiffness_scale * k), mocap=MocapFix(marker, t, 0.0) if mocap else None
        )
        flags.append(estimator.update(reading, t, force).contact)
    return estimator, flags


def test_a_softer_spring_than_the_model_is_learned_in_flight_not_taken_for_contact(robot: Robot) -> None:
    """k −10 %: the model's 30 mm pre-load force holds 33.3 mm, ε = 3.3 mm > ``contact_on`` with the
    model's k (the detector fired ≈ 5× per hop in ``model_error.toml``). Learned in flight while the
    cable pulls the pre-load in, k̂ → 0.9 k before ε gets there; contact is never declared; a slack
    cable at that deflection is stance."""
    k = robot.limits.spring_stiffness
    estimator, flags = _held_preload(robot, stiffness_scale=0.9, torso_z=0.5)
    assert not any(flags)
    assert estimator.estimate.spring_stiffness == pytest.approx(0.9 * k, rel=0.01)
    assert estimator.stiffness_samples > 100
    assert abs(estimator.estimate.excess_deflection) < 0.0005
    t = 0.2
    slack = estimator.update(reading_at(t, foot_deflection_m=0.0333), t, 0.0)
    assert slack.contact
    # the same force on a spring 10 % stiffer than the model: learned too (ε would read −3 mm)
    stiffer, flags = _held_preload(robot, stiffness_scale=1.1, torso_z=0.5)
    assert not any(flags) and stiffer.estimate.spring_stiffness == pytest.approx(1.1 * k, rel=0.01)


def test_leg_stiffness_is_not_learned_on_the_ground_or_without_mocap(robot: Robot) -> None:
    """The foot on the floor by mocap (a contact the detector must see, not learn away), or no mocap:
    k̂ stays the model's k, so the excess deflection of a softer spring is reported as contact."""
    k = robot.limits.spring_stiffness
    on_ground = -(robot.foot.rest_offset_z + 0.0333 - robot.foot.contact_radius)  # foot contact point at z = 0
    for estimator, flags in (
        _held_preload(robot, stiffness_scale=0.9, torso_z=on_ground),
        _held_preload(robot, stiffness_scale=0.9, torso_z=0.5, mocap=False),
    ):
        assert estimator.stiffness_samples == 0 and estimator.estimate.spring_stiffness == k
        assert flags[-1]


def test_foot_controller_preloads_in_flight_and_releases_in_stance(robot: Robot) -> None:
    cfg = FootConfig()
    foot = FootController(robot, cfg)
    k = robot.limits.spring_stiffness
    first = foot.update(0.0, False, 0.0, 0.0)
    assert first.phase == "flight" and 0.0 <= first.force_n < 5.0
    held = foot.update(cfg.compress_time + 0.05, False, cfg.target_compression, 0.0)
    assert held.force_n == pytest.approx(k * cfg.target_compression)
    released = foot.update(cfg.compress_time + 0.06, True, 0.035, -0.1)
    assert released.phase == "stance" and released.force_n == 0.0
    # pull-only and bounded: a large error never asks for a push or more than the motor can give
    greedy = FootController(robot, replace_foot(cfg, kp=1e6, target_compression=0.08))
    greedy.update(0.0, False, 0.0, 0.0)
    assert greedy.update(1.0, False, 0.0, 0.0).force_n == pytest.approx(robot.foot.cable_force_max)
    assert greedy.update(1.001, False, 0.09, 0.0).force_n == 0.0


def test_foot_boost_preloads_harder_and_holds_the_cable_until_the_height_is_paid(robot: Robot) -> None:
    """The hop before a flip: the prepare flight pre-loads ℓ_b, the boost stance keeps the cable's
    touchdown force while the landing compresses the spring, until its work is m g h."""
    cfg = FootConfig()
    k, f_max = robot.limits.spring_stiffness, robot.foot.cable_force_max
    foot = FootController(robot, cfg)
    assert cfg.target_compression < foot.boost_compression and k * foot.boost_compression < f_max
    foot.update(0.0, False, 0.0, 0.0, boost="prepare", boost_height_m=0.3)
    ell_b = foot.boost_compression
    held = foot.update(cfg.compress_time + 0.05, False, ell_b, 0.0, boost="prepare", boost_height_m=0.3)
    assert held.force_n == pytest.approx(k * ell_b)
    # the boost stance: landing at 2 m/s of compression rate
    f0 = held.force_n
    release_at = ell_b + robot.total_mass * robot.gravity * 0.3 / f0
    t, ell, forces = 0.2, ell_b, []
    while ell < release_at + 0.005:
        forces.append((ell, foot.update(t, True, ell, 2.0, boost="boost", boost_height_m=0.3).force_n))
        t, ell = t + 0.001, ell + 0.002
    assert all(f == pytest.approx(f0) for e, f in forces if e < release_at - 1e-9)
    assert all(f == 0.0 for e, f in forces if e >= release_at + 0.002)
    assert foot.update(t, True, ell, 2.0, boost="boost", boost_height_m=0.3).force_n == 0.0  # gone for the stance
    # a landing that stops compressing before the work is done lets go at once, and so does h = 0
    early = FootController(robot, cfg)
    early.update(0.0, False, ell_b, 0.0, boost="prepare", boost_height_m=0.3)
    early.update(0.2, False, ell_b, 0.0, boost="prepare", boost_height_m=0.3)
    assert early.update(0.3, True, ell_b + 0.001, 0.5, boost="boost", boost_height_m=0.3).force_n > 0.0
    assert early.update(0.301, True, ell_b + 0.001, -0.01, boost="boost", boost_height_m=0.3).force_n == 0.0
    plain = FootController(robot, cfg)
    plain.update(0.0, False, 0.03, 0.0)
    plain.update(0.2, False, 0.03, 0.0)
    assert plain.update(0.3, True, 0.031, 1.0, boost="boost", boost_height_m=0.0).force_n == 0.0


def test_controller_reference_is_upright_unless_the_plan_turns(robot: Robot, config: LowlevelConfig) -> None:
    """The tilt limit's reference: upright, and during the held plan's turn (``flip_phase`` "turn", until
    ``flip_t_start`` + the turn's duration) the one flip profile about the plan's axis from its ``flip_t_start``
    — not the plan's own attitude (which starts from the estimate); the controller keeps no flip timer."""
    controller = LowlevelController(robot, config)
    np.testing.assert_array_equal(controller.reference_quat_wxyz(5.0), [1.0, 0.0, 0.0, 0.0])
    t_start = 1.0
    times = [t_start + 0.01 * k for k in range(11)]
    level = [np.array([1.0, 0.0, 0.0, 0.0]) for _ in range(11)]  # a plan that does not turn at all
    plan = make_plan(t_start, n=10, quats=level, deadline=10.0)
    flip = {"flip_axis": "pitch", "flip_armed_at": 0.5, "flip_boost_height_m": 0.3, "flip_t_start": t_start}
    controller.set_plan(msgspec.structs.replace(plan, flip_phase="prepare", flip_trigger="boost_at_touchdown", **flip))
    np.testing.assert_array_equal(controller.reference_quat_wxyz(times[5]), [1.0, 0.0, 0.0, 0.0])  # not turning
    controller.set_plan(msgspec.structs.replace(plan, flip_phase="turn", **flip))
    mid = t_start + 0.5 * FLIP_DURATION_S  # the minimum-jerk profile is half way: pitched 180°
    np.testing.assert_allclose(controller.reference_quat_wxyz(mid), [0.0, 0.0, 1.0, 0.0], atol=1e-12)
    quarter = t_start + 0.25 * FLIP_DURATION_S  # θ = 2π (10 s³ − 15 s⁴ + 6 s⁵) at s = 1/4
    theta = 2.0 * math.pi * (10 * 0.25**3 - 15 * 0.25**4 + 6 * 0.25**5)
    np.testing.assert_allclose(controller.reference_quat_wxyz(quarter), so3.quat_from_rpy_wxyz(0, theta, 0))
    roll = msgspec.structs.replace(plan, flip_phase="turn", **{**flip, "flip_axis": "roll"})
    controller.set_plan(roll)
    np.testing.assert_allclose(controller.reference_quat_wxyz(mid), [0.0, 1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(controller.reference_quat_wxyz(t_start + FLIP_DURATION_S), [1.0, 0.0, 0.0, 0.0])
    controller.reset()  # the plan and its order forgotten
    np.testing.assert_array_equal(controller.reference_quat_wxyz(mid), [1.0, 0.0, 0.0, 0.0])
    controller.set_plan(plan)  # a plan without a flip
    np.testing.assert_array_equal(controller.reference_quat_wxyz(mid), [1.0, 0.0, 0.0, 0.0])


def replace_foot(cfg: FootConfig, **changes: float) -> FootConfig:
    return msgspec.structs.replace(cfg, **changes)


def test_mocap_latency_is_compensated(robot: Robot, config: LowlevelConfig) -> None:
    """Hopping with 20 ms mocap latency: the estimate tracks the present position, not the delayed one."""
    latency = 0.02
    twin = Twin(robot, sensors=SensorConfig(mocap_latency=latency))
    controller = LowlevelController(robot, config)
    reading = twin.reset(position=(0.0, 0.0, 0.5))
    errors, delayed_errors = [], []
    last_sample: np.ndarray | None = None
    for i in range(3000):
        command = controller.step(twin_reading(reading), twin.t)
        reading = twin.step(command.wheel_torques_nm, command.foot_force_n)
        if reading.mocap_position is not None:
            last_sample = reading.mocap_position - np.asarray(robot.sensors.mocap_marker_offset)
        if i >= 1000 and last_sample is not None:
            truth = twin.truth().position
            errors.append(np.linalg.norm(controller.estimate.position - truth))
            delayed_errors.append(np.linalg.norm(last_sample - truth))
    compensated = float(np.median(errors))
    uncompensated = float(np.median(delayed_errors))
    assert controller.estimate.position_valid
    assert compensated < 0.003  # measured ≈ 1 mm
    assert compensated < 0.2 * uncompensated  # measured ≈ 25 mm raw
    assert float(np.max(errors)) < 0.02


# --------------------------------------------------------------------------- closed loop: hopping without MPC


@dataclass(frozen=True)
class HopRun:
    fell: bool
    hops: int
    apex_mean: float
    apex_std: float
    max_tilt_deg: float
    min_height: float
    xy_drift: float
    max_wheel_speed: float


def hop(robot: Robot, config: LowlevelConfig, duration_s: float = 10.0) -> HopRun:
    """Attitude hold + foot regulation from a 0.5 m drop, a perturbed start and noisy sensors."""
    sensors = SensorConfig(imu_gyro_noise=0.005, imu_quat_noise=0.001, mocap_noise=0.0005, mocap_latency=0.01)
    twin = Twin(robot, seed=1, sensors=sensors)
    controller = LowlevelController(robot, config)
    reading = twin.reset(
        position=(0.0, 0.0, 0.5),
        quat_wxyz=so3.quat_from_rpy_wxyz(0.05, -0.04, 0.3),
        angular_velocity_body=(0.3, -0.2, 0.1),
    )
    heights, contacts, tilts, speeds = [], [], [], []
    fell = False
    for _ in range(round(duration_s / twin.dt)):
        command = controller.step(twin_reading(reading), twin.t)
        reading = twin.step(command.wheel_torques_nm, command.foot_force_n)
        truth = twin.truth()
        heights.append(truth.position[2])
        contacts.append(truth.contact)
        tilts.append(so3.tilt_angle_wxyz(truth.quat_wxyz))
        speeds.append(float(np.max(np.abs(truth.wheel_speeds))))
        if tilts[-1] > math.radians(60.0) or truth.position[2] < 0.15:
            fell = True
            break
    z = np.array(heights)
    c = np.array(contacts)
    touchdowns = np.flatnonzero(~c[:-1] & c[1:]) + 1
    liftoffs = np.flatnonzero(c[:-1] & ~c[1:]) + 1
    apexes = []
    for lo in liftoffs:
        later = touchdowns[touchdowns > lo]
        if later.size:
            apexes.append(z[lo : later[0]].max())
    apex = np.array(apexes[1:])  # the first flight after the drop is a transient
    return HopRun(
        fell=fell,
        hops=len(touchdowns),
        apex_mean=float(apex.mean()),
        apex_std=float(apex.std()),
        max_tilt_deg=math.degrees(max(tilts)),
        min_height=float(z.min()),
        xy_drift=float(np.linalg.norm(twin.truth().position[:2])),
        max_wheel_speed=max(speeds),
    )


@pytest.mark.slow
@pytest.mark.parametrize("profile", ["sim", "hardware"])
def test_lowlevel_alone_hops_for_ten_seconds(profile: str, robot: Robot, robot_hw: Robot) -> None:
    r = robot if profile == "sim" else robot_hw
    run = hop(r, load_lowlevel_config())
    print(f"\n{profile}: {run}")
    assert not run.fell
    assert run.hops >= 10
    assert run.min_height > 0.15 and run.max_tilt_deg < 60.0
    assert run.apex_mean > 0.42  # clearly airborne: the foot leaves the floor above 0.38 m
    assert run.apex_std < 0.02  # roughly steady


def _run_until(loop: LowlevelLoop, t_end: float) -> list[str]:
    """Cycle to robot time ``t_end`` s, handing over a fresh plan every cycle; the states seen."""
    states = []
    while loop.t < t_end:
        loop.submit_plan(make_plan(loop.t, n=10, dt=0.01, deadline=loop.t + 0.03))
        states.append(loop.cycle().state)
    return states


def test_an_invalid_position_is_never_tracked(robot: Robot, config: LowlevelConfig) -> None:
    """The estimator's ``position_valid`` is acted on (the supervisor's documented reaction): over
    the twin with one mocap sample a second (at t = 1, 2 s; each valid for ``mocap_timeout``) and a
    fresh plan every cycle, the armed loop does not start tracking before the first sample, tracks
    after it, goes SAFE (attitude hold) once ``mocap_timeout`` passed without one and does not
    resume (auto-resume on) until the next sample."""
    timeout = config.estimator.mocap_timeout
    backend = TwinBackend(robot, sensors=SensorConfig(mocap_rate_hz=1.0), realtime=False)
    supervisor = SupervisorConfig(safe_timeout=60.0, auto_resume=True)
    loop = LowlevelLoop(robot, config, backend, supervisor_config=supervisor, autostart=True)
    loop.start()
    try:
        assert set(_run_until(loop, 1.0 - timeout)) == {ARMED}  # no position yet: the plans wait
        _run_until(loop, 1.0 + 0.5 * timeout)
        assert loop.supervisor.state == RUNNING and loop.controller.estimate.position_valid
        states = _run_until(loop, 2.0 - 0.1 * timeout)
        assert loop.supervisor.state == SAFE and not loop.controller.estimate.position_valid
        assert loop.supervisor.reason.startswith("position invalid: no mocap sample for")
        assert RUNNING not in states[states.index(SAFE) :]  # fresh plans, but no resume without a position
        assert loop.last is not None and loop.last.command.info.mode == "hold"
        _run_until(loop, 2.0 + 0.5 * timeout)
        assert loop.supervisor.state == RUNNING, loop.supervisor.reason  # the sample at 2 s: resumed
        assert loop.supervisor.faults == ()
    finally:
        backend.close()


@pytest.mark.parametrize(
    ("key", "value"),
    [("plan_deadline", 0.25), ("safe_timeout", 11.0), ("estimator.mocap_timeout", 0.6)],
)
def test_a_safety_timeout_beyond_its_bound_is_rejected_naming_the_key(key: str, value: float) -> None:
    """The supervisor's and the estimator's timeouts have upper bounds; the error names the key."""
    with pytest.raises(ConfigError, match=rf"\$\.lowlevel\.{re.escape(key)}`"):
        load_lowlevel_config(overrides=[f"lowlevel.{key}={value}"])
