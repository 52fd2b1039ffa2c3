r"""The geometric hybrid MPC (paper Sect. III): schedule → SQP over the QP (14) → plan.

One :meth:`Mpc.update` from a measured state and a reference:

1. **schedule** (:mod:`service.schedule`): node times, modes and impacts from the
   ballistic time to touchdown / the spring phase to lift-off;
2. **initial guess**: the previous plan's inputs sampled (zero-order hold) at the new
   node times (zeros past its end, or everywhere on the first update);
3. **SQP** (``sqp_iterations`` passes): nonlinear rollout of the hybrid model with the
   current inputs (one Lie–Euler step per node, the scheduled impact maps at node
   boundaries) → linearize every node (``linearize_mode``) and impact
   (``linearize_impact``) in the node's chart → batched discretization → QP → the
   QP's inputs (a full step) become the current inputs;
4. **final rollout** of the last inputs: the planned states.

Charts. ``chart = "per_node"``: node k's state is written in the chart about its
reference orientation q̄_k, ``ξ_k = log(q̄_k⁻¹ ⊗ q_k)``; the step k → k+1 maps chart k
into chart k+1 with the linearized chart change

    ξ' = log(q̄_{k+1}⁻¹ ⊗ q̄_k ⊗ exp(ξ)) ≈ ξ'₀ + Jr(ξ'₀)⁻¹ Jr(ξ₀) (ξ − ξ₀)

(about the rollout's state at k+1; all other entries, including the body-frame
velocities, are chart-independent). Orientation errors are then always small
chart coordinates, so the formulation survives references rotating by more than π
over the horizon (flips). ``chart = "single"`` is the paper's choice: one chart
about the current orientation for every node (breaks past |ξ| = π).

Cost (Table I, terminal V = Q): position (x, y) and z weighed separately (z default
0: the hop height is not the wheels' to control); ξ; the linear-velocity error
weighed in the world frame, ``(v − v_ref)ᵀ W_v (v − v_ref)`` with ``v = R v_body``,
i.e. the body-frame block ``R̄ᵀ W_v R̄`` about the rollout's orientation R̄, with a
separate vertical weight (default 0); ω; wheel torques.

Foot. The cable force is not optimized (as in the paper). The low level regulates the
foot between impacts; the model sees it as a known force per node: in flight the
force that holds the current deflection, ``f = k ℓ₀`` (k the spring stiffness, ℓ₀ the
measured deflection in flight, 0 after a lift-off inside the horizon), so the model
does not predict a spurious spring release; in stance 0 (released, the spring
drives the push-off).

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
from service import chart, dynamics, linearize
from service.config import MpcConfig
from service.discretize import discretize
from service.model import FLIGHT, TOUCHDOWN, RobotModel, quat_xyzw_to_wxyz
from service.qp import QpBuilder, QpSolution, QpSolver
from service.reference import ReferenceLike
from service.schedule import Schedule, StateLike, build_schedule

STAGES = ("schedule", "linearize", "discretize", "qp_build", "qp_solve", "rollout")

#: Structural nonzeros of a stage weight Q: the diagonal and the body-frame velocity block.
Q_MASK = np.eye(20, dtype=bool)
Q_MASK[10:13, 10:13] = True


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
    pre: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    def finite(self) -> bool:
        return bool(np.all(np.isfinite(self.qs)) and np.all(np.isfinite(self.vs)))


@dataclass
class LinearizationPoint:
    """What one SQP pass linearized (kept for benchmarks and diagnostics)."""

    modes: tuple[str, ...]
    qs: np.ndarray
    vs: np.ndarray
    taus: np.ndarray
    impacts: dict[int, tuple[str, np.ndarray, np.ndarray]]


class Mpc:
    """The MPC of one robot. ``update(state, reference)`` → :class:`MpcResult`."""

    def __init__(self, robot: Robot, config: MpcConfig):
        self.robot = robot
        self.config = config
        self.rm = RobotModel(robot)
        self.n = config.horizon
        self.builder = QpBuilder(
            config.formulation,
            self.n,
            self.rm.nz,
            self.rm.nu,
            wheel_speed_constraints=config.wheel_speed_constraints,
            q_mask=Q_MASK,
        )
        self.solver = QpSolver(config.osqp.settings())
        self.u_max = np.full(3, float(robot.limits.wheel_torque_max))
        self.previous: MpcResult | None = None
        self.last_points: list[LinearizationPoint] = []
        self.last_qp_solutions: list[QpSolution] = []
        w = config.weights
        self._r = np.eye(3) * w.input
        self._w_pos = np.array([w.position, w.position, w.position_z])
        self._w_vel = np.diag([w.velocity, w.velocity, w.velocity_z])

    # ------------------------------------------------------------------ pieces

    def initial_state(self, state: StateLike) -> tuple[np.ndarray, np.ndarray]:
        """Pinocchio ``(q, v)`` of a measured state (world velocity rotated into the body frame)."""
        quat = np.asarray(state.quat_wxyz, dtype=float)
        quat = quat / np.linalg.norm(quat)
        q = self.rm.q_from(state.position, quat, state.wheel_angles, float(state.foot_deflection))
        v_body = self.rm.rotation(q).T @ np.asarray(state.velocity, dtype=float)
        v = self.rm.v_from(v_body, state.angular_velocity_body, state.wheel_speeds, float(state.foot_velocity))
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

    def step(
        self, mode: str, q: np.ndarray, v: np.ndarray, u: np.ndarray, foot_force_n: float, dt: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """:func:`service.dynamics.step` without its argument checks (the rollout's inner loop).

        Semi-implicit Lie–Euler: ``v⁺ = v + a(q, v, τ) dt``, ``q⁺ = q ⊕ v⁺ dt`` with the
        position advanced in the world frame, ``p⁺ = p + R(q) v_lin⁺ dt`` (tests check
        equality with the model layer's step).
        """
        rm = self.rm
        tau = np.zeros(rm.nv)
        tau[rm.wheel_v] = u
        tau[rm.foot_v] = -rm.spring_stiffness * q[rm.foot_q] - rm.spring_damping * v[rm.foot_v] + foot_force_n
        if mode == FLIGHT:
            a = pin.aba(rm.model, rm.data, q, v, tau)
        else:
            a = pin.constraintDynamics(
                rm.model, rm.data, q, v, tau, rm.contact_models, rm.contact_datas, rm.prox_settings
            )
        v_next = v + a * dt
        q_next = pin.integrate(rm.model, q, v_next * dt)
        q_next[0:3] = q[0:3] + rm.rotation(q) @ v_next[0:3] * dt
        return q_next, v_next

    def rollout(
        self, q0: np.ndarray, v0: np.ndarray, inputs: np.ndarray, forces: np.ndarray, sched: Schedule
    ) -> Rollout:
        """Hybrid rollout: one Lie–Euler step per node, the scheduled impact maps at boundaries."""
        rm = self.rm
        qs = np.empty((self.n + 1, rm.nq))
        vs = np.empty((self.n + 1, rm.nv))
        qs[0], vs[0] = q0, v0
        out = Rollout(qs, vs)
        q, v = q0, v0
        for k in range(self.n):
            q, v = self.step(sched.modes[k], q, v, inputs[k], float(forces[k]), float(sched.dts[k]))
            impact = sched.impacts[k]
            if impact is not None:
                q[rm.foot_q] = max(q[rm.foot_q], 0.0)
                out.pre[k] = (q.copy(), v.copy())
                v = dynamics.touchdown(rm, q, v) if impact == TOUCHDOWN else dynamics.liftoff(rm, q, v)
            qs[k + 1], vs[k + 1] = q, v
        return out

    def bases(self, state_quat: np.ndarray, ref_quats: np.ndarray) -> np.ndarray:
        """Chart base per knot (N+1, 4): the reference orientations, or the current one for ``"single"``."""
        if self.config.chart == "single":
            return np.tile(state_quat, (self.n + 1, 1))
        return ref_quats

    # ------------------------------------------------------------------ update

    def update(self, state: StateLike, reference: ReferenceLike) -> MpcResult:
        """One MPC update (see the module docstring); never raises on a failed solve."""
        t_start = time.perf_counter()
        stages = dict.fromkeys(STAGES, 0.0)
        cfg = self.config
        n, nz = self.n, self.rm.nz
        t0 = float(state.t)

        tic = time.perf_counter()
        sched = build_schedule(state, self.robot, cfg.schedule, n)
        q0, v0 = self.initial_state(state)
        pos_ref, vel_ref, quat_ref = reference.sample(sched.times)
        quat_ref = _continuous(np.asarray(quat_ref, dtype=float))
        bases = self.bases(quat_xyzw_to_wxyz(q0[3:7]), quat_ref)
        omega_ref = _body_rates(quat_ref, sched.dts)
        forces = self.foot_forces(state, sched)
        inputs = self.guess_inputs(sched)
        wheel_bound = np.maximum(float(self.robot.limits.wheel_speed_max), np.abs(v0[self.rm.wheel_v]))
        wheel_hi = np.tile(wheel_bound, (n, 1))
        stages["schedule"] += (time.perf_counter() - tic) * 1e3

        tic = time.perf_counter()
        roll = self.rollout(q0, v0, inputs, forces, sched)
        stages["rollout"] += (time.perf_counter() - tic) * 1e3

        status = "solved"
        qp_status = ""
        iterations = 0
        residuals = (math.nan, math.nan)
        good_passes = 0
        self.last_points = []
        self.last_qp_solutions = []
        for _ in range(cfg.sqp_iterations):
            if not roll.finite():
                qp_status = "rollout non-finite"
                break
            tic = time.perf_counter()
            A, B, f, z0s, rots, point = self._linearize(roll, inputs, forces, sched, bases)
            self.last_points.append(point)
            stages["linearize"] += (time.perf_counter() - tic) * 1e3

            tic = time.perf_counter()
            Ad, Bd, cd = discretize(A, B, f, z0s[:n], inputs, sched.dts, method=cfg.discretization)
            self._compose_impacts_and_charts(Ad, Bd, cd, roll, point, z0s, bases)
            stages["discretize"] += (time.perf_counter() - tic) * 1e3

            tic = time.perf_counter()
            Q, z_ref = self._cost(rots, pos_ref, vel_ref, quat_ref, omega_ref, bases)
            prob = self.builder.build(z0s[0], Ad, Bd, cd, Q, z_ref, self._r, self.u_max, -wheel_hi, wheel_hi)
            x0 = self.builder.primal_guess(inputs, z0s[1:])
            stages["qp_build"] += (time.perf_counter() - tic) * 1e3

            tic = time.perf_counter()
            sol = self.solver.solve(prob, x0=x0)
            stages["qp_solve"] += (time.perf_counter() - tic) * 1e3
            self.last_qp_solutions.append(sol)
            qp_status = sol.status
            iterations += sol.iterations
            residuals = (sol.primal_residual, sol.dual_residual)
            if not sol.ok:
                break
            candidate = np.clip(self.builder.inputs(sol.x), -self.u_max, self.u_max)

            tic = time.perf_counter()
            new_roll = self.rollout(q0, v0, candidate, forces, sched)
            stages["rollout"] += (time.perf_counter() - tic) * 1e3
            if not new_roll.finite():
                qp_status = "rollout non-finite"
                break
            inputs, roll = candidate, new_roll
            good_passes += 1

        if good_passes == 0:
            result = self._fallback(state, sched, q0, v0, forces, qp_status, iterations, residuals, stages)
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
        quat = qs[:, [6, 3, 4, 5]]
        z = np.empty((len(qs), rm.nz))
        z[:, 0:3] = qs[:, 0:3]
        z[:, 3:6] = _quat_log_b(_quat_mul_b(_conj_b(bases), quat))
        z[:, 6:9] = np.arctan2(qs[:, rm.wheel_q + 1], qs[:, rm.wheel_q])
        z[:, 9] = qs[:, rm.foot_q]
        z[:, 10:20] = vs[:, rm.perm]
        return z, _rotation_b(quat)

    def linearize_nodes(
        self,
        modes: tuple[str, ...],
        qs: np.ndarray,
        vs: np.ndarray,
        inputs: np.ndarray,
        forces: np.ndarray,
        bases: np.ndarray,
        charts: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``linearize_mode`` for n nodes at once: (A (n,20,20), B (n,20,3), f (n,20), z0 (n,20), τ (n,nv)).

        Same math as :func:`service.linearize.linearize_mode` (tests check equality):
        the Pinocchio derivative calls per node, the chart and kinematic rows stacked.
        """
        rm = self.rm
        n = len(modes)
        nv = rm.nv
        taus = np.zeros((n, nv))
        taus[:, rm.wheel_v] = inputs
        taus[:, rm.foot_v] = -rm.spring_stiffness * qs[:, rm.foot_q] - rm.spring_damping * vs[:, rm.foot_v] + forces
        acc = np.empty((n, nv))
        dq = np.empty((n, nv, nv))
        dv = np.empty((n, nv, nv))
        dtau = np.empty((n, nv, nv))
        model, data = rm.model, rm.data
        for k in range(n):
            if modes[k] == FLIGHT:
                dq[k], dv[k], dtau[k] = pin.computeABADerivatives(model, data, qs[k], vs[k], taus[k])
                acc[k] = data.ddq
            else:
                acc[k] = pin.constraintDynamics(
                    model, data, qs[k], vs[k], taus[k], rm.contact_models, rm.contact_datas, rm.prox_settings
                )
                dq[k], dv[k], dtau[k] = pin.computeConstraintDynamicsDerivatives(
                    model, data, rm.contact_models, rm.contact_datas, rm.prox_settings
                )[:3]
        perm = rm.perm
        dq = dq[:, perm][:, :, perm]
        dv = dv[:, perm][:, :, perm]
        dtau = dtau[:, perm][:, :, perm]
        dtau_foot = dtau[:, :, 9]
        dq[:, :, 9] -= rm.spring_stiffness * dtau_foot
        dv[:, :, 9] -= rm.spring_damping * dtau_foot

        if charts is None:
            charts = self.charts(qs, vs, bases)
        z0, rot = charts
        xi = z0[:, 3:6]
        v_lin = vs[:, 0:3]
        omega = vs[:, 3:6]
        jr = _jr_b(xi)
        jinv, djinv = _dexp_inv_b(xi, omega)
        assert djinv is not None
        A = np.zeros((n, 20, 20))
        A[:, 0:3, 3:6] = -rot @ _skew_b(v_lin) @ jr
        A[:, 0:3, 10:13] = rot
        A[:, 3:6, 3:6] = djinv
        A[:, 3:6, 13:16] = jinv
        A[:, 6:10, 16:20] = np.eye(4)
        A[:, 10:20, 0:3] = dq[:, :, 0:3] @ rot.transpose(0, 2, 1)
        A[:, 10:20, 3:6] = dq[:, :, 3:6] @ jr
        A[:, 10:20, 6:10] = dq[:, :, 6:10]
        A[:, 10:20, 10:20] = dv
        B = np.zeros((n, 20, 3))
        B[:, 10:20] = dtau[:, :, 6:9]
        f = np.empty((n, 20))
        f[:, 0:3] = np.einsum("nij,nj->ni", rot, v_lin)
        f[:, 3:6] = np.einsum("nij,nj->ni", jinv, omega)
        f[:, 6:10] = z0[:, 16:20]
        f[:, 10:20] = acc[:, perm]
        return A, B, f, z0, taus

    def _linearize(
        self, roll: Rollout, inputs: np.ndarray, forces: np.ndarray, sched: Schedule, bases: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, LinearizationPoint]:
        """Linearize the N steps about the rollout; z0 and R(q) returned for all N+1 knots."""
        n = self.n
        z0s, rots = self.charts(roll.qs, roll.vs, bases)
        A, B, f, _, taus = self.linearize_nodes(
            sched.modes[:n], roll.qs[:n], roll.vs[:n], inputs, forces, bases[:n], (z0s[:n], rots[:n])
        )
        impacts = {k: (str(sched.impacts[k]), qv[0], qv[1]) for k, qv in roll.pre.items()}
        point = LinearizationPoint(sched.modes, roll.qs.copy(), roll.vs.copy(), taus, impacts)
        return A, B, f, z0s, rots, point

    def _compose_impacts_and_charts(
        self,
        Ad: np.ndarray,
        Bd: np.ndarray,
        cd: np.ndarray,
        roll: Rollout,
        point: LinearizationPoint,
        z0s: np.ndarray,
        bases: np.ndarray,
    ) -> None:
        """Fold the impact maps and the chart changes k → k+1 into (Ad, Bd, cd), in place."""
        rm = self.rm
        for k, (kind, q_pre, v_pre) in point.impacts.items():
            J, z_plus = linearize.linearize_impact(rm, kind, q_pre, v_pre, bases[k])
            z_pre = chart.z_from_qv(rm, q_pre, v_pre, bases[k])
            Ad[k] = J @ Ad[k]
            Bd[k] = J @ Bd[k]
            cd[k] = J @ cd[k] + z_plus - J @ z_pre
        if self.config.chart == "single":
            return
        quat_next = roll.qs[1:, [6, 3, 4, 5]]
        xi_a = _quat_log_b(_quat_mul_b(_conj_b(bases[:-1]), quat_next))  # knot k+1 in chart k
        xi_b = z0s[1:, 3:6]  # knot k+1 in its own chart
        jinv_b, _ = _dexp_inv_b(xi_b)
        T = jinv_b @ _jr_b(xi_a)
        Ad[:, 3:6] = T @ Ad[:, 3:6]
        Bd[:, 3:6] = T @ Bd[:, 3:6]
        cd[:, 3:6] = np.einsum("nij,nj->ni", T, cd[:, 3:6] - xi_a) + xi_b

    def _cost(
        self,
        rots: np.ndarray,
        pos_ref: np.ndarray,
        vel_ref: np.ndarray,
        quat_ref: np.ndarray,
        omega_ref: np.ndarray,
        bases: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Stage weights Q (N, 20, 20) and targets (N, 20) for knots 1..N (``rots``: R(q̄_k) of the rollout)."""
        n, nz = self.n, self.rm.nz
        w = self.config.weights
        Q = np.zeros((n, nz, nz))
        z_ref = np.zeros((n, nz))
        idx = np.arange(3)
        Q[:, idx, idx] = self._w_pos
        Q[:, 3 + idx, 3 + idx] = w.orientation
        Q[:, 13 + idx, 13 + idx] = w.angular_velocity
        r = rots[1:]
        rt = r.transpose(0, 2, 1)
        Q[:, 10:13, 10:13] = rt @ self._w_vel @ r
        z_ref[:, 10:13] = np.einsum("nij,nj->ni", rt, vel_ref[1:])
        if self.config.chart == "single":
            z_ref[:, 3:6] = _quat_log_b(_quat_mul_b(_conj_b(bases[1:]), quat_ref[1:]))
        z_ref[:, 0:3] = pos_ref[1:]
        z_ref[:, 13:16] = omega_ref[1:]
        return Q, z_ref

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
        velocities = np.einsum("nij,nj->ni", _rotation_b(quats), roll.vs[:, 0:3])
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
        sched: Schedule,
        q0: np.ndarray,
        v0: np.ndarray,
        forces: np.ndarray,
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
        roll = self.rollout(q0, v0, zeros, forces, sched)
        if not roll.finite():
            roll = Rollout(np.tile(q0, (self.n + 1, 1)), np.zeros((self.n + 1, self.rm.nv)))
        return self._result(t0, sched, roll, zeros, "fallback", True, qp_status, iterations, residuals, stages)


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
    """Flip signs so consecutive quaternions lie in the same hemisphere (q ≡ −q)."""
    out = quats / np.linalg.norm(quats, axis=1, keepdims=True)
    for k in range(1, len(out)):
        if float(out[k] @ out[k - 1]) < 0.0:
            out[k] = -out[k]
    return out


def _body_rates(quats: np.ndarray, dts: np.ndarray) -> np.ndarray:
    """Body angular velocity per knot (N+1, 3): ``log(q_k⁻¹ ⊗ q_{k+1}) / Δt_k``; the last repeats."""
    n = len(dts)
    out = np.zeros((n + 1, 3))
    for k in range(n):
        out[k] = chart.quat_log_wxyz(chart.quat_mul_wxyz(chart.quat_conj_wxyz(quats[k]), quats[k + 1])) / dts[k]
    out[n] = out[n - 1]
    return out


# ----------------------------------------------------------------------------- batched SO(3)
# Stacked versions of the chart/kinematics formulas of service.chart and
# service.linearize (same conventions; tests check them against the per-node
# model layer): one numpy pass over all nodes instead of N Python calls.

_SMALL = 1e-2


def _skew_b(w: np.ndarray) -> np.ndarray:
    """[w]× for a stack (n, 3) → (n, 3, 3)."""
    out = np.zeros((len(w), 3, 3))
    out[:, 0, 1], out[:, 0, 2] = -w[:, 2], w[:, 1]
    out[:, 1, 0], out[:, 1, 2] = w[:, 2], -w[:, 0]
    out[:, 2, 0], out[:, 2, 1] = -w[:, 1], w[:, 0]
    return out


def _quat_mul_b(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products of stacks (n, 4) (w, x, y, z)."""
    aw, ax, ay, az = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    bw, bx, by, bz = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=1,
    )


def _conj_b(a: np.ndarray) -> np.ndarray:
    return a * np.array([1.0, -1.0, -1.0, -1.0])


def _quat_log_b(a: np.ndarray) -> np.ndarray:
    """log of unit quaternions (n, 4) → rotation vectors (n, 3), |φ| ≤ π (w ≥ 0 hemisphere)."""
    a = np.where(a[:, :1] < 0.0, -a, a)
    w = a[:, 0]
    vec = a[:, 1:]
    nrm = np.linalg.norm(vec, axis=1)
    small = nrm < 1e-6
    safe = np.where(small, 1.0, nrm)
    k = np.where(small, 2.0 / w * (1.0 - nrm * nrm / (3.0 * w * w)), 2.0 * np.arctan2(nrm, w) / safe)
    return vec * k[:, None]


def _rotation_b(quat_wxyz: np.ndarray) -> np.ndarray:
    """R(q) (n, 3, 3) of unit quaternions (n, 4) (w, x, y, z)."""
    w, x, y, z = quat_wxyz[:, 0], quat_wxyz[:, 1], quat_wxyz[:, 2], quat_wxyz[:, 3]
    out = np.empty((len(w), 3, 3))
    out[:, 0, 0] = 1 - 2 * (y * y + z * z)
    out[:, 0, 1] = 2 * (x * y - w * z)
    out[:, 0, 2] = 2 * (x * z + w * y)
    out[:, 1, 0] = 2 * (x * y + w * z)
    out[:, 1, 1] = 1 - 2 * (x * x + z * z)
    out[:, 1, 2] = 2 * (y * z - w * x)
    out[:, 2, 0] = 2 * (x * z - w * y)
    out[:, 2, 1] = 2 * (y * z + w * x)
    out[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def _jr_b(xi: np.ndarray) -> np.ndarray:
    """Right Jacobian Jr(ξ) = I − ((1 − cos θ)/θ²) K + ((θ − sin θ)/θ³) K² (Pinocchio's Jexp3), stacked."""
    th = np.linalg.norm(xi, axis=1)
    small = th < _SMALL
    t = np.where(small, 1.0, th)
    t2 = th * th
    a = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, 2.0 * np.sin(0.5 * t) ** 2 / (t * t))
    b = np.where(small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (t - np.sin(t)) / (t * t * t))
    K = _skew_b(xi)
    return np.eye(3) - a[:, None, None] * K + b[:, None, None] * (K @ K)


def _c_dc_b(th: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """c(θ) = 1/θ² − cot(θ/2)/(2θ) and c'(θ)/θ, stacked (series below 0.1 rad, as service.chart)."""
    small = th < 0.1
    t = np.where(small, 1.0, th)
    t2 = th * th
    half = 0.5 * t
    cot = np.cos(half) / np.sin(half)
    s2 = np.sin(half) ** 2
    c = np.where(small, 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0, 1.0 / t**2 - cot / (2.0 * t))
    dc = np.where(
        small,
        1.0 / 360.0 + t2 / 7560.0 + t2 * t2 / 201600.0,
        (-2.0 / t**3 + 1.0 / (4.0 * t * s2) + cot / (2.0 * t**2)) / t,
    )
    return c, dc


def _dexp_inv_b(xi: np.ndarray, omega: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Jr(ξ)⁻¹ (n, 3, 3) and, with ω, D = ∂(Jr(ξ)⁻¹ ω)/∂ξ (formula of service.chart.dexp_inv_and_derivative)."""
    th = np.linalg.norm(xi, axis=1)
    c, dc = _c_dc_b(th)
    K = _skew_b(xi)
    jinv = np.eye(3) + 0.5 * K + c[:, None, None] * (K @ K)
    if omega is None:
        return jinv, None
    kw = np.einsum("nij,nj->ni", K, omega)
    kkw = np.einsum("nij,nj->ni", K, kw)
    xw = np.einsum("ni,ni->n", xi, omega)
    d = -0.5 * _skew_b(omega) + c[:, None, None] * (
        xw[:, None, None] * np.eye(3) + np.einsum("ni,nj->nij", xi, omega) - 2.0 * np.einsum("ni,nj->nij", omega, xi)
    )
    d += dc[:, None, None] * np.einsum("ni,nj->nij", kkw, xi)
    return jinv, d
