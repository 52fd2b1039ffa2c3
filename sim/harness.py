r"""The closed loop in simulated time: the processes' lowlevel loop over the twin + the MPC, stepped deterministically.

The lowlevel is the real :class:`~lowlevel.loop.LowlevelLoop` with its
:class:`~lowlevel.supervisor.Supervisor`, over the ``twin`` backend in lockstep
(:class:`~sim.twin_backend.TwinBackend`, ``realtime=False``: one 1 ms physics step
per cycle, robot time ``t_k = k dt``), started as ``archer up --profile sim`` starts it
(``--autostart --auto-resume``): ARMED at t = 0 (drives on, zero torque), RUNNING with the
first fresh plan, SAFE on a stale or flagged plan or an invalid position, back to RUNNING on
a fresh plan. At cycle k:

1. plans whose delivery time has come (``≤ t_k``) are handed over as the lowlevel node
   does (:meth:`~lowlevel.loop.LowlevelLoop.submit_plan`) — unless an ``mpc_outage``
   fault (:mod:`sim.faults`) is active: then they are lost;
2. the loop cycles: the backend's clock steps the twin with the previous command
   (cycle 0 reads the reset state), the supervisor ticks, the controller steps, the
   command (zero unless the supervisor allows torque) is written; a ``mocap_dropout``
   fault strips the mocap samples from the readings;
3. on an MPC tick the MPC is updated from the lowlevel's **estimate** at ``t_k``
   (never the twin's truth) and the scenario's reference; the plan is delivered at
   ``t_k + delay`` with the service's ``deadline``
   (:meth:`service.config.MpcConfig.plan_deadline`, the delay as the time since the state). The
   delay is the measured update time (``--delay measured``, the CLI default: results
   reflect what real time would do) or a fixed one (``--delay fixed:MS``, deterministic,
   the default of :class:`RunOptions` and of the tests), rounded **up** to whole physics
   steps. The MPC is one sequential process: the next update starts at the next MPC
   tick (``1/(mpc rate_hz)``) or, if the update took longer, as soon as its plan is
   delivered.

The supervisor's transitions are collected every cycle (:class:`sim.faults.TransitionLog`)
into the metrics' ``supervisor_transitions``. The run stops early when the robot falls
(:func:`sim.metrics.fall_time`). With ``controller = "lowlevel_only"`` no MPC runs and,
with no plan to supervise, the loop's controller is stepped without the supervisor
(attitude hold + foot regulation: for comparison only). Everything is recorded at the
physics rate (:class:`RunLog`) for metrics, plots and the MCAP log.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import msgspec
import numpy as np
import numpy.typing as npt

from core import heap, messages
from core.params import Robot, load_robot
from lowlevel.config import LowlevelConfig, load_lowlevel_config
from lowlevel.loop import CycleResult, LowlevelLoop
from lowlevel.supervisor import SupervisorConfig
from service.config import MpcConfig, load_mpc_config
from service.mpc import Mpc
from service.settings import SetpointSettings, load_service_settings, starting_at
from sim.errors import SimError
from sim.faults import FaultSchedule, TransitionLog
from sim.metrics import (
    FALL_HEIGHT_M,
    FALL_TILT_DEG,
    FlipSpec,
    PlanTrace,
    RunSeries,
    compute_metrics,
)
from sim.phases import PhaseDetector, PhaseTrigger
from sim.scenario import Scenario, ScenarioReference
from sim.twin_backend import TwinBackend

FloatArray = npt.NDArray[np.float64]
ControllerKind = Literal["mpc", "lowlevel_only"]
CONTROLLERS: tuple[ControllerKind, ...] = ("mpc", "lowlevel_only")
#: The fixed MPC delay (ms) of :class:`RunOptions` when none is given.
DEFAULT_FIXED_DELAY_MS = 10.0
#: Codes of the lowlevel's control modes in :attr:`RunLog.mode`.
MODE_CODES = {"hold": 0, "plan": 1, "fault": 2}
#: :class:`RunLog` columns that are not (n, 3) floats: (kind "f" | "b" | "i", width).
_LOG_COLUMNS = {
    "t": ("f", 1),
    "quat_wxyz": ("f", 4),
    "est_quat_wxyz": ("f", 4),
    "tilt_reference_quat_wxyz": ("f", 4),
    "foot_deflection": ("f", 1),
    "foot_velocity": ("f", 1),
    "est_foot_deflection": ("f", 1),
    "est_foot_velocity": ("f", 1),
    "foot_force": ("f", 1),
    "contact": ("b", 1),
    "est_contact": ("b", 1),
    "saturated": ("b", 1),
    "mode": ("i", 1),
}


@dataclass(frozen=True)
class DelayModel:
    """When a plan reaches the lowlevel: ``"fixed"`` (``ms`` after its state) or ``"measured"``."""

    kind: Literal["fixed", "measured"]
    ms: float = 0.0

    @classmethod
    def parse(cls, text: str) -> DelayModel:
        """``"measured"`` or ``"fixed:MS"`` (MS ≥ 0, ms); :class:`SimError` otherwise."""
        text = text.strip()
        if text == "measured":
            return cls("measured")
        if text.startswith("fixed:"):
            try:
                ms = float(text.split(":", 1)[1])
            except ValueError:
                ms = math.nan
            if math.isfinite(ms) and 0.0 <= ms <= 1000.0:
                return cls("fixed", ms)
        raise SimError(f"delay {text!r}: expected 'measured' or 'fixed:MS' with 0 <= MS <= 1000 (ms)")

    def steps(self, solve_ms: float, dt: float) -> int:
        """Physics steps (≥ 0) from a state to its plan's delivery: the delay rounded up to ``dt`` s."""
        ms = solve_ms if self.kind == "measured" else self.ms
        return max(0, math.ceil(ms * 1e-3 / dt - 1e-9))

    def __str__(self) -> str:
        return "measured" if self.kind == "measured" else f"fixed:{self.ms:g}"


