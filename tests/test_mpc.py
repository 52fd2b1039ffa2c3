"""The MPC (service.mpc) with the real model layer (Pinocchio) and OSQP."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace
from pathlib import Path

import msgspec
import numpy as np
import pinocchio as pin
import pytest

from core import so3
from core.errors import ConfigError
from core.messages import MpcStats, Plan
from core.params import load_robot
from service import chart, dynamics, linearize
from service.config import MpcConfig, OsqpConfig, load_mpc_config
from service.discretize import discretize
from service.layout import QP_STATE
from service.mpc import Mpc, MpcError
from service.mpc_result import MpcResult, shift_plan
from service.qp_problem import QpProblem
from service.qp_solver import QpSolver, solve_once
from service.reference import FlipReference, HoldReference

ROBOT = load_robot("sim")
CONFIG = load_mpc_config()


@dataclass(frozen=True)
class State:
    t: float = 0.0
    position: tuple[float, ...] = (0.0, 0.0, 0.8)
    quat_wxyz: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0)
    velocity: tuple[float, ...] = (0.0, 0.0, 0.0)
    angular_velocity_body: tuple[float, ...] = (0.0, 0.0, 0.0)
    wheel_angles: tuple[float, ...] = (0.0, 0.0, 0.0)
    wheel_speeds: tuple[float, ...] = (0.0, 0.0, 0.0)
    foot_deflection: float = 0.03
    foot_velocity: float = 0.0
    contact: bool = False


@pytest.fixture(scope="module")
def mpc() -> Mpc:
    return Mpc(ROBOT, CONFIG)


def tilted(roll: float, pitch: float = 0.0, **kw: object) -> State:
    return State(quat_wxyz=tuple(so3.quat_from_rpy_wxyz(roll, pitch, 0.0)), **kw)  # type: ignore[arg-type]


def test_config_rejects_unknown_and_out_of_range_keys() -> None:
    with pytest.raises(ConfigError, match=r"weights"):
        load_mpc_config(overrides=["weights.bogus=1.0"])
    with pytest.raises(ConfigError, match=r"\$\.schedule\.dt_flight"):
        load_mpc_config(overrides=["schedule.dt_flight=-0.01"])
    with pytest.raises(ConfigError, match=r"\$\.horizon"):
        load_mpc_config(overrides=["horizon=0"])
    with pytest.raises(ConfigError, match=r"\$\.chart"):
        load_mpc_config(overrides=['chart="polar"'])
    # the file states the Table I defaults but for its measured deviations (mpc.toml says why)
    paper = MpcConfig()
    assert CONFIG == msgspec.structs.replace(
        paper,
        position_error_max_m=0.2,
        schedule=msgspec.structs.replace(paper.schedule, dt_ground=0.005),
        weights=msgspec.structs.replace(
            paper.weights, position=500.0, orientation=70.0, velocity=5.0, angular_momentum=30.0
        ),
    )
    with pytest.raises(ConfigError, match=r"\$\.position_error_max_m"):
        load_mpc_config(overrides=["position_error_max_m=-0.1"])


def test_batched_charts_equal_the_model_layer(mpc: Mpc) -> None:
    rm = mpc.rm
    rng = np.random.default_rng(3)
    qs, vs = [], []
    for _ in range(4):
        quat = so3.quat_normalize_wxyz(rng.normal(size=4))
        qs.append(rm.q_from(rng.normal(size=3), quat, rng.normal(size=3), 0.02))
        vs.append(rng.normal(size=rm.nv))
    bases = np.array([so3.quat_normalize_wxyz(rng.normal(size=4)) for _ in range(4)])
    z0, rots = mpc.charts(np.array(qs), np.array(vs), bases)
    for k in range(4):
        np.testing.assert_allclose(z0[k], chart.z_from_qv(rm, qs[k], vs[k], bases[k]), atol=1e-12)
        np.testing.assert_allclose(rots[k], rm.rotation(qs[k]), atol=1e-12)


def test_per_node_chart_changes_predict_the_next_knot() -> None:
    """Mid-flip (the reference turns ≈ 0.3 rad per step) the composed affine step k → k+1
    maps the rollout's knot k (chart k) onto its knot k+1 in chart k+1; without the chart
    change the orientation rows would be off by the change of base."""
    m = Mpc(ROBOT, CONFIG)
    state = State(t=0.2, position=(0.0, 0.0, 3.0), angular_velocity_body=(0.0, 20.0, 0.0))
    h = m.prepare(state, FLIP)
    inputs = np.zeros((CONFIG.horizon, 3))
    roll = m.rollout(h.q0, h.v0, inputs, h.forces, h.sched)
    Ad, Bd, cd, z0s, _, _ = m.affine_model(h, roll, inputs)
    pred = np.einsum("kij,kj->ki", Ad, z0s[:-1]) + np.einsum("kij,kj->ki", Bd, inputs) + cd
    err = np.abs(pred[:, 3:6] - z0s[1:, 3:6]).max()
    base_change = max(so3.quat_distance_wxyz(a, b) for a, b in itertools.pairwise(h.bases))
    assert base_change > 0.2
    assert err < 0.05 * base_change  # the rest is expm-of-the-linearization vs the Lie–Euler step


def test_small_tilt_in_flight_is_reduced(mpc: Mpc) -> None:
    """Sign check: the planned torques reduce a 6° roll + 3° pitch tilt, and so does u₀ on the model."""
    mpc.previous = None
    state = tilted(0.1, 0.05)
    res = mpc.update(state, HoldReference((0.0, 0.0)))
    assert res.status == "solved" and not res.flagged
    tilt0 = so3.tilt_angle_wxyz(np.array(state.quat_wxyz))
    tilts = [so3.tilt_angle_wxyz(q) for q in res.quats_wxyz]
    assert tilts[-1] < 0.2 * tilt0
    assert np.max(np.abs(res.inputs)) <= ROBOT.limits.wheel_torque_max + 1e-9
    rm = mpc.rm
    q0, v0 = mpc.initial_state(state)
    f = rm.spring_stiffness * state.foot_deflection

    def tilt_after(u: np.ndarray) -> float:
        q, v = q0, v0
        for _ in range(20):
            q, v = dynamics.step(rm, "flight", q, v, u, f, 0.001)
        return so3.tilt_angle_wxyz(np.array(rm.split(q, v)["quat_wxyz"]))

    assert tilt_after(res.inputs[0]) < tilt_after(np.zeros(3)) - 0.01


def test_plan_and_stats_fields_are_the_wire_messages(mpc: Mpc) -> None:
    mpc.previous = None
    res = mpc.update(tilted(0.05, t=2.0), HoldReference((0.1, 0.0)))
    plan = Plan(**res.plan_fields())
    stats = MpcStats(**res.stats_fields())
    assert plan.horizon == CONFIG.horizon and len(plan.times) == CONFIG.horizon + 1
    assert plan.deadline == pytest.approx(2.0 + CONFIG.deadline_s)
    assert set(stats.stages_ms) == {"schedule", "linearize", "discretize", "qp_build", "qp_solve", "rollout"}
    wire = msgspec.json.decode(msgspec.json.encode(plan), type=Plan)
    assert wire.status == "solved" and np.all(np.diff(wire.times) > 0)
    np.testing.assert_allclose(np.array(wire.velocities), res.velocities)


FLIP = FlipReference((0.0, 0.0), t_start=0.02, duration=0.4)


def _flip_run(chart_kind: str, updates: int) -> tuple[np.ndarray, list[MpcResult]]:
    """Track a pitch flip (2π in 0.4 s) in flight, each new state the previous plan's knot 1.

    Returns the executed orientation errors to the reference (rad, per update) and the results.
    The next state carries only the torso's pose and rates (wheel speeds stay 0), so its angular
    momentum is not the robot's: the momentum weight is off here (it is tested separately).
    """
    weights = msgspec.structs.replace(CONFIG.weights, angular_momentum=0.0)
    m = Mpc(ROBOT, msgspec.structs.replace(CONFIG, chart=chart_kind, weights=weights))
    state = State(position=(0.0, 0.0, 3.5), velocity=(0.0, 0.0, 0.0))  # no touchdown within the run
    errors, results = [], []
    for _ in range(updates):
        res = m.update(state, FLIP)
        results.append(res)
        qref = FLIP.sample(res.times[:1])[2][0]
        errors.append(so3.quat_distance_wxyz(res.quats_wxyz[0], qref))
        state = replace(
            state,
            t=float(res.times[1]),
            position=tuple(res.positions[1]),
            quat_wxyz=tuple(res.quats_wxyz[1]),
            velocity=tuple(res.velocities[1]),
            angular_velocity_body=tuple(res.angular_velocities_body[1]),
        )
    return np.array(errors), results


@pytest.fixture(scope="module")
def per_node_flip() -> tuple[np.ndarray, list[MpcResult]]:
    return _flip_run("per_node", 48)  # the flip ends at t = 0.42 s


def test_flip_reference_gives_bounded_inputs_and_a_continuous_plan_per_node(
    per_node_flip: tuple[np.ndarray, list[MpcResult]],
) -> None:
    errors, results = per_node_flip
    for res in results:
        assert res.status == "solved"
        assert np.all(np.isfinite(res.inputs)) and np.all(np.isfinite(res.quats_wxyz))
        assert np.max(np.abs(res.inputs)) <= ROBOT.limits.wheel_torque_max + 1e-9
        # continuous planned orientation: consecutive flight knots at most |ω| dt apart (no chart jumps).
        # The horizon's tail reaches the touchdown in the last updates; across the impact and in stance
        # the knots are the QP's linear prediction (measured: up to 3 mrad beyond |ω| dt), not flight.
        steps = np.array([so3.quat_distance_wxyz(a, b) for a, b in itertools.pairwise(res.quats_wxyz)])
        rates = np.linalg.norm(res.angular_velocities_body[1:], axis=1)
        flight = np.array([a == b == "flight" for a, b in itertools.pairwise(res.modes)])
        assert flight[:10].all()
        assert np.all((steps <= rates * np.diff(res.times) + 1e-6)[flight])
    turned = sum(so3.quat_distance_wxyz(a.quats_wxyz[0], b.quats_wxyz[0]) for a, b in itertools.pairwise(results))
    assert turned > 1.9 * np.pi  # the whole flip was executed, not skipped
    assert errors.max() < 0.6 and errors[-1] < 0.2  # lags by < 0.6 rad, settling after the flip


def test_per_node_charts_track_a_flip_better_than_the_single_chart(
    per_node_flip: tuple[np.ndarray, list[MpcResult]],
) -> None:
    """The single chart about the current orientation breaks once the reference is > π away (t ≈ 0.22 s)."""
    n = 32
    single, _ = _flip_run("single", n)
    per_node = per_node_flip[0][:n]
    assert per_node.max() < single.max()
    assert per_node.mean() < single.mean()


def test_forced_qp_failure_returns_the_previous_plan_shifted(mpc: Mpc) -> None:
    mpc.previous = None
    mpc.solver = QpSolver(CONFIG.osqp.settings())
    first = mpc.update(tilted(0.1, t=5.0), HoldReference((0.0, 0.0)))
    assert first.status == "solved"
    mpc.solver = QpSolver(OsqpConfig(max_iter=1).settings())
    try:
        later = mpc.update(tilted(0.09, t=5.015), HoldReference((0.0, 0.0)))
    finally:
        mpc.solver = QpSolver(CONFIG.osqp.settings())
    assert later.flagged and later.status == "shifted"
    assert later.qp_status != "solved"
    assert later.times[0] <= 5.015 < later.times[1]
    expected = shift_plan(first, 5.015)
    np.testing.assert_array_equal(later.positions, expected.positions)
    np.testing.assert_array_equal(later.inputs[:-1], first.inputs[1:])  # 5.015 lies in the second interval
    for arr in (later.positions, later.quats_wxyz, later.velocities, later.inputs, later.times):
        assert np.all(np.isfinite(arr))
    assert np.all(np.diff(later.times) > 0)
    Plan(**later.plan_fields())


def test_failure_without_a_previous_plan_is_a_flagged_zero_input_rollout() -> None:
    cfg = msgspec.structs.replace(CONFIG, osqp=OsqpConfig(max_iter=1))
    m = Mpc(ROBOT, cfg)
    res = m.update(tilted(0.1), HoldReference((0.0, 0.0)))
    assert res.flagged and res.status == "fallback"
    assert np.all(res.inputs == 0.0) and np.all(np.isfinite(res.positions))


def test_stance_and_impacts_in_the_horizon(mpc: Mpc) -> None:
    """A state just before touchdown: the plan crosses the impact and the stance model holds."""
    mpc.previous = None
    state = tilted(0.05, position=(0.0, 0.0, 0.40), velocity=(0.0, 0.0, -1.0))
    res = mpc.update(state, HoldReference((0.0, 0.0)))
    assert "ground" in res.modes and res.modes[0] == "flight"
    assert res.status == "solved"
    k = res.modes.index("ground")
    # after touchdown the foot contact point stays (nearly) at rest in the final SQP pass's rollout
    rm = mpc.rm
    qs = mpc.last_points[-1].qs
    ground = [i for i in range(k, len(res.modes)) if res.modes[i] == "ground"]
    feet = np.array([rm.foot_contact_position(qs[i]) for i in ground])
    assert np.all(np.isfinite(res.inputs))
    assert len(ground) >= 2 and np.max(np.linalg.norm(feet - feet[0], axis=1)) < 0.01


def test_an_mpc_qp_saved_and_reloaded_reproduces_its_solve_and_u0_is_accurate(mpc: Mpc, tmp_path: Path) -> None:
    """The QPs of a real update: npz round trip, and u₀ within 1e-3 N·m of a 1e-10 solve (see test_qp)."""
    mpc.previous = None
    mpc.update(tilted(0.08, position=(0.0, 0.0, 0.42), velocity=(0.2, 0.0, -1.0)), HoldReference((0.0, 0.0)))
    tight = OsqpConfig(eps_abs=1e-10, eps_rel=1e-10, max_iter=200_000).settings()
    for i, (prob, sol) in enumerate(zip(mpc.last_qp_problems, mpc.last_qp_solutions, strict=True)):
        path = tmp_path / f"qp{i}.npz"
        prob.save(path)
        again = QpProblem.load(path)
        a, b = solve_once(prob, CONFIG.osqp.settings()), solve_once(again, CONFIG.osqp.settings())
        np.testing.assert_array_equal(a.x, b.x)
        ref = solve_once(again, tight)
        assert ref.ok
        assert np.max(np.abs(sol.x[:3] - ref.x[:3])) < 1e-3


def test_a_non_finite_state_is_an_input_error_naming_the_field(mpc: Mpc) -> None:
    with pytest.raises(MpcError, match="angular_velocity_body"):
        mpc.update(State(angular_velocity_body=(0.0, float("nan"), 0.0)), HoldReference((0.0, 0.0)))


def test_sparse_and_condensed_formulations_give_the_same_plan() -> None:
    state = tilted(0.1, 0.05, position=(0.0, 0.0, 0.42), velocity=(0.1, 0.0, -1.0))
    plans = []
    osqp = msgspec.structs.replace(CONFIG.osqp, max_iter=40_000)  # the sparse KKT converges slowly
    for formulation in ("condensed", "sparse"):
        m = Mpc(ROBOT, msgspec.structs.replace(CONFIG, formulation=formulation, osqp=osqp))
        plans.append(m.update(state, HoldReference((0.0, 0.0))))
    assert plans[0].status == plans[1].status == "solved"
    np.testing.assert_allclose(plans[0].inputs, plans[1].inputs, atol=2e-3)


def test_reassigned_config_takes_effect_on_the_next_update() -> None:
    """Live tuning (the service assigns ``mpc.config``): weights and the horizon apply at once."""
    m = Mpc(ROBOT, CONFIG)
    state = tilted(0.1)
    before = m.update(state, HoldReference((0.0, 0.0)))
    weights = msgspec.structs.replace(
        CONFIG.weights,
        orientation=0.0,
        angular_velocity=0.0,
        position=0.0,
        velocity=0.0,
        wheel_speed=0.0,
        foot_velocity=0.0,
        angular_momentum=0.0,
    )
    m.config = msgspec.structs.replace(CONFIG, weights=weights)
    after = m.update(state, HoldReference((0.0, 0.0)))
    assert np.max(np.abs(after.inputs)) < 1e-3 < np.max(np.abs(before.inputs))  # only the input cost is left
    m.config = msgspec.structs.replace(CONFIG, horizon=10)
    short = m.update(state, HoldReference((0.0, 0.0)))
    assert short.status == "solved" and len(short.inputs) == 10 and len(short.times) == 11


def test_momentum_map_gives_the_angular_momentum_about_the_com_conserved_in_flight(mpc: Mpc) -> None:
    """``K z[10:20]`` is the angular momentum about the CoM (body frame): equal to Pinocchio's
    centroidal momentum rotated into the body, and constant in flight under wheel torques."""
    rm = mpc.rm
    rng = np.random.default_rng(11)
    q = rm.q_from(np.array([0.0, 0.0, 0.6]), so3.quat_normalize_wxyz(rng.normal(size=4)), rng.normal(size=3), 0.02)
    v = rm.v_from(rng.normal(size=3), rng.normal(size=3), 50.0 * rng.normal(size=3), 0.0)

    def h_world(q: np.ndarray, v: np.ndarray) -> np.ndarray:
        z = chart.z_from_qv(rm, q, v, np.array([1.0, 0.0, 0.0, 0.0]))
        return rm.rotation(q) @ (mpc.momentum_map(q) @ z[10:20])

    hg = pin.computeCentroidalMomentum(rm.model, rm.data, q, v)
    np.testing.assert_allclose(h_world(q, v), hg.angular, rtol=1e-10, atol=1e-12)
    start = h_world(q, v)
    u = np.array([2.0, -1.0, 0.5])
    for _ in range(500):  # 50 ms of flight, the cable holding the foot (Lie–Euler error ∝ dt)
        q, v = dynamics.step(rm, "flight", q, v, u, rm.spring_stiffness * q[rm.foot_q], 1e-4)
    assert np.linalg.norm(h_world(q, v) - start) < 1e-3 * np.linalg.norm(start)
    assert np.linalg.norm(v[rm.wheel_v]) > 0.0


def test_position_targets_are_held_within_the_error_bound_of_the_measured_position() -> None:
    """``position_error_max_m``: a far setpoint's horizontal targets sit 0.2 m from the torso along
    the setpoint's direction, z as sampled; 0 leaves the reference as sampled."""
    state = State(position=(1.0, 2.0, 0.8))
    far = HoldReference((4.0, 6.0))  # 5 m away along (0.6, 0.8)
    sampled = np.asarray(far.sample(np.zeros(CONFIG.horizon + 1))[0])
    h = Mpc(ROBOT, CONFIG).prepare(state, far)
    np.testing.assert_allclose(h.pos_ref[:, :2], np.tile([1.0 + 0.12, 2.0 + 0.16], (CONFIG.horizon + 1, 1)), atol=1e-12)
    np.testing.assert_allclose(h.pos_ref[:, 2], sampled[:, 2], atol=0.0)
    near = Mpc(ROBOT, CONFIG).prepare(state, HoldReference((1.1, 2.0)))
    np.testing.assert_allclose(near.pos_ref[:, :2], np.tile([1.1, 2.0], (CONFIG.horizon + 1, 1)), atol=1e-12)
    off = Mpc(ROBOT, msgspec.structs.replace(CONFIG, position_error_max_m=0.0)).prepare(state, far)
    np.testing.assert_allclose(off.pos_ref, sampled, atol=0.0)


