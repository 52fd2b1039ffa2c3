"""The MPC preparation's float shortcuts (per component in Python floats, fewer and smaller arrays)
give the bits of the array formulas they replaced: the initial state (q, v, R), the schedule, the
horizontal clamp of the references, the angular-momentum cost, the foot forces, the input guess and
the hold and held-setpoint references' samples; a state in another form takes the checked path to the same result, and
an invalid one is still an MpcError naming its field."""

from __future__ import annotations

import math
from dataclasses import replace

import msgspec
import numpy as np
import pytest

from core import so3, trajectory
from core.params import load_robot
from core.wire_motion import Setpoint, State
from service import layout
from service.bench import HoppingPlant, PlantState
from service.config import ScheduleConfig, load_mpc_config
from service.model import FLIGHT, GROUND, RobotModel
from service.mpc import Mpc, MpcError
from service.mpc_cost import momentum_map, with_momentum_cost
from service.mpc_prepare import (
    checked_initial_state,
    initial_state,
    pinocchio_state,
    rotation_rows_xyzw,
    state_floats,
)
from service.reference import HoldReference, SetpointReference, clamp_horizontal
from service.schedule import (
    LIFTOFF,
    TOUCHDOWN,
    Schedule,
    StateLike,
    build_schedule,
    foot_height,
    foot_height_rate,
    stance_duration,
    stance_mass,
    time_to_liftoff,
    time_to_touchdown,
)

ROBOT = load_robot("sim")
CONFIG = load_mpc_config()
RM = RobotModel(ROBOT)


