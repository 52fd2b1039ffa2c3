r"""The geometric hybrid MPC (paper Sect. III): schedule → SQP over the QP (14) → plan.

One :meth:`Mpc.update` from a measured state and a reference:

1. **schedule** (:mod:`service.schedule`): node times, modes and impacts from the
   ballistic time to touchdown / the spring phase to lift-off;
2. **initial guess**: the previous plan's inputs sampled (zero-order hold) at the new
   node times (zeros past its end, or everywhere on the first update);
3. **SQP** (``sqp_iterations`` passes): nonlinear rollout of the hybrid model with the
   current inputs (one Lie–Euler step per node, the scheduled impact maps at node
   boundaries) → linearize every node (``linearize_modes``, batched) and impact
   (``linearize_impact``) in the node's chart → batched discretization → QP → the
   QP's inputs (a full step) become the current inputs;
4. **final rollout** of the last inputs: the planned states.

Charts. ``chart = "per_node"``: node k's state is written in the chart about its
reference orientation q̄_k, ``ξ_k = log(q̄_k⁻¹ ⊗ q_k)``; the step k → k+1 maps chart k
into chart k+1 with the linearized chart change

    ξ' = log(q̄_{k+1}⁻¹ ⊗ q̄_k ⊗ exp(ξ)) ≈ ξ'₀ + Jr(ξ'₀)⁻¹ Jr(ξ₀) (ξ − ξ₀)

(about the rollout's state at k+1, ξ₀ taken on the branch continuous with knot k's
coordinate, since ``log`` alone wraps at |ξ| = π; all other entries, including the
body-frame velocities, are chart-independent). Orientation errors are then always small
chart coordinates, so the formulation survives references rotating by more than π
over the horizon (flips). ``chart = "single"`` is the paper's choice: one chart
about the current orientation for every node (breaks past |ξ| = π).

Cost (Table I, terminal V = Q): position (x, y) and z weighed separately (z default
0: the hop height is not the wheels' to control); ξ; the linear-velocity error
weighed in the world frame, ``(v − v_ref)ᵀ W_v (v − v_ref)`` with ``v = R v_body``,
i.e. the body-frame block ``R̄ᵀ W_v R̄`` about the rollout's orientation R̄, with a
separate vertical weight (default 0); ω; wheel torques. Beyond Table I: the wheel rates θ̇
and ℓ̇ (target 0), and the robot's angular momentum about its centre of mass,
``w_H ‖K z[10:20]‖²`` (target 0) with K the centroidal map in the body frame at the measured
state (:meth:`Mpc.momentum_map`). In flight that momentum is conserved, so the term never
competes with attitude control; only the ground changes it, at touchdown and in stance, so
the MPC chooses landing attitudes and rates (and stance torques) that do not pump momentum
into the wheels. Without it, translating at 0.4 m/s wound the wheels up by ≈ 70 rad/s per
hop (the body lands with ω ≈ 0, the stance pivots it at ≈ v/L, and re-uprighting it in flight
stores that in the wheels) until they saturated at 600 rad/s and the robot fell.

Foot. The cable force is not optimized (as in the paper). The low level regulates the
foot between impacts; the model sees it as a known force per node: in flight the
force that holds the current deflection, ``f = k ℓ₀`` (k the spring stiffness, ℓ₀ the
measured deflection in flight, 0 after a lift-off inside the horizon), so the model
does not predict a spurious spring release; in stance 0 (released, the spring
drives the push-off).

Wheel speeds: hard bounds |θ̇_k| ≤ max(wheel_speed_max, |θ̇₀|) per wheel, i.e. relaxed to
the measured speed when that already exceeds the limit, so the bound alone never makes
the QP infeasible at the initial state.

Discretization: ``"expm"`` (default, the paper's). Measured in closed loop on the
benchmark's hopping plant: ``"euler"`` lost attitude (max tilt 51°, 37 of 200 updates
flagged), ``"expm"`` held it within 3°.

Charts, measured (pitch flip 2π in 0.4 s, flight, 55 updates, each new state the
previous plan's knot 1): ``per_node`` executed orientation error to the reference max
0.43 rad, mean 0.20, final 0.03, all QPs solved; ``single`` max 2.99 rad, mean 0.56 (it
loses the reference once that is > π from the current orientation). Default: ``per_node``.

Speed: a rollout that a linearization will follow calls Pinocchio's derivative functions
instead of ``aba``/``constraintDynamics`` (they return v̇ too; ``Rollout.derivatives``), so
each node costs one Pinocchio pass per SQP iteration; the model layer's batched assembly
(``linearize.assemble_nodes``) then builds the chart rows for all nodes at once (their time
is booked under "linearize"). Chart states and chart changes are evaluated for all knots at
once; an impact's configuration is its next knot's, so its chart data are reused. The
rollout inlines the model layer's Lie–Euler step (:func:`service.dynamics.step`) without its
argument checks (tested equal knot by knot); by default (``rollout = "native"``) the same loop
runs in C++ (:mod:`service.native`), which with the derivatives also assembles the chart model
(``linearize.assemble_nodes``, the knots' charts and the impact maps' rows,
``Rollout.chart_model``; tested equal to the Python code): 20-node rollout ≈ 0.10 instead of
0.22 ms with derivatives, 0.04 instead of 0.12 without. The kernel also discretizes that model
over the QP state (``"expm"``: the same exponential per node, ``NativeRollout.discretize``,
0.10 instead of 0.20 ms for 20 nodes). Update p50 2.0–2.2 ms vs 3.0 ms with
``rollout = "python"``. The QP's state is z without the wheel angles (``QP_STATE``, 17 of 20:
nothing depends on them, tested exact), so each node's exponential is 21- instead of
24-dimensional; an impact rewrites only the velocity rows. The QP is solved without its
wheel-rate rows first (:class:`service.qp.ScreenedQpSolver`), and again with them only if the
solution violates one.

Failures are data: a QP that is not ``"solved"`` in the first SQP pass (or a
non-finite rollout) makes :meth:`Mpc.update` return the previous plan shifted in
time with ``flagged = True`` (a zero-input rollout if there is none); a failure in
a later pass keeps the last good pass's inputs (status ``"partial"``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin

from core.params import Robot
from service import chart, dynamics, linearize, native
from service.config import MpcConfig
from service.discretize import discretize, discretize_expm
from service.errors import ServiceError
from service.model import FLIGHT, TOUCHDOWN, RobotModel, quat_xyzw_to_wxyz
from service.native import NativeRollout
from service.qp import QpBuilder, QpProblem, QpSolution, QpSolver, ScreenedQpSolver, solver_settings
from service.reference import ReferenceLike
from service.schedule import Schedule, StateLike, build_schedule

STAGES = ("schedule", "linearize", "discretize", "qp_build", "qp_solve", "rollout")

_STATE_FIELDS = (
    "t",
    "position",
    "quat_wxyz",
    "velocity",
    "angular_velocity_body",
    "wheel_angles",
    "wheel_speeds",
    "foot_deflection",
    "foot_velocity",
)


class MpcError(ServiceError, ValueError):
    """An invalid input to the MPC (a non-finite state); the message names the field."""


#: The QP's state: the chart state z (20) without the wheel angles θ = z[6:9]. The dynamics do
#: not depend on them (axisymmetric wheels: A's θ columns are roundoff, < 1e-11 against entries
#: of 3e4) and nothing weighs or bounds them, so they drop out exactly: 17 states
#: ``[p 0:3, ξ 3:6, ℓ 6, v_lin 7:10, ω 10:13, θ̇ 13:16, ℓ̇ 16]``, a 21- instead of a
#: 24-dimensional exponential per node. The rollouts still integrate θ.
QP_STATE = np.r_[0:6, 9:20]
#: Where θ̇ sits in the QP state (its bounded rows).
QP_WHEEL_RATES = slice(13, 16)

#: Structural nonzeros of a stage weight Q over the QP state: the diagonal of p, ξ, ω, θ̇, ℓ̇,
#: the body-frame velocity block and the rate block ω, θ̇, ℓ̇ of the momentum term (ℓ carries
#: no weight).
Q_MASK = np.zeros((17, 17), dtype=bool)
Q_MASK[np.arange(6), np.arange(6)] = True
Q_MASK[7:10, 7:10] = True
Q_MASK[10:17, 10:17] = True


def _add_rollout_time(stages: dict[str, float], roll: Rollout, elapsed_s: float) -> None:
    """Book a rollout's wall time (s) in ``stages`` (ms): its derivative calls under
    "linearize" (they are the next linearization's Pinocchio pass), the rest under "rollout"."""
    stages["linearize"] += roll.linearize_s * 1e3
    stages["rollout"] += (elapsed_s - roll.linearize_s) * 1e3


def _rows(a: np.ndarray) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(r) for r in np.asarray(a, dtype=float).tolist())


