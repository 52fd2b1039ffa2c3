"""The hybrid mode schedule (service.schedule): ballistic touchdown, spring-phase lift-off, node layout."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from core import so3
from core.params import load_robot
from service import dynamics
from service.config import ScheduleConfig
from service.model import RobotModel
from service.schedule import (
    GROUND,
    LIFTOFF,
    TOUCHDOWN,
    build_schedule,
    foot_height,
    foot_height_rate,
    stance_mass,
    time_to_liftoff,
    time_to_touchdown,
)

ROBOT = load_robot("sim")
CFG = ScheduleConfig()
G = ROBOT.gravity


@dataclass(frozen=True)
class State:
    t: float = 1.0
    position: tuple[float, float, float] = (0.0, 0.0, 0.6)
    quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    angular_velocity_body: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wheel_angles: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wheel_speeds: tuple[float, float, float] = (0.0, 0.0, 0.0)
    foot_deflection: float = 0.0
    foot_velocity: float = 0.0
    contact: bool = False


def test_drop_predicts_the_analytic_free_fall_and_aligns_a_node() -> None:
    s = State(position=(0.0, 0.0, 0.5))
    h = foot_height(ROBOT, s.position, s.quat_wxyz, 0.0)
    assert h == pytest.approx(0.5 + ROBOT.foot.rest_offset_z - ROBOT.foot.contact_radius, abs=1e-12)
    sched = build_schedule(s, ROBOT, CFG, 20)
    expected = s.t + math.sqrt(2.0 * h / G)  # ½ g t² = h (the reference code's t = h/g·… omitted the ½)
    assert sched.t_touchdown == pytest.approx(expected, abs=1e-12)
    k = sched.impacts.index(TOUCHDOWN)
    assert sched.times[k + 1] == pytest.approx(expected, abs=1e-12)  # a node boundary on the impact
    assert all(m == "flight" for m in sched.modes[: k + 1]) and all(m == GROUND for m in sched.modes[k + 1 :])
    assert np.all(sched.dts[:k] == CFG.dt_flight) and sched.dts[k] <= CFG.dt_flight
    assert np.allclose(sched.dts[k + 1 :], CFG.dt_ground)
    np.testing.assert_allclose(np.diff(sched.times), sched.dts)


def test_touchdown_matches_the_hybrid_model_simulation() -> None:
    """Same event time as the model layer's own hybrid simulation (foot held, no inputs), to one step."""
    rm = RobotModel(ROBOT)
    ell = 0.03
    s = State(position=(0.0, 0.0, 0.55), velocity=(0.0, 0.0, 0.8), foot_deflection=ell)
    sched = build_schedule(s, ROBOT, CFG, 20)
    q = rm.q_from(np.array(s.position), np.array(s.quat_wxyz), np.zeros(3), ell)
    v = rm.v_from(np.array(s.velocity), np.zeros(3), np.zeros(3), 0.0)
    dt = 2e-4
    sim = dynamics.simulate(rm, "flight", q, v, np.zeros(3), rm.spring_stiffness * ell, 0.6, dt)
    t_sim = next(t for t, kind in sim.events if kind == TOUCHDOWN)
    assert sched.t_touchdown is not None
    assert abs((sched.t_touchdown - s.t) - t_sim) <= 2 * dt


def test_tilted_height_uses_the_actual_geometry_and_solves_the_ballistic_equation() -> None:
    rm = RobotModel(ROBOT)
    quat = so3.quat_from_rpy_wxyz(0.3, -0.2, 0.5)
    s = State(
        position=(0.1, -0.2, 0.5),
        quat_wxyz=(float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3])),
        velocity=(0.3, 0.1, 1.2),
        angular_velocity_body=(1.0, -2.0, 0.5),
        foot_deflection=0.02,
        foot_velocity=-0.1,
    )
    q = rm.q_from(np.array(s.position), quat, np.zeros(3), s.foot_deflection)
    h = foot_height(ROBOT, s.position, quat, s.foot_deflection)
    assert h == pytest.approx(rm.foot_contact_position(q)[2], abs=1e-12)
    # ḣ against a finite difference of the rigid-body motion
    eps = 1e-6
    quat2 = so3.quat_integrate_wxyz(quat, np.array(s.angular_velocity_body), eps)
    pos2 = np.array(s.position) + eps * np.array(s.velocity)
    h2 = foot_height(ROBOT, pos2, quat2, s.foot_deflection + eps * s.foot_velocity)
    hdot = foot_height_rate(ROBOT, quat, s.velocity, s.angular_velocity_body, s.foot_deflection, s.foot_velocity)
    assert hdot == pytest.approx((h2 - h) / eps, abs=1e-5)
    t = time_to_touchdown(h, hdot, G)
    assert h + hdot * t - 0.5 * G * t * t == pytest.approx(0.0, abs=1e-12)
    assert t > 0.0
    sched = build_schedule(s, ROBOT, CFG, 40)
    assert sched.t_touchdown == pytest.approx(s.t + t)