@dataclass(frozen=True)
class Progress:
    """A progress report: simulated time ``t`` (s) of ``duration`` (s), ``realtime_factor`` so far."""

    t: float
    duration: float
    realtime_factor: float


@dataclass(frozen=True)
class RunOptions:
    """How to run a scenario: the controller, the MPC delay model, the progress callback and its period (s sim)."""

    controller: ControllerKind = "mpc"
    delay: DelayModel = DelayModel("fixed", DEFAULT_FIXED_DELAY_MS)
    progress: Callable[[Progress], None] | None = None
    progress_every_s: float = 1.0


@dataclass
class MpcRecord:
    """One MPC update: the state's ``seq`` and time, the delivery time (s), the wire plan and stats."""

    state: messages.State
    t_delivered: float
    plan: messages.Plan
    stats: messages.MpcStats
    accepted: bool


@dataclass
class RunLog:
    """Everything a run produced, per physics step (rows ``0 … n−1`` at times ``t``).

    Truth: ``position``, ``quat_wxyz``, ``velocity``, ``angular_velocity_body``,
    ``contact``, ``wheel_angles``, ``wheel_speeds``, ``foot_deflection``,
    ``foot_velocity``, ``disturbance``; estimate: ``est_*``; commands (held over
    ``[t_k, t_k+1)``): ``wheel_torques_cmd``, ``wheel_torques`` (applied by the
    twin after its limits), ``foot_force``, ``saturated``, ``mode``
    (:data:`MODE_CODES`); ``tilt_reference_quat_wxyz`` the orientation the supervisor's
    tilt limit measured from (upright, or the plan's attitude during a flip's turn);
    ``mpc`` every MPC update.
    """

    n: int
    t: FloatArray = field(init=False)
    position: FloatArray = field(init=False)
    quat_wxyz: FloatArray = field(init=False)
    velocity: FloatArray = field(init=False)
    angular_velocity_body: FloatArray = field(init=False)
    contact: npt.NDArray[np.bool_] = field(init=False)
    wheel_angles: FloatArray = field(init=False)
    wheel_speeds: FloatArray = field(init=False)
    foot_deflection: FloatArray = field(init=False)
    foot_velocity: FloatArray = field(init=False)
    disturbance: FloatArray = field(init=False)
    est_position: FloatArray = field(init=False)
    est_quat_wxyz: FloatArray = field(init=False)
    est_velocity: FloatArray = field(init=False)
    est_angular_velocity_body: FloatArray = field(init=False)
    est_contact: npt.NDArray[np.bool_] = field(init=False)
    est_wheel_angles: FloatArray = field(init=False)
    est_wheel_speeds: FloatArray = field(init=False)
    est_foot_deflection: FloatArray = field(init=False)
    est_foot_velocity: FloatArray = field(init=False)
    tilt_reference_quat_wxyz: FloatArray = field(init=False)
    wheel_torques_cmd: FloatArray = field(init=False)
    wheel_torques: FloatArray = field(init=False)
    foot_force: FloatArray = field(init=False)
    saturated: npt.NDArray[np.bool_] = field(init=False)
    mode: npt.NDArray[np.int8] = field(init=False)
    mpc: list[MpcRecord] = field(default_factory=list)

    def __post_init__(self) -> None:
        n = self.n
        for f in dataclasses.fields(self):
            if f.name in ("n", "mpc"):
                continue
            kind, width = _LOG_COLUMNS.get(f.name, ("f", 3))
            dtype = {"f": np.float64, "b": np.bool_, "i": np.int8}[kind]
            setattr(self, f.name, np.zeros((n, width) if width > 1 else n, dtype=dtype))

    def truncate(self, n: int) -> None:
        """Keep the first ``n`` rows (the run stopped early)."""
        for f in dataclasses.fields(self):
            if f.name in ("n", "mpc"):
                continue
            setattr(self, f.name, getattr(self, f.name)[:n])
        self.n = n