@dataclass
class MpcResult:
    """One MPC update's plan and statistics.

    Per knot (N+1): ``times`` absolute robot times (s), ``modes``, ``positions`` (world,
    m), ``quats_wxyz`` (body → world), ``velocities`` (world, m/s),
    ``angular_velocities_body`` (rad/s). Per interval (N): ``inputs`` wheel torques
    (N·m). ``status``: ``"solved"``, ``"partial"`` (a later SQP pass failed; the last
    good inputs kept), ``"shifted"`` (the previous plan shifted in time) or
    ``"fallback"`` (zero-input rollout: no previous plan). ``flagged`` is True for
    ``"shifted"`` and ``"fallback"``. ``solve_ms`` wall time of the update (ms),
    ``stages_ms`` per stage summed over SQP passes, ``iterations`` OSQP iterations
    summed, residuals of the last QP.
    """

    t: float
    times: np.ndarray
    modes: tuple[str, ...]
    positions: np.ndarray
    quats_wxyz: np.ndarray
    velocities: np.ndarray
    angular_velocities_body: np.ndarray
    inputs: np.ndarray
    status: str
    flagged: bool
    qp_status: str
    iterations: int
    primal_residual: float
    dual_residual: float
    solve_ms: float
    stages_ms: dict[str, float]
    sqp_iterations: int
    deadline: float

    def plan_fields(self) -> dict[str, Any]:
        """Exactly the wire ``Plan`` fields (plain Python floats and tuples)."""
        return {
            "t": float(self.t),
            "times": tuple(float(x) for x in self.times),
            "modes": tuple(self.modes),
            "positions": _rows(self.positions),
            "quats_wxyz": _rows(self.quats_wxyz),
            "velocities": _rows(self.velocities),
            "angular_velocities_body": _rows(self.angular_velocities_body),
            "inputs": _rows(self.inputs),
            "status": self.status,
            "flagged": bool(self.flagged),
            "deadline": float(self.deadline),
        }

    def stats_fields(self) -> dict[str, Any]:
        """The ``MpcStats`` fields this update determines (non-finite residuals → None)."""

        def finite(x: float) -> float | None:
            return float(x) if math.isfinite(x) and x >= 0.0 else None

        return {
            "solve_ms": float(self.solve_ms),
            "stages_ms": {k: float(v) for k, v in self.stages_ms.items()},
            "status": self.status,
            "qp_status": self.qp_status,
            "iterations": int(self.iterations),
            "sqp_iterations": int(self.sqp_iterations),
            "primal_residual": finite(self.primal_residual),
            "dual_residual": finite(self.dual_residual),
            "flagged": bool(self.flagged),
        }