def test_stance_gives_ground_nodes() -> None:
    s = State(position=(0.0, 0.0, 0.35), foot_deflection=0.02, foot_velocity=0.5, contact=True)
    sched = build_schedule(s, ROBOT, CFG, 20)
    assert sched.modes == (GROUND,) * 21
    assert sched.impacts == (None,) * 20
    np.testing.assert_allclose(sched.dts, CFG.dt_ground)
    assert sched.t_liftoff is not None and sched.t_liftoff > sched.times[-1]


def test_near_liftoff_gives_ground_then_flight() -> None:
    s = State(position=(0.0, 0.0, 0.36), foot_deflection=0.002, foot_velocity=-1.5, contact=True)
    sched = build_schedule(s, ROBOT, CFG, 20)
    k = sched.impacts.index(LIFTOFF)
    assert sched.modes[0] == GROUND and sched.modes[k + 1] == "flight"
    assert sched.t_liftoff is not None
    assert sched.times[k + 1] == pytest.approx(sched.t_liftoff)
    assert sched.t_liftoff - s.t < 0.003
    assert np.allclose(sched.dts[k + 1 :], CFG.dt_flight)
    assert TOUCHDOWN not in sched.impacts  # the next touchdown is ~0.3 s later, past this horizon


def test_spring_phase_from_a_touchdown_is_the_half_period() -> None:
    m = stance_mass(ROBOT)
    k = ROBOT.limits.spring_stiffness
    half = math.pi * math.sqrt(m / k)
    assert time_to_liftoff(0.0, 1.0, k, m, 0.0) == pytest.approx(half, rel=1e-12)
    assert 0.06 < half < 0.075  # the paper's "~0.07 s" stance
    # with gravity the stance is longer; lift-off is a decreasing crossing of ℓ = 0
    t = time_to_liftoff(0.0, 1.0, k, m, G)
    w0 = math.sqrt(k / m)
    le = G / w0**2
    ell = le + (0.0 - le) * math.cos(w0 * t) + (1.0 / w0) * math.sin(w0 * t)
    ell_dot = -(0.0 - le) * w0 * math.sin(w0 * t) + math.cos(w0 * t)
    assert ell == pytest.approx(0.0, abs=1e-12) and ell_dot < 0.0 and t > half


def test_flight_schedule_through_a_whole_stance_and_fixed_ground_duration() -> None:
    s = State(position=(0.0, 0.0, 0.40), velocity=(0.0, 0.0, -1.0))
    fixed = ScheduleConfig(ground_duration=0.005)
    sched = build_schedule(s, ROBOT, fixed, 20)
    assert sched.t_touchdown is not None and sched.t_liftoff is not None
    assert sched.t_liftoff - sched.t_touchdown == pytest.approx(0.005)
    assert TOUCHDOWN in sched.impacts and LIFTOFF in sched.impacts
    i, j = sched.impacts.index(TOUCHDOWN), sched.impacts.index(LIFTOFF)
    assert sched.times[j + 1] == pytest.approx(sched.t_liftoff) and j > i


def test_already_at_the_ground_uses_the_minimum_step() -> None:
    s = State(position=(0.0, 0.0, 0.37), velocity=(0.0, 0.0, -1.0))
    sched = build_schedule(s, ROBOT, CFG, 5)
    assert sched.impacts[0] == TOUCHDOWN
    assert sched.dts[0] == pytest.approx(CFG.min_step_s)
    assert np.all(np.diff(sched.times) > 0.0)