@dataclass
class RunResult:
    """A finished run: the scenario, options, robot and reference, the log and its series, the plans,
    the metrics (contract keys), the wall-clock time (s), the count of plans the lowlevel rejected,
    the flip as it happened (its observed start; ``t_start = inf`` if it never turned), and why the
    scenario's trajectory was refused (``None``: flown; :func:`flown_scenario`)."""

    scenario: Scenario
    options: RunOptions
    robot: Robot
    reference: ScenarioReference
    log: RunLog
    series: RunSeries
    plans: list[PlanTrace]
    metrics: dict[str, object]
    wall_s: float
    plans_rejected: int
    flip: FlipSpec | None = None
    refused: str | None = None


def flip_spec(scenario: Scenario, t_start: float | None = None) -> FlipSpec | None:
    """The scenario's flip (axis, absolute start time of the turn) or ``None``.

    ``t_start`` the observed start (the lift-off :class:`~core.trajectory.FlipTimer` found);
    without it the earliest possible one, the clock time ``t0 + at``.
    """
    traj = scenario.trajectory
    if traj is None or traj.kind != "flip":
        return None
    return FlipSpec(axis=traj.axis, t_start=traj.t0 + traj.at if t_start is None else t_start)


def flown_scenario(
    scenario: Scenario, robot: Robot, settings: SetpointSettings | None = None
) -> tuple[Scenario, str | None]:
    """The scenario as the stack flies it, and why its trajectory was refused (``None``: accepted).

    The trajectory goes through the service's acceptance test with ``robot``
    (:meth:`~service.settings.SetpointSettings.refusal`, ``settings`` default ``configs/service.toml``)
    and is filled in as the service and the lowlevel fill it in (:func:`~service.settings.starting_at`:
    a flip without ``height`` gets the boost its turn needs). A refused one is not attempted: the
    scenario holds its initial position instead."""
    traj = scenario.trajectory
    if traj is None:
        return scenario, None
    settings = settings if settings is not None else load_service_settings().setpoints
    setpoint = messages.Setpoint(position=traj.center, trajectory=traj, source="scenario")
    refused = settings.refusal(setpoint, robot=robot)
    flown = None if refused is not None else starting_at(setpoint, 0.0).trajectory
    if flown is traj:
        return scenario, None
    return msgspec.structs.replace(scenario, trajectory=flown), refused


def _divisor(rate_hz: float, dt: float, what: str) -> int:
    steps = 1.0 / (rate_hz * dt)
    k = round(steps)
    if k < 1 or abs(steps - k) > 1e-6:
        raise SimError(f"{what} rate {rate_hz} Hz is not a whole number of {dt * 1e3:g} ms physics steps")
    return k


def _tilt_deg(quat_wxyz: FloatArray) -> float:
    q = quat_wxyz.tolist()  # Python floats: math.hypot of the same values, without NumPy scalars
    return math.degrees(2.0 * math.atan2(math.hypot(q[1], q[2]), math.hypot(q[0], q[3])))


