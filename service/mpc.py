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
``w_H ‖K z[VEL]‖²`` (target 0) with K the centroidal map in the body frame at the measured
state (:func:`service.mpc_cost.momentum_map`; the cost is :mod:`service.mpc_cost`, the state
layouts :mod:`service.layout`). In flight that momentum is conserved, so the term never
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
rollouts are in :mod:`service.mpc_rollout`: the Python reference calls the model layer's
Lie–Euler step (:func:`service.dynamics.step`); by default (``rollout = "native"``) the same loop
runs in C++ (:mod:`service.native`), which with the derivatives also assembles the chart model
(``linearize.assemble_nodes``, the knots' charts and the impact maps' rows,
``Rollout.chart_model``; tested equal to the Python code): 20-node rollout ≈ 0.10 instead of
0.22 ms with derivatives, 0.04 instead of 0.12 without. The kernel also discretizes that model
over the QP state (``"expm"``: the same exponential per node, ``NativeRollout.discretize``,
0.10 instead of 0.20 ms for 20 nodes). Update p50 2.0–2.2 ms vs 3.0 ms with
``rollout = "python"``. A pass without chart changes (a constant reference orientation, or
``"single"``) goes from that chart model to OSQP's arrays in one native call
(:mod:`service.native_pass`: discretization, impact maps, the velocity cost, condensing, CSC
data and bounds; :meth:`Mpc.pass_qp`); :meth:`affine_model`, :meth:`_cost` and the builder stay
its reference and take the passes with chart changes (:mod:`service.mpc_model`). The QP's state
is z without the wheel angles (``QP_STATE``, 17 of 20: nothing depends on them, tested exact), so
each node's exponential is 21- instead of 24-dimensional; an impact rewrites only the velocity rows.
The QP is solved without its wheel-rate rows first (:class:`service.qp_solver.ScreenedQpSolver`),
and again with them only if the solution violates one. When every pass of an update would take
that fused pass and the native OSQP, the whole loop of step 3 and the final rollout are one native
call (:func:`service.mpc_sqp.sqp_native`, :mod:`service.native_sqp`); the pass-by-pass loop
(:func:`service.mpc_sqp.sqp_loop`) is its reference, bit for bit, and takes every other case.