@dataclass
class Rollout:
    """A hybrid rollout: knot states (N+1) and the pre-impact states of impact steps."""

    qs: np.ndarray  # (N+1, nq)
    vs: np.ndarray  # (N+1, nv)
    taus: np.ndarray  # (N, nv) the generalized forces of the steps (wheel torques, foot spring, damper, cable)
    pre: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    derivatives: linearize.NodeDerivatives | None = None  # at knots 0..N−1, if the rollout computed them
    chart_model: linearize.ChartModel | None = None  # the linearization about it, if the rollout assembled it
    linearize_s: float = 0.0  # wall time of that work (s), a part of the linearization

    def finite(self) -> bool:
        return bool(np.isfinite(self.qs).all() and np.isfinite(self.vs).all())


@dataclass
class LinearizationPoint:
    """What one SQP pass linearized (kept for benchmarks and diagnostics)."""

    modes: tuple[str, ...]
    qs: np.ndarray
    vs: np.ndarray
    taus: np.ndarray
    impacts: dict[int, tuple[str, np.ndarray, np.ndarray]]


@dataclass
class Horizon:
    """What one update fixes before the SQP: schedule, initial state (Pinocchio q, v), references
    per knot (positions, world velocities, orientations, body rates), chart bases (N+1, 4),
    cable forces per step (N), wheel-rate bounds (N, 3), the momentum map K (3, 10) at the
    measured state, the rollout-independent parts of the stage cost (``cost_q`` (N, 17, 17),
    ``cost_ref`` (N, 17) over the QP state; see :meth:`Mpc.stage_cost_static`), and the steps k whose charts k
    and k+1 differ (``chart_steps``, empty while the reference orientation is constant)."""

    sched: Schedule
    q0: np.ndarray
    v0: np.ndarray
    pos_ref: np.ndarray
    vel_ref: np.ndarray
    quat_ref: np.ndarray
    omega_ref: np.ndarray
    bases: np.ndarray
    forces: np.ndarray
    wheel_hi: np.ndarray
    momentum_map: np.ndarray
    cost_q: np.ndarray
    cost_ref: np.ndarray
    chart_steps: np.ndarray