class Harness:
    """One scenario's closed loop; :meth:`run` once."""

    def __init__(
        self,
        scenario: Scenario,
        options: RunOptions | None = None,
        *,
        robot: Robot | None = None,
        mpc_config: MpcConfig | None = None,
        lowlevel_config: LowlevelConfig | None = None,
        setpoint_settings: SetpointSettings | None = None,
    ) -> None:
        self.scenario = scenario
        self.options = options if options is not None else RunOptions()
        if self.options.controller not in CONTROLLERS:
            raise SimError(f"controller {self.options.controller!r}: expected one of {CONTROLLERS}")
        self.robot = robot if robot is not None else load_robot(scenario.scenario.limits)
        self.lowlevel_config = lowlevel_config if lowlevel_config is not None else load_lowlevel_config()
        self.mpc_config = mpc_config if mpc_config is not None else load_mpc_config()
        #: The scenario as flown (:func:`flown_scenario`) and why its trajectory was refused.
        self.flown, self.refused = flown_scenario(scenario, self.robot, setpoint_settings)
        self.reference = ScenarioReference(self.flown)
        self.flip = flip_spec(scenario)  # a refused flip still reports its (never started) turn
        self.faults = FaultSchedule(scenario.faults)
        self.backend = TwinBackend(
            self.robot,
            seed=scenario.scenario.seed,
            sensors=scenario.sensors,
            model_error=scenario.model_error,
            realtime=False,
        )
        self.twin = self.backend.twin
        self.triggers: list[PhaseTrigger] = []  # the hop-phase pushes, scheduled as their event happens
        for d in scenario.disturbances:
            if d.phase is None:
                assert d.t_start is not None and d.t_end is not None  # DisturbanceSpec's validation
                self.twin.add_disturbance(d.t_start, d.t_end, d.force)
            else:
                assert d.duration is not None
                self.triggers.append(PhaseTrigger(d.phase, d.after, d.delay, d.duration, d.force))
        self.phases = PhaseDetector()
        self.dt = self.twin.dt
        if _divisor(self.lowlevel_config.rate_hz, self.dt, "lowlevel") != 1:
            raise SimError(
                f"lowlevel rate {self.lowlevel_config.rate_hz:g} Hz: the loop runs in lockstep with the twin, "
                f"one cycle per {self.dt * 1e3:g} ms physics step (set lowlevel.rate_hz = {1.0 / self.dt:g})"
            )
        # As `archer up --profile sim` starts the lowlevel: --autostart --auto-resume.
        self.loop = LowlevelLoop(
            self.robot,
            self.lowlevel_config,
            self.backend,
            supervisor_config=SupervisorConfig.from_lowlevel(self.lowlevel_config, auto_resume=True),
            autostart=True,
        )
        #: The loop's controller (estimate, plan tracker, the plan's flip order): it learns of a flip only
        #: from the plans, as the lowlevel process does.
        self.lowlevel = self.loop.controller
        self.mpc: Mpc | None = None
        self.mpc_every = 0
        if self.options.controller == "mpc":
            self.mpc = Mpc(self.robot, self.mpc_config)
            self.mpc_every = _divisor(self.mpc_config.rate_hz, self.dt, "MPC")

    def _trigger(self, t: float, contact: bool, vz: float) -> None:
        """Schedule the phase-triggered pushes whose hop event happened at ``t`` (s)."""
        events = self.phases.observe(contact, vz)
        for trigger in self.triggers:
            window = trigger.window(t, events)
            if window is not None:  # half a step early: exactly duration / dt steps however t rounds
                self.twin.add_disturbance(window[0] - self.dt / 2, window[1] - self.dt / 2, trigger.force_world)

    def _fallen(self, t: float, z: float, quat_wxyz: FloatArray) -> bool:
        if z < FALL_HEIGHT_M:
            return True
        start = self.reference.flip_start
        if self.flip is not None and start is not None:
            lo, hi = FlipSpec(self.flip.axis, start).tilt_window
            if lo <= t < hi:
                return False
        return _tilt_deg(quat_wxyz) > FALL_TILT_DEG

    def _mpc_update(self, k: int, t: float, seq: int, qp_failures: int) -> tuple[MpcRecord, int]:
        assert self.mpc is not None
        state = self.lowlevel.estimate.to_message(seq=seq)
        self.reference.observe(state.t, state.contact)  # as the service does with every state
        result = self.mpc.update(state, self.reference)
        steps = self.options.delay.steps(result.solve_ms, self.dt)
        failed = result.status in ("shifted", "fallback", "partial")
        qp_failures += int(failed)
        fields = result.plan_fields()
        # As the service process does: usable until deadline_s after it is published.
        fields["deadline"] = self.mpc_config.plan_deadline(state.t, steps * self.dt)
        fields |= self.reference.plan_fields(state.t)  # the flip's phase and next trigger, as the service's plans
        plan = messages.Plan(seq=seq, state_seq=seq, **fields)
        stats = messages.MpcStats(
            seq=seq,
            t=t,
            qp_failures=qp_failures,
            state_seq=seq,
            state_age_ms=steps * self.dt * 1e3,
            **result.stats_fields(),
        )
        return MpcRecord(state, (k + steps) * self.dt, plan, stats, True), steps

    def _plans_refused(self) -> int:
        loop = self.loop
        return loop.plans_flagged + loop.plans_stale + loop.plan_errors

    def _cycle(self) -> CycleResult:
        """One lowlevel cycle: the real loop and supervisor, or (``lowlevel_only``: no plans to
        supervise, the supervisor would hold zero torque) the loop's controller alone, drives on."""
        if self.mpc is not None:
            return self.loop.cycle()
        t = self.backend.wait_next()
        command = self.lowlevel.step(self.backend.read(), t)
        self.backend.write(command.wheel_torques_nm, command.foot_force_n)
        return CycleResult(t, command, command.wheel_torques_nm, command.foot_force_n, "unsupervised")

    def run(self) -> RunResult:
        """Run the scenario to its duration or a fall; the log, the series and the metrics."""
        heap.keep_freed_memory()  # the MPC's measured solve times as in the service (core.heap)
        sc = self.scenario
        init = sc.initial
        n = max(1, round(sc.scenario.duration / self.dt))
        log = RunLog(n)
        self.backend.reset(init.position, init.quat_wxyz, init.velocity, init.angular_velocity)
        self.backend.release()  # free from t = 0 (the scenario's initial velocity), not on the stand
        self.lowlevel.reset()
        transitions = TransitionLog()
        if self.mpc is not None:
            self.loop.start()  # arms (autostart): RUNNING comes with the first fresh plan
        else:
            self.backend.start()
            self.backend.set_enabled(True)
        pending: list[tuple[int, MpcRecord]] = []
        next_mpc = 0
        qp_failures = 0
        plans_rejected = 0
        seq = 0
        wall0 = time.perf_counter()
        next_progress = 0.0
        rows = n
        for k in range(n):
            t = k * self.dt
            self.backend.mocap_dropped = self.faults.active("mocap_dropout", t)
            handed: MpcRecord | None = None
            while pending and pending[0][0] <= k:
                record = pending.pop(0)[1]
                if self.faults.active("mpc_outage", t):
                    record.accepted = False  # lost in the outage, never seen by the lowlevel
                    continue
                if handed is not None:
                    handed.accepted = False  # overtaken before the loop took it
                self.loop.submit_plan(record.plan)
                handed = record
            refused_before = self._plans_refused()
            cycle = self._cycle()
            if handed is not None and self._plans_refused() > refused_before:
                handed.accepted = False
                plans_rejected += 1
            transitions.collect(self.loop.supervisor)
            command = cycle.command
            truth = self.twin.truth()  # the MPC update below does not touch the twin: one sample serves the row
            if k > 0:  # the step this cycle's clock made applied the previous row's command
                log.wheel_torques[k - 1] = truth.wheel_torques_applied
                log.disturbance[k - 1] = truth.disturbance_force_world
            if self.mpc is not None and k >= next_mpc:
                record, steps = self._mpc_update(k, t, seq, qp_failures)
                qp_failures = record.stats.qp_failures
                seq += 1
                log.mpc.append(record)
                pending.append((k + steps, record))
                next_mpc = max(k + self.mpc_every, k + steps)

            if self.triggers:  # hop-phase pushes: scheduled as their event happens
                self._trigger(truth.t, truth.contact, float(truth.velocity[2]))
            est = self.lowlevel.estimate
            log.t[k] = t
            log.position[k] = truth.position
            log.quat_wxyz[k] = truth.quat_wxyz
            log.velocity[k] = truth.velocity
            log.angular_velocity_body[k] = truth.angular_velocity_body
            log.contact[k] = truth.contact
            log.wheel_angles[k] = truth.wheel_angles
            log.wheel_speeds[k] = truth.wheel_speeds
            log.foot_deflection[k] = truth.foot_deflection
            log.foot_velocity[k] = truth.foot_velocity
            log.est_position[k] = est.position
            log.est_quat_wxyz[k] = est.quat_wxyz
            log.est_velocity[k] = est.velocity
            log.est_angular_velocity_body[k] = est.angular_velocity_body
            log.est_contact[k] = est.contact
            log.est_wheel_angles[k] = est.wheel_angles
            log.est_wheel_speeds[k] = est.wheel_speeds
            log.est_foot_deflection[k] = est.foot_deflection
            log.est_foot_velocity[k] = est.foot_velocity
            log.tilt_reference_quat_wxyz[k] = self.lowlevel.reference_quat_wxyz(t)
            log.wheel_torques_cmd[k] = cycle.wheel_torques_nm
            log.foot_force[k] = cycle.foot_force_n
            log.saturated[k] = command.info.saturated
            log.mode[k] = MODE_CODES[command.info.mode]

            if self._fallen(t, float(truth.position[2]), truth.quat_wxyz):
                rows = k + 1
                break
            if self.options.progress is not None and t >= next_progress:
                elapsed = time.perf_counter() - wall0
                self.options.progress(Progress(t, sc.scenario.duration, t / elapsed if elapsed > 0 else 0.0))
                next_progress = t + self.options.progress_every_s
        else:  # the last row's command is applied for its step too
            self.backend.wait_next()
            applied = self.twin.truth()
            log.wheel_torques[n - 1] = applied.wheel_torques_applied
            log.disturbance[n - 1] = applied.disturbance_force_world
        wall_s = time.perf_counter() - wall0
        log.truncate(rows)
        self.backend.mocap_dropped = False
        if self.flip is not None:  # the turn as it happened (never: no tilt is excused)
            start = self.reference.flip_start
            self.flip = flip_spec(sc, math.inf if start is None else start)
        series = self.series(log)
        plans = [
            PlanTrace(
                t=r.plan.t,
                t_delivered=r.t_delivered,
                times=np.asarray(r.plan.times),
                positions=np.asarray(r.plan.positions),
                quats_wxyz=np.asarray(r.plan.quats_wxyz),
                modes=tuple(r.plan.modes),
            )
            for r in log.mpc
        ]
        metrics = compute_metrics(
            series,
            solve_ms=[r.stats.solve_ms for r in log.mpc],
            statuses=[r.plan.status for r in log.mpc],
            wall_s=wall_s,
            flip=self.flip,
            refused=self.refused,
            supervisor_transitions=transitions.rows,
        )
        return RunResult(
            sc,
            self.options,
            self.robot,
            self.reference,
            log,
            series,
            plans,
            metrics,
            wall_s,
            plans_rejected,
            self.flip,
            self.refused,
        )

    def series(self, log: RunLog) -> RunSeries:
        """The log as :class:`~sim.metrics.RunSeries` (truth, estimate, reference sampled at every row)."""
        ref_pos, _, ref_quat = self.reference.sample(log.t)
        return RunSeries(
            t=log.t,
            position=log.position,
            quat_wxyz=log.quat_wxyz,
            velocity=log.velocity,
            angular_velocity_body=log.angular_velocity_body,
            contact=log.contact,
            ref_position=ref_pos[:, :2],
            ref_quat_wxyz=ref_quat,
            wheel_torques=log.wheel_torques,
            saturated=log.saturated,
            wheel_speeds=log.wheel_speeds,
            foot_deflection=log.foot_deflection,
            torque_limit=float(self.robot.limits.wheel_torque_max),
            wheel_speed_limit=float(self.robot.limits.wheel_speed_max),
            est_position=log.est_position,
            est_quat_wxyz=log.est_quat_wxyz,
            est_velocity=log.est_velocity,
        )


def run_scenario(
    scenario: Scenario,
    options: RunOptions | None = None,
    *,
    robot: Robot | None = None,
    mpc_config: MpcConfig | None = None,
    lowlevel_config: LowlevelConfig | None = None,
) -> RunResult:
    """Build a :class:`Harness` for ``scenario`` and run it."""
    return Harness(scenario, options, robot=robot, mpc_config=mpc_config, lowlevel_config=lowlevel_config).run()