def _unit(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _random_state(rng: np.random.Generator, *, contact: bool | None = None) -> PlantState:
    """A state near a touchdown or lift-off (events inside the horizon), arbitrary orientation and rates."""
    quat = _unit(rng) if rng.random() < 0.5 else so3.quat_from_rpy_wxyz(*(rng.normal(size=2) * 0.2), 0.0)
    return PlantState(
        t=float(rng.uniform(0.0, 10.0)),
        position=np.array([*rng.normal(size=2), rng.uniform(0.3, 0.7)]),
        quat_wxyz=np.asarray(quat) * rng.uniform(0.999, 1.001),  # not quite unit, as a filter's
        velocity=rng.normal(size=3) * 1.5,
        angular_velocity_body=rng.normal(size=3) * 3.0,
        wheel_angles=rng.uniform(-10.0, 10.0, size=3),
        wheel_speeds=rng.normal(size=3) * 300.0,
        foot_deflection=float(rng.uniform(-0.005, 0.06)),
        foot_velocity=float(rng.normal() * 0.8),
        contact=bool(rng.random() < 0.5) if contact is None else contact,
    )


def _wire(s: PlantState) -> State:
    return State(
        t=s.t,
        position=tuple(s.position.tolist()),
        quat_wxyz=tuple((s.quat_wxyz / np.linalg.norm(s.quat_wxyz)).tolist()),
        velocity=tuple(s.velocity.tolist()),
        angular_velocity_body=tuple(s.angular_velocity_body.tolist()),
        contact=s.contact,
        wheel_angles=tuple(s.wheel_angles.tolist()),
        wheel_speeds=tuple(s.wheel_speeds.tolist()),
        foot_deflection=min(max(s.foot_deflection, 0.0), 0.15),
        foot_velocity=s.foot_velocity,
    )


def test_the_initial_state_in_floats_gives_the_array_formulas_bits() -> None:
    rng = np.random.default_rng(1)
    for _ in range(2000):
        s = _random_state(rng)
        for state in (s, _wire(s)):
            floats = state_floats(state)
            assert floats is not None
            q, v, rot = pinocchio_state(RM, floats)
            q_ref, v_ref, rot_ref = checked_initial_state(RM, state)
            np.testing.assert_array_equal(q, q_ref)
            np.testing.assert_array_equal(v, v_ref)
            np.testing.assert_array_equal(rot, rot_ref)
            np.testing.assert_array_equal(rot, RM.rotation(q))
        x, y, z, w = q[layout.Q_QUAT].tolist()
        assert rotation_rows_xyzw(x, y, z, w) == RM.rotation(q).tolist()


def test_a_state_in_another_form_takes_the_checked_path_to_the_same_state() -> None:
    """Integer lists, 2-D or float32 arrays, 0-d scalars: the array path, the same (q, v)."""
    s = _random_state(np.random.default_rng(2))
    odd = replace(
        s,
        position=list(s.position),  # a list of NumPy floats: still the float path
        wheel_angles=s.wheel_angles.astype(np.float32),
        velocity=np.array([1, 0, -2]),
        foot_deflection=np.array(s.foot_deflection),
    )
    assert state_floats(replace(odd, wheel_angles=s.wheel_angles, velocity=s.velocity, foot_deflection=0.01))
    assert state_floats(odd) is None
    q_ref, v_ref, _ = checked_initial_state(RM, odd)
    q, v, _ = initial_state(RM, odd)
    np.testing.assert_array_equal(q, q_ref)
    np.testing.assert_array_equal(v, v_ref)
    np.testing.assert_array_equal(v[layout.V_LIN], RM.rotation(q).T @ np.array([1.0, 0.0, -2.0]))


@pytest.mark.parametrize(
    ("name", "value", "message"),
    [
        ("quat_wxyz", np.array([1.0, math.nan, 0.0, 0.0]), "state.quat_wxyz = .* is not finite"),
        ("quat_wxyz", np.zeros(4), "state.quat_wxyz = .* has zero norm"),
        ("position", np.array([0.0, math.inf, 0.5]), "state.position = .* is not finite"),
        ("wheel_speeds", np.array([0.0, 0.0, -math.inf]), "state.wheel_speeds = .* is not finite"),
        ("foot_velocity", math.nan, "state.foot_velocity = nan is not finite"),
        ("t", math.inf, "state.t = inf is not finite"),
    ],
)
def test_an_invalid_state_is_an_mpc_error_naming_the_field_before_any_schedule(
    name: str, value: object, message: str
) -> None:
    """Checked before the schedule is built (a zero or NaN quaternion is the MPC's input error, not a
    rotation error from the schedule's touchdown prediction)."""
    m = Mpc(ROBOT, CONFIG)
    state = replace(_random_state(np.random.default_rng(3)), **{name: value})
    with pytest.raises(MpcError, match=message):
        m.update(state, HoldReference((0.0, 0.0)))


def _array_schedule(state: StateLike, cfg: ScheduleConfig, horizon: int) -> Schedule:
    """The schedule as the arrays computed it before the float path (the reference)."""
    robot, t0, g = ROBOT, float(state.t), ROBOT.gravity
    quat = np.asarray(state.quat_wxyz, dtype=float)
    rot = so3.quat_to_matrix_wxyz(quat)
    cos_tilt = max(float(rot[2, 2]), 0.0)
    ell, ell_dot = float(state.foot_deflection), float(state.foot_velocity)
    events: list[tuple[float, str]] = []
    if state.contact:
        mode0 = GROUND
        t_lo = t0 + time_to_liftoff(ell, ell_dot, robot.limits.spring_stiffness, stance_mass(robot), g * cos_tilt)
        events += [(t_lo, LIFTOFF), (t_lo + cfg.next_touchdown_s, TOUCHDOWN)]
    else:
        mode0 = FLIGHT
        vel = np.asarray(state.velocity, dtype=float)
        h = foot_height(robot, state.position, quat, ell, rot=rot)
        hdot = foot_height_rate(robot, quat, vel, state.angular_velocity_body, ell, ell_dot, rot=rot)
        t_td = time_to_touchdown(h, hdot, g)
        approach = -float((vel - np.array([0.0, 0.0, g * t_td])) @ rot[:, 2])
        t_lo = t_td + stance_duration(robot, cfg, ell, max(approach, 0.0), cos_tilt)
        events += [(t0 + t_td, TOUCHDOWN), (t0 + t_lo, LIFTOFF), (t0 + t_lo + cfg.next_touchdown_s, TOUCHDOWN)]
    t_touchdown = next((te for te, kind in events if kind == TOUCHDOWN), None)
    t_liftoff = next((te for te, kind in events if kind == LIFTOFF), None)
    times, dts = np.empty(horizon + 1), np.empty(horizon)
    modes, impacts = [mode0], []
    times[0], mode, ev, t = t0, mode0, 0, t0
    for k in range(horizon):
        dt = cfg.dt_flight if mode == FLIGHT else cfg.dt_ground
        impact = None
        if ev < len(events) and events[ev][0] <= t + dt + 1e-9:
            dt = max(events[ev][0] - t, cfg.min_step_s)
            impact = events[ev][1]
            mode = GROUND if impact == TOUCHDOWN else FLIGHT
            ev += 1
            lag = t + dt - events[ev - 1][0]
            if lag > 0.0:
                events[ev:] = [(te + lag, kind) for te, kind in events[ev:]]
        t = t + dt
        dts[k], times[k + 1] = dt, t
        modes.append(mode)
        impacts.append(impact)
    return Schedule(times, dts, tuple(modes), tuple(impacts), t_touchdown, t_liftoff)


@pytest.mark.parametrize(
    "cfg",
    [
        ScheduleConfig(),
        ScheduleConfig(ground_duration=0.05, next_touchdown_s=0.002, min_step_s=0.004),  # swallowed events
        ScheduleConfig(dt_flight=0.02, dt_ground=0.003),
    ],
)
def test_the_schedule_in_floats_gives_the_array_formulas_bits(cfg: ScheduleConfig) -> None:
    rng = np.random.default_rng(4)
    impacts = 0
    for i in range(1500):
        state = _random_state(rng)
        if i % 3 == 0:  # the foot just above the ground: a touchdown within a step or two
            state.position[2] = 0.02 - ROBOT.foot.rest_offset_z + ROBOT.foot.contact_radius
        horizon = 20 if i % 2 else 40
        for form in (state, _wire(state)):
            want = _array_schedule(form, cfg, horizon)
            got = build_schedule(form, ROBOT, cfg, horizon)
            np.testing.assert_array_equal(got.times, want.times)
            np.testing.assert_array_equal(got.dts, want.dts)
            assert (got.modes, got.impacts) == (want.modes, want.impacts)
            assert (got.t_touchdown, got.t_liftoff) == (want.t_touchdown, want.t_liftoff)
            impacts += sum(impact is not None for impact in want.impacts)
    assert impacts > 1000  # the states exercised the event steps


def _array_clamp(positions: np.ndarray, position: np.ndarray, max_m: float) -> np.ndarray:
    offset = positions[:, :2] - position[None, :2]
    norm = np.linalg.norm(offset, axis=1)
    scale = np.minimum(1.0, max_m / np.maximum(norm, 1e-12))
    out = positions.copy()
    out[:, :2] = position[None, :2] + offset * scale[:, None]
    return out


def test_the_horizontal_clamp_gives_the_array_formulas_bits() -> None:
    """One repeated target (a hold: computed once) or targets per knot; inside and beyond max_m."""
    rng = np.random.default_rng(5)
    for i in range(3000):
        position = rng.normal(size=3) * rng.choice([1e-13, 1e-3, 0.1, 1.0, 100.0])
        if i % 2:
            targets = np.tile(rng.normal(size=3), (21, 1))
        else:
            targets = rng.normal(size=(21, 3)) * 0.3
        if i % 5 == 0:
            targets[:, :2] = position[:2]  # zero offset
        max_m = float(rng.choice([0.05, 0.2, 1.0]))
        got = clamp_horizontal(targets, position, max_m)
        np.testing.assert_array_equal(got, _array_clamp(targets, position, max_m))
        assert got is not targets
    assert clamp_horizontal(targets, position, 0.0) is targets
    assert clamp_horizontal(np.zeros((0, 3)), position, 0.2).shape == (0, 3)


def _array_momentum_cost(q: np.ndarray, z_ref: np.ndarray, k: np.ndarray, weight: float) -> np.ndarray:
    """The in-place form the stage cost had before (a copy of Q, the block added, then the targets)."""
    q = q.copy()
    rates = layout.QP_RATES
    qh = weight * (k.T @ k)
    rv = z_ref[:, rates]
    moving = np.flatnonzero(rv.any(axis=1))
    qb = q[moving, rates, rates].copy() if moving.size else None
    q[:, rates, rates] += qh
    if qb is not None:
        z_ref[moving, rates] = np.matvec(np.linalg.pinv(q[moving, rates, rates]), np.matvec(qb, rv[moving]))
    return q


def test_the_momentum_cost_gives_the_in_place_formulas_bits() -> None:
    """Held orientations (no target rates) and flips (target rates on some knots)."""
    rng = np.random.default_rng(6)
    m = Mpc(ROBOT, CONFIG)
    for i in range(200):
        state = _random_state(rng)
        q0, _, rot = initial_state(RM, state)
        k = momentum_map(RM, q0, rot=rot)
        np.testing.assert_array_equal(k, momentum_map(RM, q0))
        z_ref = np.zeros((m.n, layout.NX))
        z_ref[:, layout.QP_P] = rng.normal(size=3)
        if i % 2:
            z_ref[rng.integers(0, m.n, size=5), layout.QP_OMEGA] = rng.normal(size=(5, 3)) * 5.0
        z_want = z_ref.copy()
        weight = float(rng.uniform(0.1, 20.0))
        q_static = m.cost.q_diagonal
        got = with_momentum_cost(q_static, z_ref, k[:, layout.VEL_RATES], weight)
        np.testing.assert_array_equal(got, _array_momentum_cost(q_static, z_want, k[:, layout.VEL_RATES], weight))
        np.testing.assert_array_equal(z_ref, z_want)
        assert got is not q_static


def _array_forces(m: Mpc, state: PlantState, sched: Schedule) -> np.ndarray:
    hold = 0.0 if state.contact else max(float(state.foot_deflection), 0.0)
    forces = np.zeros(m.n)
    for i in range(m.n):
        if sched.modes[i] == FLIGHT:
            forces[i] = min(m.rm.spring_stiffness * hold, m.robot.foot.cable_force_max)
        if sched.impacts[i] is not None:
            hold = 0.0
    return forces


def _array_guess(m: Mpc, sched: Schedule) -> np.ndarray:
    u = np.zeros((m.n, 3))
    prev = m.previous
    if prev is None:
        return u
    idx = np.searchsorted(prev.times, sched.times[:-1], side="right") - 1
    valid = (idx >= 0) & (idx < len(prev.inputs))
    u[valid] = prev.inputs[idx[valid]]
    return u


def test_the_forces_guess_and_hold_samples_give_the_array_formulas_bits() -> None:
    """Along a closed loop (flight and stance), plus guesses from a plan shifted before, inside and
    past the new nodes."""
    m = Mpc(ROBOT, msgspec.structs.replace(CONFIG, horizon=12))
    plant = HoppingPlant(m.rm)
    reference = HoldReference((0.1, -0.05), yaw=0.4, z=0.45)
    stance = 0
    for _ in range(120):
        state = plant.state()
        sched = build_schedule(state, ROBOT, CONFIG.schedule, m.n)
        np.testing.assert_array_equal(m.foot_forces(state, sched), _array_forces(m, state, sched))
        np.testing.assert_array_equal(m.guess_inputs(sched), _array_guess(m, sched))
        positions, velocities, quats = reference.sample(sched.times)
        np.testing.assert_array_equal(positions, np.tile([0.1, -0.05, 0.45], (m.n + 1, 1)))
        np.testing.assert_array_equal(velocities, np.zeros((m.n + 1, 3)))
        np.testing.assert_array_equal(quats, np.tile([math.cos(0.2), 0.0, 0.0, math.sin(0.2)], (m.n + 1, 1)))
        result = m.update(state, reference)
        plant.advance(result.inputs[0], 1.0 / CONFIG.rate_hz)
        stance += state.contact
    assert 0 < stance < 120
    assert m.previous is not None
    for shift in (-1.0, -0.05, 0.0, 0.03, 0.5):
        times = m.previous.times + shift
        sched = Schedule(times, np.diff(times), m.previous.modes, (None,) * m.n, None, None)
        np.testing.assert_array_equal(m.guess_inputs(sched), _array_guess(m, sched))


def test_a_wire_state_and_its_array_state_prepare_the_same_horizon() -> None:
    rng = np.random.default_rng(7)
    m = Mpc(ROBOT, CONFIG)
    for _ in range(50):
        wire = _wire(_random_state(rng))
        arrays = PlantState(
            t=wire.t,
            position=np.array(wire.position),
            quat_wxyz=np.array(wire.quat_wxyz),
            velocity=np.array(wire.velocity),
            angular_velocity_body=np.array(wire.angular_velocity_body),
            wheel_angles=np.array(wire.wheel_angles),
            wheel_speeds=np.array(wire.wheel_speeds),
            foot_deflection=wire.foot_deflection,
            foot_velocity=wire.foot_velocity,
            contact=wire.contact,
        )
        checked = replace(arrays, foot_deflection=np.array(arrays.foot_deflection))  # takes the checked path
        reference = HoldReference((0.3, 0.0))
        horizons = [m.prepare(state, reference) for state in (wire, arrays, checked)]
        for name in ("q0", "v0", "pos_ref", "wheel_hi", "forces", "momentum_map", "cost_q", "cost_ref"):
            for h in horizons[1:]:
                np.testing.assert_array_equal(getattr(h, name), getattr(horizons[0], name))
        np.testing.assert_array_equal(horizons[0].sched.times, horizons[2].sched.times)
        assert horizons[0].sched.impacts == horizons[2].sched.impacts


def test_a_held_setpoints_samples_are_core_trajectorys() -> None:
    """Without a trajectory the setpoint reference skips the trajectory calls after the positions (zero
    velocity, upright): the arrays of ``core.trajectory``'s reference functions; bad times still raise."""
    setpoint = Setpoint(position=(0.25, -0.4))
    reference = SetpointReference(setpoint, z=0.47)
    times = np.linspace(2.0, 2.3, 21)
    positions, velocities, quats = reference.sample(times)
    np.testing.assert_array_equal(positions[:, :2], trajectory.reference_positions(setpoint, times))
    np.testing.assert_array_equal(positions[:, 2], 0.47)
    np.testing.assert_array_equal(velocities[:, :2], trajectory.reference_velocities_xy(setpoint, times))
    np.testing.assert_array_equal(velocities[:, 2], 0.0)
    np.testing.assert_array_equal(quats, trajectory.reference_quats_wxyz(setpoint, times))
    np.testing.assert_array_equal(trajectory.reference_positions(setpoint, times), np.tile([0.25, -0.4], (21, 1)))
    with pytest.raises(ValueError, match="finite"):
        reference.sample(np.array([0.0, math.nan]))