Failures are data: a QP that is not ``"solved"`` in the first SQP pass (or a
non-finite rollout) makes :meth:`Mpc.update` return the previous plan shifted in
time with ``flagged = True`` (a zero-input rollout if there is none); a failure in
a later pass keeps the last good pass's inputs (status ``"partial"``; the statuses are
:mod:`service.status`). Every QP that does not solve is saved by the ``qp_archive``
(:mod:`service.qp_archive`) when one is given; ``MpcResult.qp_file`` names the last file.
"""

from __future__ import annotations

import time

import numpy as np

from core.params import Robot
from service import chart, layout, linearize
from service.config import MpcConfig
from service.discretize import discretize, discretize_expm
from service.model import FLIGHT, RobotModel, quat_xyzw_to_wxyz
from service.mpc_cost import Q_MASK, StageCost, momentum_map
from service.mpc_horizon import Horizon, LinearizationPoint, body_rates, continuous
from service.mpc_model import compose_impacts_and_charts
from service.mpc_prepare import STATE_FIELDS, ConstantOrientation, initial_state, initial_state_and_schedule
from service.mpc_prepare import MpcError as MpcError  # re-exported: the MPC's input error
from service.mpc_result import MpcResult, shift_plan
from service.mpc_rollout import NativeRolloutRunner, Rollout, charts, python_rollout
from service.mpc_sqp import SqpOutcome, linearization_point, sqp_loop, sqp_native
from service.native import NativeRollout
from service.native_osqp import NativeScreenedQpSolver, open_solver
from service.native_pass import NativeQpPass, PassHorizon
from service.native_sqp import NativeSqp
from service.qp import QpBuilder
from service.qp_archive import QpArchive
from service.qp_problem import QpProblem, QpSolution
from service.qp_solver import QpSolver, ScreenedQpSolver, solver_settings
from service.reference import ReferenceLike, clamp_horizontal
from service.schedule import Schedule, StateLike
from service.status import PlanStatus, QpStatus

STAGES = ("schedule", "linearize", "discretize", "qp_build", "qp_solve", "rollout")

#: The QP's state: the chart state z (20) without the wheel angles θ = z[THETA]
#: (:data:`service.layout.QP_STATE`). The dynamics do not depend on them (axisymmetric wheels:
#: A's θ columns are roundoff, < 1e-11 against entries of 3e4) and nothing weighs or bounds them,
#: so they drop out exactly: 17 states, a 21- instead of a 24-dimensional exponential per node.
#: The rollouts still integrate θ.
QP_STATE = layout.QP_STATE
#: Where θ̇ sits in the QP state (its bounded rows).
QP_WHEEL_RATES = layout.QP_THETA_DOT
#: No chart changes (a constant reference orientation: every chart base is q̄ or the current orientation).
_NO_STEPS = np.zeros(0, dtype=np.intp)
_NO_STEPS.flags.writeable = False


class Mpc:
    """The MPC of one robot. ``update(state, reference)`` → :class:`MpcResult`.

    ``config`` may be reassigned between updates (live tuning): weights take effect on
    the next update; a change of horizon, formulation or wheel-speed constraints rebuilds
    the QP layout (and drops the previous plan if the horizon changed); a change of the
    OSQP settings starts a fresh solver. ``qp_archive``: where QPs that do not solve are saved
    (:mod:`service.qp_archive`; None saves nothing).
    """

    def __init__(self, robot: Robot, config: MpcConfig, *, qp_archive: QpArchive | None = None):
        self.robot = robot
        self.qp_archive = qp_archive
        self.rm = RobotModel(robot)
        self.u_max = np.full(3, float(robot.limits.wheel_torque_max))
        self.previous: MpcResult | None = None
        self._last: SqpOutcome | None = None  # the last update's passes
        self._config: MpcConfig | None = None
        self._runner: NativeRolloutRunner | None = None
        self._native: NativeRollout | None = None  # the runner's kernel
        self._pass: NativeQpPass | None = None  # the fused QP of a pass (service.native_pass)
        self._sqp: NativeSqp | None = None  # every pass in one call (service.native_sqp)
        self._qp_state = np.ascontiguousarray(QP_STATE, dtype=np.int32)  # for the native discretization
        self._constant_orientation = ConstantOrientation()  # a hold's or setpoint's references, cached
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
        new_layout = old is None or layout != (old.horizon, old.formulation, old.wheel_speed_constraints)
        if new_layout or old is None or old.rollout != config.rollout:
            self.builder = QpBuilder(
                config.formulation,
                self.n,
                len(QP_STATE),
                self.rm.nu,
                wheel_speed_constraints=config.wheel_speed_constraints,
                q_mask=Q_MASK,
                wheel_rates=QP_WHEEL_RATES,
                native_condensing=config.rollout == "native",
            )
            if old is not None and old.horizon != config.horizon:
                self.previous = None
        if old is None or old.rollout != config.rollout:
            self._runner = NativeRolloutRunner(self.rm) if config.rollout == "native" else None
            self._native = self._runner.kernel if self._runner is not None else None
        if (
            old is None
            or old.osqp != config.osqp
            or old.native_osqp != config.native_osqp
            or layout != (old.horizon, old.formulation, old.wheel_speed_constraints)
        ):
            settings = solver_settings(config.formulation, config.osqp.settings())
            native = None
            if self._native is not None and config.native_osqp:
                native = open_solver(settings, self.builder.wheel_rows_start)
            self.solver: QpSolver | ScreenedQpSolver | NativeScreenedQpSolver = (
                native if native is not None else ScreenedQpSolver(settings, self.builder.wheel_rows_start)
            )
        self.cost = StageCost(config.weights, self.n, config.chart)
        fused = self._native is not None and config.discretization == "expm" and self.builder.condenser is not None
        self._pass = None
        self._sqp = None
        if fused:
            assert self._native is not None
            self._pass = NativeQpPass(self.builder, self.rm.perm, np.diag(self.cost.r), self._native.layout(self.n))
            if isinstance(self.solver, NativeScreenedQpSolver) and config.sqp_iterations > 0:
                assert self._runner is not None
                self._sqp = NativeSqp(self._runner, self._pass, self.solver, config.sqp_iterations, self.u_max)

    @property
    def last_points(self) -> list[LinearizationPoint]:
        """What each SQP pass of the last update linearized about."""
        return [] if self._last is None else self._last.points()

    @property
    def last_qp_problems(self) -> list[QpProblem]:
        """The QP of each SQP pass of the last update."""
        return [] if self._last is None else self._last.problems()

    @property
    def last_qp_solutions(self) -> list[QpSolution]:
        """The solution of each QP of the last update."""
        return [] if self._last is None else self._last.solutions()

    # ------------------------------------------------------------------ pieces

    def initial_state(self, state: StateLike) -> tuple[np.ndarray, np.ndarray]:
        """Pinocchio ``(q, v)`` of a measured state (world velocity rotated into the body frame).

        Raises :class:`MpcError` for a non-finite field or a zero quaternion (an invalid
        input, unlike a failed solve): :func:`service.mpc_prepare.initial_state`."""
        q, v, _ = initial_state(self.rm, state)
        return q, v

    def foot_forces(self, state: StateLike, sched: Schedule) -> np.ndarray:
        """Cable force per step (N): ``k ℓ₀`` in flight (hold ℓ₀; ℓ₀ = 0 after a lift-off), 0 in stance."""
        k = self.rm.spring_stiffness
        hold = 0.0 if bool(state.contact) else max(float(state.foot_deflection), 0.0)
        f_max = self.robot.foot.cable_force_max
        force = min(k * hold, f_max)
        forces = [0.0] * self.n
        modes, impacts = sched.modes, sched.impacts
        for i in range(self.n):
            if modes[i] == FLIGHT:
                forces[i] = force
            if impacts[i] is not None:
                force = min(k * 0.0, f_max)  # the next flight starts from a lift-off at the hard stop
        return np.array(forces)

    def momentum_map(self, q: np.ndarray) -> np.ndarray:
        """K (3, 10) at ``q``: :func:`service.mpc_cost.momentum_map`."""
        return momentum_map(self.rm, q)

    def guess_inputs(self, sched: Schedule) -> np.ndarray:
        """The previous plan's inputs, zero-order hold at the new node times (0 past its end)."""
        prev = self.previous
        if prev is None:
            return np.zeros((self.n, 3))
        # The plan's inputs between zero rows: row j + 1 holds from prev.times[j] on, row 0 before its
        # start, the rows after them from the end of its inputs.
        held = np.zeros((max(len(prev.times), len(prev.inputs) + 1) + 1, 3))
        held[1 : len(prev.inputs) + 1] = prev.inputs
        return held.take(np.searchsorted(prev.times, sched.times[:-1], side="right"), axis=0)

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
        """Hybrid rollout (:mod:`service.mpc_rollout`): one Lie–Euler step per node, the scheduled
        impact maps at boundaries.

        With ``derivatives`` the accelerations come from Pinocchio's derivative calls
        (:func:`service.linearize.store_node_derivatives`, which also return v̇), kept in
        ``Rollout.derivatives`` for the next linearization about this rollout. The native
        kernel given the chart ``bases`` (N+1, 4) also assembles that linearization
        (``Rollout.chart_model``; the Python rollout leaves it to :meth:`affine_model`)."""
        if self._runner is not None:
            return self._runner.run(q0, v0, inputs, forces, sched, derivatives, bases)
        return python_rollout(self.rm, q0, v0, inputs, forces, sched, derivatives)

    def bases(self, state_quat: np.ndarray, ref_quats: np.ndarray) -> np.ndarray:
        """Chart base per knot (N+1, 4): the reference orientations, or the current one for ``"single"``."""
        if self.config.chart == "single":
            return state_quat[None].repeat(self.n + 1, axis=0)
        return ref_quats

    # ------------------------------------------------------------------ update

    def prepare(self, state: StateLike, reference: ReferenceLike) -> Horizon:
        """Schedule, initial state, references, chart bases, foot forces and wheel bounds of one update."""
        n = self.n
        q0, v0, rot0, speeds, sched = initial_state_and_schedule(self.rm, self.config.schedule, state, n)
        pos_ref, vel_ref, quat_ref = reference.sample(sched.times)
        quat_ref = np.asarray(quat_ref, dtype=float)
        speed_max = float(self.robot.limits.wheel_speed_max)
        wheel_hi = np.empty((n, 3))
        wheel_hi[:] = [max(speed_max, abs(speed)) for speed in speeds]
        pos_ref = clamp_horizontal(np.asarray(pos_ref, dtype=float), q0[layout.Q_POS], self.config.position_error_max_m)
        arrays = self._constant_orientation.of_samples(quat_ref, n + 1)  # a constant orientation (hold, setpoints)
        constant = arrays is not None  # ω_ref = 0
        if arrays is not None:
            quat_ref, omega_ref = arrays
        else:
            quat_ref = continuous(quat_ref)
            omega_ref = body_rates(quat_ref, sched.dts)
        if self.config.chart == "single":
            bases = self.bases(quat_xyzw_to_wxyz(q0[layout.Q_QUAT]), quat_ref)
        else:
            bases = quat_ref
        chart_steps = _NO_STEPS if constant else np.flatnonzero((bases[:-1] != bases[1:]).any(axis=1))
        k_map = momentum_map(self.rm, q0, rot=rot0)
        cost_q, cost_ref = self.cost.static(pos_ref, quat_ref, omega_ref, bases, k_map, omega_zero=constant)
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
            wheel_hi=wheel_hi,
            momentum_map=k_map,
            cost_q=cost_q,
            cost_ref=cost_ref,
            chart_steps=chart_steps,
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
        compose_impacts_and_charts(
            self.rm, self.config.chart, Ad, Bd, cd, roll, point, z0s, rots, h.bases, h.chart_steps
        )
        if stages is not None:
            stages["linearize"] += (toc - tic) * 1e3
            stages["discretize"] += (time.perf_counter() - toc) * 1e3
        return Ad, Bd, cd, x0s, rots, point

    def pass_qp(
        self, h: Horizon, roll: Rollout, inputs: np.ndarray, stages: dict[str, float]
    ) -> tuple[QpProblem, np.ndarray, LinearizationPoint, QpSolution | None]:
        """One SQP pass's QP about ``roll``, its primal warm start, and its solution when solved in
        the same call: by one native call (:mod:`service.native_pass`, solved too with the native
        OSQP) when the pass has no chart change and a native chart model, else
        :meth:`affine_model`, :meth:`_cost` and the builder (the reference; solution None)."""
        fused, arrays = self._pass, roll.native
        if fused is not None and arrays is not None and arrays.chart_model is not None and h.chart_steps.size == 0:
            tic = time.perf_counter()
            self.set_pass_horizon(h)
            point = linearization_point(roll, h.sched)
            solver = self.solver if isinstance(self.solver, NativeScreenedQpSolver) else None
            res = fused.run(arrays, np.ascontiguousarray(inputs, dtype=float), list(point.impacts), solver)
            solve_ms = 0.0 if res.solution is None else res.solution.solve_ms
            stages["discretize"] += res.model_ms
            stages["qp_solve"] += solve_ms
            stages["qp_build"] += (time.perf_counter() - tic) * 1e3 - res.model_ms - solve_ms
            return res.problem, self.builder.primal_guess(inputs, None), point, res.solution
        Ad, Bd, cd, z0s, rots, point = self.affine_model(h, roll, inputs, stages)
        tic = time.perf_counter()
        Q, z_ref = self._cost(rots, h)
        prob = self.builder.build(z0s[0], Ad, Bd, cd, Q, z_ref, self.cost.r, self.u_max, -h.wheel_hi, h.wheel_hi)
        x0 = self.builder.primal_guess(inputs, z0s[1:])
        stages["qp_build"] += (time.perf_counter() - tic) * 1e3
        return prob, x0, point, None

    def set_pass_horizon(self, h: Horizon) -> None:
        """Hand the update's horizon to the fused pass (once per update)."""
        fused = self._pass
        assert fused is not None
        if fused.horizon is None or fused.horizon.cost_q is not h.cost_q:
            fused.set_horizon(
                PassHorizon(h.cost_q, h.cost_ref, h.vel_ref, self.cost.w_vel, self.u_max, -h.wheel_hi, h.wheel_hi)
            )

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

        status = PlanStatus.SOLVED

        def archive(prob: QpProblem, x0: np.ndarray, qp_status: QpStatus) -> str:
            return self._archive(prob, x0, qp_status, state)

        sqp = self._sqp
        # the one call while its pass and solver are the MPC's (one swapped in, as tests do: the loop)
        if sqp is not None and sqp.qp_pass is self._pass and sqp.solver is self.solver and h.chart_steps.size == 0:
            out = sqp_native(sqp, self, h, inputs, stages, archive)
        else:
            out = sqp_loop(self, h, inputs, stages, archive)
        self._last = out
        good_passes, qp_status, iterations, residuals = out.good_passes, out.qp_status, out.iterations, out.residuals
        roll, inputs = out.roll, out.inputs

        if good_passes == 0:
            result = self._fallback(state, h, qp_status, iterations, residuals, stages)
        else:
            if good_passes < cfg.sqp_iterations:
                status = PlanStatus.PARTIAL
            flagged = status.flagged
            result = self._result(t0, sched, roll, inputs, status, flagged, qp_status, iterations, residuals, stages)
        result.solve_ms = (time.perf_counter() - t_start) * 1e3
        result.qp_file = out.qp_file
        self.previous = result
        return result

    def _archive(self, prob: QpProblem, x0: np.ndarray, status: QpStatus, state: StateLike) -> str:
        """Save a QP that did not solve (when there is an archive); its path, or ``""``."""
        if self.qp_archive is None:
            return ""
        fields = {name: np.asarray(getattr(state, name), dtype=float).tolist() for name in STATE_FIELDS}
        fields["contact"] = bool(getattr(state, "contact", False))
        path = self.qp_archive.save(prob, self.solver.settings, x0, status, float(state.t), fields)
        return "" if path is None else str(path)

    # ------------------------------------------------------------------ SQP internals

    def charts(self, qs: np.ndarray, vs: np.ndarray, bases: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Chart states z (n, 20) of stacked Pinocchio states about stacked bases, and R(q) (n, 3, 3)."""
        return charts(self.rm, qs, vs, bases)

    def _linearize(
        self, roll: Rollout, sched: Schedule, bases: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, LinearizationPoint]:
        """Linearize the N steps about the rollout (model layer, batched); z0 and R(q) for all N+1 knots."""
        rm, n = self.rm, self.n
        modes = sched.modes[:n]
        taus = roll.taus
        point = linearization_point(roll, sched)
        model = roll.chart_model
        if model is not None:  # assembled by the native rollout
            return model.A, model.B, model.f, model.z, model.rot, point
        z0s, rots = self.charts(roll.qs, roll.vs, bases)
        if roll.derivatives is not None:
            A, B, f = linearize.assemble_nodes(rm, roll.vs[:n], z0s[:n, layout.XI], rots[:n], roll.derivatives)
        else:
            xi = z0s[:n, layout.XI]
            A, B, f = linearize.linearize_nodes(rm, modes, roll.qs[:n], roll.vs[:n], taus, xi, rots[:n])
        return A, B, f, z0s, rots, point

    def stage_cost_static(
        self, pos_ref: np.ndarray, quat_ref: np.ndarray, omega_ref: np.ndarray, bases: np.ndarray, k: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The rollout-independent stage weights and targets: :meth:`service.mpc_cost.StageCost.static`."""
        return self.cost.static(pos_ref, quat_ref, omega_ref, bases, k)

    def _cost(self, rots: np.ndarray, h: Horizon) -> tuple[np.ndarray, np.ndarray]:
        """Stage weights Q (N, 17, 17) and targets (N, 17) over the QP state for knots 1..N
        (``rots``: R(q̄_k) of the rollout): :meth:`service.mpc_cost.StageCost.about`."""
        return self.cost.about(rots, h.cost_q, h.cost_ref, h.vel_ref)

    # ------------------------------------------------------------------ results

    def _result(
        self,
        t0: float,
        sched: Schedule,
        roll: Rollout,
        inputs: np.ndarray,
        status: PlanStatus,
        flagged: bool,
        qp_status: QpStatus,
        iterations: int,
        residuals: tuple[float, float],
        stages: dict[str, float],
    ) -> MpcResult:
        quats = roll.qs[:, [6, 3, 4, 5]].copy()  # q's xyzw → wxyz
        velocities = np.matvec(chart.rotation_batch(roll.qs[:, layout.Q_QUAT]), roll.vs[:, layout.V_LIN])
        return MpcResult(
            t=t0,
            times=sched.times.copy(),
            modes=sched.modes,
            positions=roll.qs[:, layout.Q_POS].copy(),
            quats_wxyz=quats,
            velocities=velocities,
            angular_velocities_body=roll.vs[:, layout.V_OMEGA].copy(),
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
        qp_status: QpStatus,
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
        fallback = PlanStatus.FALLBACK
        return self._result(t0, h.sched, roll, zeros, fallback, True, qp_status, iterations, residuals, stages)