def test_momentum_wheel_and_foot_weights_enter_the_stage_cost() -> None:
    weights = msgspec.structs.replace(CONFIG.weights, wheel_speed=0.3, foot_velocity=0.2, angular_momentum=7.0)
    m = Mpc(ROBOT, msgspec.structs.replace(CONFIG, weights=weights))
    h = m.prepare(tilted(0.1, wheel_speeds=(10.0, -20.0, 5.0)), HoldReference((0.0, 0.0)))
    _, rots = m.charts(np.tile(h.q0, (m.n + 1, 1)), np.tile(h.v0, (m.n + 1, 1)), h.bases)
    Q, _ = m._cost(rots, h)
    k = h.momentum_map[:, 3:]
    expected = np.diag([weights.angular_velocity] * 3 + [0.3] * 3 + [0.2]) + 7.0 * k.T @ k
    for node in range(m.n):
        np.testing.assert_allclose(Q[node, 10:17, 10:17], expected, atol=1e-12)  # the QP state's ω, θ̇, ℓ̇
    assert Q.shape == (m.n, 17, 17)  # the QP state: z without the wheel angles
    np.testing.assert_allclose(Q[:, 6, :], 0.0, atol=0.0)  # ℓ carries no weight


@pytest.mark.parametrize("rollout", ["native", "python"])
def test_rollout_equals_the_model_layer_step_by_step(rollout: str) -> None:
    """The rollout (the model layer's step inlined, in Python or in the C++ kernel) gives the
    knots of dynamics.step, the foot clamped at the hard stop and the impact maps applied at the
    scheduled impacts; its pre-impact states are the stepped ones."""
    m = Mpc(ROBOT, msgspec.structs.replace(CONFIG, rollout=rollout))
    state = tilted(0.1, position=(0.0, 0.0, 0.40), velocity=(0.3, -0.2, -1.0))
    h = m.prepare(state, HoldReference((0.0, 0.0)))
    inputs = np.random.default_rng(6).normal(size=(CONFIG.horizon, 3)) * 0.2
    roll = m.rollout(h.q0, h.v0, inputs, h.forces, h.sched)
    rm = m.rm
    q, v = h.q0, h.v0
    for k in range(CONFIG.horizon):
        q, v = dynamics.step(rm, h.sched.modes[k], q, v, inputs[k], h.forces[k], float(h.sched.dts[k]))
        impact = h.sched.impacts[k]
        if impact is not None:
            q[rm.foot_q] = max(q[rm.foot_q], 0.0)
            np.testing.assert_allclose(roll.pre[k][0], q, rtol=0.0, atol=1e-12)
            np.testing.assert_allclose(roll.pre[k][1], v, rtol=0.0, atol=1e-12)
            v = dynamics.touchdown(rm, q, v) if impact == "touchdown" else dynamics.liftoff(rm, q, v)
        np.testing.assert_allclose(roll.qs[k + 1], q, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(roll.vs[k + 1], v, rtol=0.0, atol=1e-10)
    assert sorted(roll.pre) == [k for k, imp in enumerate(h.sched.impacts) if imp is not None]
    assert len(roll.pre) == 2
    assert np.ptp(roll.qs[:, 0]) > 0.01  # the positions moved


@pytest.mark.parametrize("rollout", ["native", "python"])
def test_rollout_derivatives_and_knot_impact_maps_equal_the_separate_calls(rollout: str) -> None:
    """The rollout that also returns Pinocchio's derivatives steps exactly like the plain one, and
    they equal linearize_nodes' own calls; an impact's configuration is its next knot's, so the
    impact maps from the knots' chart data equal linearize_impacts at the pre-impact state."""
    m = Mpc(ROBOT, msgspec.structs.replace(CONFIG, rollout=rollout))
    state = tilted(0.05, position=(0.0, 0.0, 0.40), velocity=(0.0, 0.0, -1.0))
    h = m.prepare(state, HoldReference((0.0, 0.0)))
    inputs = np.random.default_rng(4).normal(size=(CONFIG.horizon, 3))
    plain = m.rollout(h.q0, h.v0, inputs, h.forces, h.sched)
    roll = m.rollout(h.q0, h.v0, inputs, h.forces, h.sched, derivatives=True)
    assert roll.derivatives is not None and plain.derivatives is None
    np.testing.assert_allclose(roll.qs, plain.qs, rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(roll.vs, plain.vs, rtol=0.0, atol=1e-9)
    n = CONFIG.horizon
    point = m._linearize(roll, h.sched, h.bases)[5]
    expected = linearize.node_derivatives(m.rm, h.sched.modes[:n], roll.qs[:n], roll.vs[:n], point.taus)
    for name in ("acc", "da_dq", "da_dv", "da_dtau"):
        np.testing.assert_allclose(getattr(roll.derivatives, name), getattr(expected, name), rtol=1e-12, atol=1e-9)
    assert len(roll.pre) == 2  # touchdown and lift-off inside the horizon
    steps = sorted(roll.pre)
    kinds = [str(h.sched.impacts[k]) for k in steps]
    q_pre = np.array([roll.pre[k][0] for k in steps])
    v_pre = np.array([roll.pre[k][1] for k in steps])
    np.testing.assert_array_equal(q_pre, roll.qs[np.array(steps) + 1])
    z0s, rots = m.charts(roll.qs, roll.vs, h.bases)
    after = np.array(steps) + 1
    from_knots = linearize.impact_maps(m.rm, kinds, q_pre, v_pre, z0s[after, 0:10], rots[after])
    direct = linearize.linearize_impacts(m.rm, kinds, q_pre, v_pre, h.bases[steps])
    for a, b in zip(from_knots, direct, strict=True):
        np.testing.assert_allclose(a, b, rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("reference", [HoldReference((0.0, 0.0)), FLIP], ids=["one-chart", "chart-per-step"])
def test_qp_state_model_is_the_chart_model_without_the_wheel_angles(reference: object) -> None:
    """The QP's 17 states are z without θ, and dropping θ is exact: the dynamics' θ columns are
    roundoff, and the MPC's composed affine model (impacts and chart changes folded into the
    velocity and ξ rows) equals the full 20-state model — discretized by the same expm, the
    impact maps J (20, 20) applied to every row — on the kept rows and columns. Both impact
    paths: the knots' chart data (one chart) and impact_configurations (charts changing)."""
    m = Mpc(ROBOT, CONFIG)
    state = tilted(0.05, position=(0.0, 0.0, 0.40), velocity=(0.0, 0.0, -1.0))
    h = m.prepare(state, reference)  # type: ignore[arg-type]
    assert (h.chart_steps.size > 0) == isinstance(reference, FlipReference)
    inputs = np.random.default_rng(5).normal(size=(CONFIG.horizon, 3)) * 0.1
    roll = m.rollout(h.q0, h.v0, inputs, h.forces, h.sched, derivatives=True)
    assert len(roll.pre) == 2  # touchdown and lift-off inside the horizon
    Ad, Bd, cd, x0s, _, point = m.affine_model(h, roll, inputs)
    A, B, f, z0s, _, _ = m._linearize(roll, h.sched, h.bases)
    assert np.abs(A[:, :, 6:9]).max() < 1e-12 * np.abs(A).max()
    n = CONFIG.horizon
    Adf, Bdf, cdf = discretize(A, B, f, z0s[:n], inputs, h.sched.dts)
    steps = sorted(point.impacts)
    kinds = [point.impacts[k][0] for k in steps]
    q_pre = np.array([point.impacts[k][1] for k in steps])
    v_pre = np.array([point.impacts[k][2] for k in steps])
    J, z_plus, z_pre = linearize.linearize_impacts(m.rm, kinds, q_pre, v_pre, h.bases[steps])
    Adf[steps] = J @ Adf[steps]
    Bdf[steps] = J @ Bdf[steps]
    cdf[steps] = np.einsum("kij,kj->ki", J, cdf[steps] - z_pre) + z_plus
    keep = QP_STATE
    assert Ad.shape == (n, 17, 17) and x0s.shape == (n + 1, 17)
    np.testing.assert_allclose(x0s, z0s[:, keep], rtol=0.0, atol=0.0)
    impact_rows = np.zeros((n, 20), dtype=bool)
    impact_rows[steps] = True
    if h.chart_steps.size == 0:  # with chart changes the ξ rows differ by the change (tested elsewhere)
        scale = np.abs(Adf).max()
        np.testing.assert_allclose(Ad, Adf[:, keep][:, :, keep], rtol=0.0, atol=1e-12 * scale)
        np.testing.assert_allclose(Bd, Bdf[:, keep], rtol=0.0, atol=1e-12 * np.abs(Bdf).max())
        np.testing.assert_allclose(cd, cdf[:, keep], rtol=0.0, atol=1e-12 * np.abs(cdf).max())
        np.testing.assert_allclose(Adf[:, keep][:, :, 6:9], 0.0, atol=1e-12 * scale)  # θ never feeds the kept rows
    else:
        rows = np.r_[0:3, 6:17]  # all but ξ, which the chart changes rewrite
        np.testing.assert_allclose(
            Ad[:, rows], Adf[:, keep[rows]][:, :, keep], rtol=0.0, atol=1e-12 * np.abs(Adf).max()
        )
        np.testing.assert_allclose(cd[:, rows], cdf[:, keep[rows]], rtol=0.0, atol=1e-12 * np.abs(cdf).max())