class Mpc:
    """The MPC of one robot. ``update(state, reference)`` → :class:`MpcResult`.

    ``config`` may be reassigned between updates (live tuning): weights take effect on
    the next update; a change of horizon, formulation or wheel-speed constraints rebuilds
    the QP layout (and drops the previous plan if the horizon changed); a change of the
    OSQP settings starts a fresh solver.
    """

    def __init__(self, robot: Robot, config: MpcConfig):
        self.robot = robot
        self.rm = RobotModel(robot)
        self.u_max = np.full(3, float(robot.limits.wheel_torque_max))
        self.previous: MpcResult | None = None
        self.last_points: list[LinearizationPoint] = []
        self.last_qp_solutions: list[QpSolution] = []
        self.last_qp_problems: list[QpProblem] = []
        self._config: MpcConfig | None = None
        self._native: NativeRollout | None = None
        self._qp_state = np.ascontiguousarray(QP_STATE, dtype=np.int32)  # for the native discretization
        self._codes: tuple[Schedule, native.ScheduleCodes] | None = None
        self.config = config

    @property
    def config(self) -> MpcConfig:
        """The configuration in use (assignable; see the class docstring)."""
        assert self._config is not None
        return self._config

    @config.setter
    def config(self, config: MpcConfig) -> None:
        old = self._config
        self._config = config
        self.n = config.horizon
        layout = (config.horizon, config.formulation, config.wheel_speed_constraints)
        if old is None or layout != (old.horizon, old.formulation, old.wheel_speed_constraints):
            self.builder = QpBuilder(
                config.formulation,
                self.n,
                len(QP_STATE),
                self.rm.nu,
                wheel_speed_constraints=config.wheel_speed_constraints,
                q_mask=Q_MASK,
                wheel_rates=QP_WHEEL_RATES,
            )
            if old is not None and old.horizon != config.horizon:
                self.previous = None
        if old is None or old.rollout != config.rollout:
            self._native = NativeRollout(self.rm) if config.rollout == "native" else None
        if (
            old is None
            or old.osqp != config.osqp
            or layout != (old.horizon, old.formulation, old.wheel_speed_constraints)
        ):
            settings = solver_settings(config.formulation, config.osqp.settings())
            self.solver: QpSolver | ScreenedQpSolver = ScreenedQpSolver(settings, self.builder.wheel_rows_start)
        w = config.weights
        self._r = np.eye(3) * w.input
        self._w_vel = np.diag([w.velocity, w.velocity, w.velocity_z])
        # the diagonal stage weights of p, ξ, ω, θ̇, ℓ̇ over the QP state (N, 17, 17), the same every update
        diagonal = np.zeros(len(QP_STATE))
        diagonal[0:6] = [w.position, w.position, w.position_z, w.orientation, w.orientation, w.orientation]
        diagonal[10:13] = w.angular_velocity
        diagonal[QP_WHEEL_RATES] = w.wheel_speed
        diagonal[16] = w.foot_velocity
        self._q_diagonal = np.tile(np.diag(diagonal), (self.n, 1, 1))

    # ------------------------------------------------------------------ pieces

    def initial_state(self, state: StateLike) -> tuple[np.ndarray, np.ndarray]:
        """Pinocchio ``(q, v)`` of a measured state (world velocity rotated into the body frame).

        Raises :class:`MpcError` for a non-finite field or a zero quaternion (an invalid
        input, unlike a failed solve).
        """
        values = [np.asarray(getattr(state, name), dtype=float) for name in _STATE_FIELDS]
        if not np.isfinite(np.concatenate([value.ravel() for value in values])).all():
            for name, value in zip(_STATE_FIELDS, values, strict=True):  # name the first bad field
                if not np.all(np.isfinite(value)):
                    raise MpcError(f"Mpc.update: state.{name} = {value.tolist()} is not finite")
        quat = np.asarray(state.quat_wxyz, dtype=float)
        norm = float(np.linalg.norm(quat))
        if norm < 1e-6:
            raise MpcError(f"Mpc.update: state.quat_wxyz = {quat.tolist()} has zero norm")
        quat = quat / norm
        position = np.asarray(state.position, dtype=float)
        wheel_angles = np.asarray(state.wheel_angles, dtype=float)
        q = self.rm.q_from(position, quat, wheel_angles, float(state.foot_deflection))
        v_body = self.rm.rotation(q).T @ np.asarray(state.velocity, dtype=float)
        omega = np.asarray(state.angular_velocity_body, dtype=float)
        wheel_speeds = np.asarray(state.wheel_speeds, dtype=float)
        v = self.rm.v_from(v_body, omega, wheel_speeds, float(state.foot_velocity))
        return q, v

    def foot_forces(self, state: StateLike, sched: Schedule) -> np.ndarray:
        """Cable force per step (N): ``k ℓ₀`` in flight (hold ℓ₀; ℓ₀ = 0 after a lift-off), 0 in stance."""
        k = self.rm.spring_stiffness
        hold = 0.0 if bool(state.contact) else max(float(state.foot_deflection), 0.0)
        f_max = self.robot.foot.cable_force_max
        forces = np.zeros(self.n)
        for i in range(self.n):
            if sched.modes[i] == FLIGHT:
                forces[i] = min(k * hold, f_max)
            if sched.impacts[i] is not None:
                hold = 0.0  # the next flight starts from a lift-off at the hard stop
        return forces

    def momentum_map(self, q: np.ndarray) -> np.ndarray:
        """K (3, 10): the angular momentum about the centre of mass in the body frame (N·m·s) is
        ``K @ z[10:20]`` (Pinocchio's centroidal map at ``q``, rotated into the body frame;
        its linear-velocity columns are zero)."""
        rm = self.rm
        ag = pin.computeCentroidalMap(rm.model, rm.data, q)
        return (rm.rotation(q).T @ ag[3:6])[:, rm.perm]

    def guess_inputs(self, sched: Schedule) -> np.ndarray:
        """The previous plan's inputs, zero-order hold at the new node times (0 past its end)."""
        u = np.zeros((self.n, 3))
        prev = self.previous
        if prev is None:
            return u
        idx = np.searchsorted(prev.times, sched.times[:-1], side="right") - 1
        valid = (idx >= 0) & (idx < len(prev.inputs))
        u[valid] = prev.inputs[idx[valid]]
        return u

    def rollout(
        self,
        q0: np.ndarray,
        v0: np.ndarray,
        inputs: np.ndarray,
        forces: np.ndarray,
        sched: Schedule,
        derivatives: bool = False,
        bases: np.ndarray | None = None,
    ) -> Rollout:
        """Hybrid rollout: one Lie–Euler step per node (:func:`service.dynamics.step`, inlined), the
        scheduled impact maps at boundaries.

        With ``derivatives`` the accelerations come from Pinocchio's derivative calls
        (:func:`service.linearize.store_node_derivatives`, which also return v̇), kept in
        ``Rollout.derivatives`` for the next linearization about this rollout. The native
        kernel given the chart ``bases`` (N+1, 4) also assembles that linearization
        (``Rollout.chart_model``; the Python rollout leaves it to :meth:`affine_model`)."""
        rm = self.rm
        n = self.n
        if self._native is not None:
            return self._rollout_native(q0, v0, inputs, forces, sched, derivatives, bases)
        qs = np.empty((n + 1, rm.nq))
        vs = np.empty((n + 1, rm.nv))
        qs[0], vs[0] = q0, v0
        taus = np.zeros((n, rm.nv))
        taus[:, rm.wheel_v] = inputs
        derivs = linearize.NodeDerivatives.empty(n, rm.nv) if derivatives else None
        out = Rollout(qs, vs, taus, derivatives=derivs)
        store, perf_counter = linearize.store_node_derivatives, time.perf_counter
        # dynamics.step inlined (same operations, no per-step lookups or checks; v⁺ computed into ``vs``)
        model, data = rm.model, rm.data
        cmodels, cdatas, prox = rm.contact_models, rm.contact_datas, rm.prox_settings
        foot_q, foot_v = int(rm.foot_q), int(rm.foot_v)
        stiffness, damping = rm.spring_stiffness, rm.spring_damping
        aba, constraint_dynamics, integrate, multiply = pin.aba, pin.constraintDynamics, pin.integrate, np.multiply
        q, v = q0, v0
        steps = zip(sched.modes[:n], forces.tolist(), sched.dts.tolist(), sched.impacts, strict=True)
        for k, (mode, force, dt, impact) in enumerate(steps):
            tau = taus[k]
            tau[foot_v] = -stiffness * q[foot_q] - damping * v[foot_v] + force
            if derivs is not None:
                tic = perf_counter()
                a = store(rm, mode, q, v, tau, derivs, k)
                out.linearize_s += perf_counter() - tic
            elif mode == FLIGHT:
                a = aba(model, data, q, v, tau)
            else:
                a = constraint_dynamics(model, data, q, v, tau, cmodels, cdatas, prox)
            v_next = vs[k + 1]
            multiply(a, dt, out=v_next)
            v_next += v
            dv = v_next * dt
            q_next = integrate(model, q, dv)
            # p⁺ = p + R(q) dv_lin with R(q) w = w + 2 s (u × w) + 2 u × (u × w), q = (u, s)
            px, py, pz, x, y, z, w = q[0:7].tolist()
            a, b, c = dv[0:3].tolist()
            tx, ty, tz = 2.0 * (y * c - z * b), 2.0 * (z * a - x * c), 2.0 * (x * b - y * a)
            q_next[0:3] = (
                px + (a + w * tx + (y * tz - z * ty)),
                py + (b + w * ty + (z * tx - x * tz)),
                pz + (c + w * tz + (x * ty - y * tx)),
            )
            q, v = q_next, v_next
            if impact is not None:
                q[foot_q] = max(q[foot_q], 0.0)
                out.pre[k] = (q.copy(), v.copy())
                vs[k + 1] = dynamics.touchdown(rm, q, v) if impact == TOUCHDOWN else dynamics.liftoff(rm, q, v)
            qs[k + 1] = q
        return out

    def _rollout_native(
        self,
        q0: np.ndarray,
        v0: np.ndarray,
        inputs: np.ndarray,
        forces: np.ndarray,
        sched: Schedule,
        derivatives: bool,
        bases: np.ndarray | None,
    ) -> Rollout:
        """:meth:`rollout` by the compiled kernel (:mod:`service.native`; the same steps)."""
        assert self._native is not None
        codes = self._codes
        if codes is None or codes[0] is not sched:
            codes = self._codes = (sched, native.ScheduleCodes(sched.modes[: self.n], sched.impacts))
        arr = self._native.run(q0, v0, inputs, forces, sched.dts, codes[1], derivatives, bases if derivatives else None)
        out = Rollout(
            arr.qs,
            arr.vs,
            arr.taus,
            derivatives=arr.derivatives,
            chart_model=arr.chart_model,
            linearize_s=arr.linearize_s,
        )
        for k in codes[1].impact_steps:
            out.pre[k] = (arr.pre_q[k], arr.pre_v[k])
        return out

    def bases(self, state_quat: np.ndarray, ref_quats: np.ndarray) -> np.ndarray:
        """Chart base per knot (N+1, 4): the reference orientations, or the current one for ``"single"``."""
        if self.config.chart == "single":
            return state_quat[None].repeat(self.n + 1, axis=0)
        return ref_quats

    # ------------------------------------------------------------------ update

    def prepare(self, state: StateLike, reference: ReferenceLike) -> Horizon:
        """Schedule, initial state, references, chart bases, foot forces and wheel bounds of one update."""
        n = self.n
        sched = build_schedule(state, self.robot, self.config.schedule, n)
        q0, v0 = self.initial_state(state)
        pos_ref, vel_ref, quat_ref = reference.sample(sched.times)
        quat_ref = np.asarray(quat_ref, dtype=float)
        wheel_bound = np.maximum(float(self.robot.limits.wheel_speed_max), np.abs(v0[self.rm.wheel_v]))
        pos_ref = np.asarray(pos_ref, dtype=float)
        if (quat_ref == quat_ref[0]).all():  # a constant orientation (hold, setpoints): ω_ref = 0
            quat_ref = (quat_ref[:1] / np.linalg.norm(quat_ref[0])).repeat(n + 1, axis=0)
            omega_ref = np.zeros((n + 1, 3))
        else:
            quat_ref = _continuous(quat_ref)
            omega_ref = _body_rates(quat_ref, sched.dts)
        bases = self.bases(quat_xyzw_to_wxyz(q0[3:7]), quat_ref)
        momentum_map = self.momentum_map(q0)
        cost_q, cost_ref = self.stage_cost_static(pos_ref, quat_ref, omega_ref, bases, momentum_map)
        return Horizon(
            sched=sched,
            q0=q0,
            v0=v0,
            pos_ref=pos_ref,
            vel_ref=np.asarray(vel_ref, dtype=float),
            quat_ref=quat_ref,
            omega_ref=omega_ref,
            bases=bases,
            forces=self.foot_forces(state, sched),
            wheel_hi=wheel_bound[None].repeat(n, axis=0),
            momentum_map=momentum_map,
            cost_q=cost_q,
            cost_ref=cost_ref,
            chart_steps=np.flatnonzero((bases[:-1] != bases[1:]).any(axis=1)),
        )

    def affine_model(
        self, h: Horizon, roll: Rollout, inputs: np.ndarray, stages: dict[str, float] | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, LinearizationPoint]:
        """The QP's dynamics about a rollout: ``x_{k+1} = Ad_k x_k + Bd_k u_k + cd_k`` over the QP
        state ``x_k = z_k[QP_STATE]`` in chart k, impacts and chart changes folded in; also the
        knots' QP states (N+1, 17) and R(q) of the rollout's knots."""
        tic = time.perf_counter()
        A, B, f, z0s, rots, point = self._linearize(roll, h.sched, h.bases)
        keep = QP_STATE
        x0s = z0s[:, keep]
        toc = time.perf_counter()
        method = self.config.discretization
        if self._native is not None and roll.chart_model is not None and method == "expm":
            Ad, Bd, cd = self._native.discretize(roll.chart_model, inputs, h.sched.dts, self._qp_state)
        else:
            A, B, f = A[:, keep[:, None], keep], B[:, keep], f[:, keep]
            if method == "expm":
                Ad, Bd, cd = discretize_expm(A, B, f, x0s[: self.n], inputs, h.sched.dts)
            else:
                Ad, Bd, cd = discretize(A, B, f, x0s[: self.n], inputs, h.sched.dts, method=method)
        self._compose_impacts_and_charts(Ad, Bd, cd, roll, point, z0s, rots, h.bases, h.chart_steps)
        if stages is not None:
            stages["linearize"] += (toc - tic) * 1e3
            stages["discretize"] += (time.perf_counter() - toc) * 1e3
        return Ad, Bd, cd, x0s, rots, point

    def update(self, state: StateLike, reference: ReferenceLike) -> MpcResult:
        """One MPC update (see the module docstring); never raises on a failed solve."""
        t_start = time.perf_counter()
        stages = dict.fromkeys(STAGES, 0.0)
        cfg = self.config
        t0 = float(state.t)

        tic = time.perf_counter()
        h = self.prepare(state, reference)
        sched = h.sched
        inputs = self.guess_inputs(sched)
        stages["schedule"] += (time.perf_counter() - tic) * 1e3

        tic = time.perf_counter()
        roll = self.rollout(h.q0, h.v0, inputs, h.forces, sched, cfg.sqp_iterations > 0, h.bases)
        _add_rollout_time(stages, roll, time.perf_counter() - tic)

        status = "solved"
        qp_status = ""
        iterations = 0
        residuals = (math.nan, math.nan)
        good_passes = 0
        self.last_points = []
        self.last_qp_solutions = []
        self.last_qp_problems = []
        for sqp_pass in range(cfg.sqp_iterations):
            if not roll.finite():
                qp_status = "rollout non-finite"
                break
            Ad, Bd, cd, z0s, rots, point = self.affine_model(h, roll, inputs, stages)
            self.last_points.append(point)

            tic = time.perf_counter()
            Q, z_ref = self._cost(rots, h)
            prob = self.builder.build(z0s[0], Ad, Bd, cd, Q, z_ref, self._r, self.u_max, -h.wheel_hi, h.wheel_hi)
            x0 = self.builder.primal_guess(inputs, z0s[1:])
            stages["qp_build"] += (time.perf_counter() - tic) * 1e3

            tic = time.perf_counter()
            self.last_qp_problems.append(prob)
            sol = self.solver.solve(prob, x0=x0)
            stages["qp_solve"] += (time.perf_counter() - tic) * 1e3
            self.last_qp_solutions.append(sol)
            qp_status = sol.status
            iterations += sol.iterations
            residuals = (sol.primal_residual, sol.dual_residual)
            if not sol.ok:
                break
            candidate = np.minimum(np.maximum(self.builder.inputs(sol.x), -self.u_max), self.u_max)

            tic = time.perf_counter()
            last_pass = sqp_pass == cfg.sqp_iterations - 1
            new_roll = self.rollout(h.q0, h.v0, candidate, h.forces, sched, not last_pass, h.bases)
            _add_rollout_time(stages, new_roll, time.perf_counter() - tic)
            if not new_roll.finite():
                qp_status = "rollout non-finite"
                break
            inputs, roll = candidate, new_roll
            good_passes += 1

        if good_passes == 0:
            result = self._fallback(state, h, qp_status, iterations, residuals, stages)
        else:
            if good_passes < cfg.sqp_iterations:
                status = "partial"
            result = self._result(t0, sched, roll, inputs, status, False, qp_status, iterations, residuals, stages)
        result.solve_ms = (time.perf_counter() - t_start) * 1e3
        self.previous = result
        return result

    # ------------------------------------------------------------------ SQP internals

    def charts(self, qs: np.ndarray, vs: np.ndarray, bases: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Chart states z (n, 20) of stacked Pinocchio states about stacked bases, and R(q) (n, 3, 3)."""
        rm = self.rm
        z = np.empty((len(qs), rm.nz))
        z[:, 0:3] = qs[:, 0:3]
        z[:, 3:6] = chart.chart_xi_batch(qs[:, 3:7], bases)
        z[:, 6:9] = np.arctan2(qs[:, rm.wheel_q + 1], qs[:, rm.wheel_q])
        z[:, 9] = qs[:, rm.foot_q]
        z[:, 10:20] = vs[:, rm.perm]
        return z, chart.rotation_batch(qs[:, 3:7])

    def _linearize(
        self, roll: Rollout, sched: Schedule, bases: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, LinearizationPoint]:
        """Linearize the N steps about the rollout (model layer, batched); z0 and R(q) for all N+1 knots."""
        rm, n = self.rm, self.n
        modes = sched.modes[:n]
        taus = roll.taus
        impacts = {k: (str(sched.impacts[k]), qv[0], qv[1]) for k, qv in roll.pre.items()}
        point = LinearizationPoint(sched.modes, roll.qs, roll.vs, taus, impacts)  # a rollout is never modified
        model = roll.chart_model
        if model is not None:  # assembled by the native rollout
            return model.A, model.B, model.f, model.z, model.rot, point
        z0s, rots = self.charts(roll.qs, roll.vs, bases)
        if roll.derivatives is not None:
            A, B, f = linearize.assemble_nodes(rm, roll.vs[:n], z0s[:n, 3:6], rots[:n], roll.derivatives)
        else:
            A, B, f = linearize.linearize_nodes(rm, modes, roll.qs[:n], roll.vs[:n], taus, z0s[:n, 3:6], rots[:n])
        return A, B, f, z0s, rots, point

    def _compose_impacts_and_charts(
        self,
        Ad: np.ndarray,
        Bd: np.ndarray,
        cd: np.ndarray,
        roll: Rollout,
        point: LinearizationPoint,
        z0s: np.ndarray,
        rots: np.ndarray,
        bases: np.ndarray,
        sel: np.ndarray,
    ) -> None:
        """Fold the impact maps and the chart changes k → k+1 (at the steps ``sel`` whose two
        charts differ) into the QP-state model (Ad, Bd, cd), in place (``z0s``, ``rots``: the
        knots' full chart states and rotations)."""
        rm = self.rm
        if point.impacts:
            steps = list(point.impacts)
            q_pre = np.array([point.impacts[k][1] for k in steps])
            v_pre = np.array([point.impacts[k][2] for k in steps])
            done = roll.chart_model.impacts if roll.chart_model is not None else None
            if done is not None:  # the native rollout computed them
                rows, v_plus, z_config = done.rows[steps], done.v_plus[steps], done.z_config[steps]
            else:
                kinds = [point.impacts[k][0] for k in steps]
                if sel.size == 0:  # one chart: an impact at step k has knot k+1's configuration
                    after = np.array(steps) + 1
                    z_config, rot = z0s[after, 0:10], rots[after]
                else:
                    z_config, rot = linearize.impact_configurations(rm, q_pre, bases[steps])
                rows, v_plus = linearize.impact_velocity_rows(rm, kinds, q_pre, v_pre, z_config, rot)
            # x⁺ = x_pre + J (x − x_pre) with J = [I; rows]: only the velocity rows 7:17 change
            jv = rows[:, :, QP_STATE]
            x_pre = np.empty((len(steps), len(QP_STATE)))
            x_pre[:, 0:7] = z_config[:, QP_STATE[:7]]
            x_pre[:, 7:17] = v_pre[:, rm.perm]
            Ad[steps, 7:17] = jv @ Ad[steps]
            Bd[steps, 7:17] = jv @ Bd[steps]
            cd[steps, 7:17] = np.matvec(jv, cd[steps] - x_pre) + v_plus
        if self.config.chart == "single" or sel.size == 0:
            return
        # knot k+1 in chart k, on the branch continuous with knot k's coordinate z0s[k] (the
        # linear model's prediction is continuous; log alone wraps at |ξ| = π)
        xi_a = _nearest_branch(chart.chart_xi_batch(roll.qs[sel + 1, 3:7], bases[sel]), z0s[sel, 3:6])
        xi_b = z0s[sel + 1, 3:6]  # knot k+1 in its own chart
        jinv_b, _ = chart.dexp_inv_and_derivative(xi_b, np.zeros_like(xi_b))
        T = jinv_b @ np.array([pin.Jexp3(x) for x in xi_a])
        Ad[sel, 3:6] = T @ Ad[sel, 3:6]
        Bd[sel, 3:6] = T @ Bd[sel, 3:6]
        cd[sel, 3:6] = np.matvec(T, cd[sel, 3:6] - xi_a) + xi_b

    def stage_cost_static(
        self, pos_ref: np.ndarray, quat_ref: np.ndarray, omega_ref: np.ndarray, bases: np.ndarray, k: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The parts of the stage weights Q (N, 17, 17) and targets (N, 17) over the QP state of
        knots 1..N that do not depend on the rollout (all but the linear-velocity block), once
        per update."""
        n = self.n
        w = self.config.weights
        Q = self._q_diagonal.copy()
        z_ref = np.zeros((n, len(QP_STATE)))
        if self.config.chart == "single":
            z_ref[:, 3:6] = chart.chart_xi_batch(quat_ref[1:, [1, 2, 3, 0]], bases[1:])
        z_ref[:, 0:3] = pos_ref[1:]
        z_ref[:, 10:13] = omega_ref[1:]
        if w.angular_momentum > 0.0:
            self._add_momentum_cost(Q, z_ref, k[:, 3:], w.angular_momentum)
        return Q, z_ref

    def _cost(self, rots: np.ndarray, h: Horizon) -> tuple[np.ndarray, np.ndarray]:
        """Stage weights Q (N, 17, 17) and targets (N, 17) over the QP state for knots 1..N
        (``rots``: R(q̄_k) of the rollout): the update's static parts plus the world-frame
        velocity block about the rollout."""
        Q = h.cost_q.copy()
        z_ref = h.cost_ref.copy()
        r = rots[1:]
        rt = r.transpose(0, 2, 1)
        Q[:, 7:10, 7:10] = rt @ self._w_vel @ r
        z_ref[:, 7:10] = np.matvec(rt, h.vel_ref[1:])
        return Q, z_ref

    @staticmethod
    def _add_momentum_cost(Q: np.ndarray, z_ref: np.ndarray, k: np.ndarray, weight: float) -> None:
        """Add ``weight ‖K z[13:20]‖²`` (angular momentum about the CoM, target 0; the QP state's
        rates ω, θ̇, ℓ̇ at 10:17) to the stage costs, in place. The QP takes one target per knot,
        so the velocity block's target becomes r' with ``(Q_b + Q_H) r' = Q_b r`` (Q_b the
        block without the momentum term, Q_H = weight KᵀK):
        ``(z − r')ᵀ(Q_b + Q_H)(z − r') = (z − r)ᵀ Q_b (z − r) + weight ‖K z‖² + const``
        (exact: the range of Q_b lies in that of Q_b + Q_H). Only knots with a nonzero target
        (flips: ω_ref ≠ 0) need the solve."""
        qh = weight * (k.T @ k)
        qb = Q[:, 10:17, 10:17].copy()
        Q[:, 10:17, 10:17] += qh
        rv = z_ref[:, 10:17]
        moving = np.flatnonzero((rv != 0.0).any(axis=1))
        if moving.size:
            rhs = np.matvec(qb[moving], rv[moving])
            z_ref[moving, 10:17] = np.matvec(np.linalg.pinv(Q[moving, 10:17, 10:17]), rhs)

    # ------------------------------------------------------------------ results

    def _result(
        self,
        t0: float,
        sched: Schedule,
        roll: Rollout,
        inputs: np.ndarray,
        status: str,
        flagged: bool,
        qp_status: str,
        iterations: int,
        residuals: tuple[float, float],
        stages: dict[str, float],
    ) -> MpcResult:
        quats = roll.qs[:, [6, 3, 4, 5]].copy()
        velocities = np.matvec(chart.rotation_batch(roll.qs[:, 3:7]), roll.vs[:, 0:3])
        return MpcResult(
            t=t0,
            times=sched.times.copy(),
            modes=sched.modes,
            positions=roll.qs[:, 0:3].copy(),
            quats_wxyz=quats,
            velocities=velocities,
            angular_velocities_body=roll.vs[:, 3:6].copy(),
            inputs=np.asarray(inputs, dtype=float).copy(),
            status=status,
            flagged=flagged,
            qp_status=qp_status,
            iterations=iterations,
            primal_residual=residuals[0],
            dual_residual=residuals[1],
            solve_ms=0.0,
            stages_ms=stages,
            sqp_iterations=self.config.sqp_iterations,
            deadline=t0 + self.config.deadline_s,
        )

    def _fallback(
        self,
        state: StateLike,
        h: Horizon,
        qp_status: str,
        iterations: int,
        residuals: tuple[float, float],
        stages: dict[str, float],
    ) -> MpcResult:
        """The previous plan shifted to start at the state's time, or a zero-input rollout."""
        t0 = float(state.t)
        prev = self.previous
        if prev is not None and np.all(np.isfinite(prev.positions)):
            shifted = shift_plan(prev, t0)
            shifted.qp_status = qp_status
            shifted.iterations = iterations
            shifted.primal_residual, shifted.dual_residual = residuals
            shifted.stages_ms = stages
            shifted.deadline = t0 + self.config.deadline_s
            return shifted
        zeros = np.zeros((self.n, 3))
        roll = self.rollout(h.q0, h.v0, zeros, h.forces, h.sched)
        if not roll.finite():
            roll = Rollout(
                np.tile(h.q0, (self.n + 1, 1)), np.zeros((self.n + 1, self.rm.nv)), np.zeros((self.n, self.rm.nv))
            )
        return self._result(t0, h.sched, roll, zeros, "fallback", True, qp_status, iterations, residuals, stages)


def shift_plan(prev: MpcResult, t: float) -> MpcResult:
    """``prev`` advanced to time ``t``: knots before the interval containing t dropped, the
    end padded by repeating the last knot (at the last step length) with zero inputs;
    ``status = "shifted"``, ``flagged = True``."""
    n = len(prev.inputs)
    i0 = int(np.clip(np.searchsorted(prev.times, t, side="right") - 1, 0, n))
    keep = n + 1 - i0
    last_dt = float(prev.times[-1] - prev.times[-2]) if n >= 1 else 0.01
    times = np.concatenate([prev.times[i0:], prev.times[-1] + last_dt * np.arange(1, i0 + 1)])

    def pad(a: np.ndarray) -> np.ndarray:
        return np.concatenate([a[i0:], np.repeat(a[-1:], n + 1 - keep, axis=0)])

    modes = tuple(prev.modes[i0:]) + (prev.modes[-1],) * i0
    inputs = np.concatenate([prev.inputs[i0:], np.zeros((i0, 3))])
    return MpcResult(
        t=t,
        times=times,
        modes=modes,
        positions=pad(prev.positions),
        quats_wxyz=pad(prev.quats_wxyz),
        velocities=pad(prev.velocities),
        angular_velocities_body=pad(prev.angular_velocities_body),
        inputs=inputs,
        status="shifted",
        flagged=True,
        qp_status=prev.qp_status,
        iterations=0,
        primal_residual=math.nan,
        dual_residual=math.nan,
        solve_ms=0.0,
        stages_ms=dict(prev.stages_ms),
        sqp_iterations=prev.sqp_iterations,
        deadline=prev.deadline,
    )


def _continuous(quats: np.ndarray) -> np.ndarray:
    """Unit quaternions with signs flipped so consecutive ones lie in the same hemisphere (q ≡ −q)."""
    out = quats / np.linalg.norm(quats, axis=1, keepdims=True)
    flips = np.einsum("ij,ij->i", out[1:], out[:-1]) < 0.0
    sign = np.concatenate(([1.0], np.cumprod(np.where(flips, -1.0, 1.0))))
    return out * sign[:, None]


def _nearest_branch(xi: np.ndarray, near: np.ndarray) -> np.ndarray:
    """Per row, the rotation vector of the same rotation as ``xi`` (|ξ| ≤ π) closest to ``near``:
    ``ξ`` itself or ``ξ (1 − 2π/|ξ|)`` (the other way round, angle 2π − |ξ|)."""
    angle = np.linalg.norm(xi, axis=1, keepdims=True)
    alt = xi * (1.0 - 2.0 * np.pi / np.where(angle > 0.0, angle, 1.0))
    use_alt = np.linalg.norm(alt - near, axis=1) < np.linalg.norm(xi - near, axis=1)
    return np.where(use_alt[:, None] & (angle > 0.0), alt, xi)


def _body_rates(quats: np.ndarray, dts: np.ndarray) -> np.ndarray:
    """Body angular velocity per knot (N+1, 3): ``log(q_k⁻¹ ⊗ q_{k+1}) / Δt_k``; the last repeats."""
    out = np.empty((len(quats), 3))
    out[:-1] = chart.chart_xi_batch(quats[1:, [1, 2, 3, 0]], quats[:-1]) / dts[:, None]
    out[-1] = out[-2]
    return out
