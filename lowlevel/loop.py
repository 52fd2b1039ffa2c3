"""The lowlevel loop: backend + estimator/controller + supervisor, one cycle at a time.

Per cycle (robot time ``t`` from the backend's clock):

1. take the newest plan and the queued operator commands (handed over from
   other threads through :meth:`LowlevelLoop.submit_plan` / :meth:`command`);
   a flagged or stale plan never replaces the tracked one (:meth:`LowlevelLoop._take_plan`);
2. tick the supervisor (plan deadline, SAFE timeout) and feed it backend faults,
   repeated sensor faults, limit violations (tilt beyond ``fault_tilt`` from the
   controller's reference orientation: upright, or a flip's turn, see
   :meth:`lowlevel.supervisor.Supervisor.check_tilt`) and whether the estimated
   position is valid (:meth:`lowlevel.supervisor.Supervisor.position_check`: invalid
   → SAFE); an accepted ``reset`` also clears the backend's fault latches
   (:meth:`~lowlevel.backends.base.Backend.reset_faults`) at the next cycle;
3. read the sensors, run :class:`lowlevel.controller.LowlevelController` — tracking
   the plan in RUNNING, attitude hold without feed-forward in SAFE;
4. write the command, or zero torque whenever the supervisor does not allow
   torque (IDLE, ARMED, FAULT). Drive enable / quick stop follow the supervisor's
   output on every change.

``respawn`` (a simulation's recovery after a fall) stands the robot up at ``params`` ``x_m``, ``y_m``
(world m): the backend's ``respawn(position_xy)`` — upright, at rest, at the start height, held on its
stand until tracking starts again — at the next cycle, with the estimate and the plan forgotten; the
supervisor goes to IDLE at once (FAULT is reset, its faults cleared; ARMED / RUNNING / SAFE disarmed),
so the operator can arm again. A backend without ``respawn`` (canopen) refuses it
(:data:`RESPAWN_REFUSAL`).

Every operator command (:meth:`LowlevelLoop.command`) is kept in a bounded audit trail — robot
time, verb, operator, accepted or refused and why (the newest :data:`core.messages.AUDIT_MAX`,
``LowlevelStatus.audit``, so the recorder keeps it in the session).

``preflight_gate`` (``archer lowlevel --require-preflight``, the ``hardware`` profile): ``cmd/arm``
(and autostart) is refused with the gate's reason — no passing ``archer preflight`` of this power
cycle, :func:`lowlevel.preflight.marker.preflight_refusal` — unless the request carries
``override_preflight``, the operator's written reason, which then goes into the transition's
reason (``LowlevelStatus.reason``, the recorded transitions).

No Zenoh here (see :mod:`lowlevel.node`); the same object runs in-process.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from core import heap, messages
from core.params import Robot
from lowlevel.backends.base import Backend
from lowlevel.calibration import Calibration
from lowlevel.config import LowlevelConfig
from lowlevel.controller import Command, LowlevelController
from lowlevel.errors import PlanError
from lowlevel.supervisor import FAULT, IDLE, RUNNING, CommandResult, Supervisor, SupervisorConfig

_LOG = logging.getLogger("archer.lowlevel.loop")
#: Verbs :meth:`LowlevelLoop.command` understands (the rest of ``cmd/*`` belongs to others).
LOOP_VERBS = ("arm", "disarm", "estop", "reset", "respawn")
#: Why ``respawn`` is refused over a backend without a ``respawn(position_xy)`` (the hardware's).
RESPAWN_REFUSAL = "respawn moves a simulated robot; on hardware stand it up by hand"
#: The ``CommandRequest.params`` keys of ``respawn``: where to stand the robot (world m; 0 when absent).
RESPAWN_KEYS = ("x_m", "y_m")


@dataclass(frozen=True, slots=True)
class CycleResult:
    """What one cycle did: robot time, the command written and the supervisor state."""

    t: float
    command: Command
    wheel_torques_nm: np.ndarray
    foot_force_n: float
    state: str


class LowlevelLoop:
    """The real-time loop logic over any :class:`~lowlevel.backends.base.Backend`."""

    def __init__(
        self,
        robot: Robot,
        config: LowlevelConfig,
        backend: Backend,
        *,
        supervisor_config: SupervisorConfig | None = None,
        autostart: bool = False,
        fault_tilt_rad: float = math.radians(60.0),
        sensor_fault_cycles: int = 10,
        preflight_gate: Callable[[], str | None] | None = None,
        calibration: Calibration | None = None,
    ) -> None:
        self.robot = robot
        self.config = config
        self.backend = backend
        self.controller = LowlevelController(robot, config, calibration=calibration)
        self.supervisor = Supervisor(supervisor_config or SupervisorConfig.from_lowlevel(config))
        self.autostart = autostart
        self.fault_tilt_rad = fault_tilt_rad
        self.sensor_fault_cycles = sensor_fault_cycles
        #: ``--require-preflight``: None when arming is allowed, else why not (:mod:`lowlevel.preflight.marker`).
        self.preflight_gate = preflight_gate
        self._lock = threading.Lock()
        self._pending_plan: messages.Plan | None = None
        self._audit: deque[messages.AuditEntry] = deque(maxlen=messages.AUDIT_MAX)
        self.plan_errors = 0
        self.plans_received = 0
        self.plans_flagged = 0
        self.plans_stale = 0
        self._sensor_fault_run = 0
        self._enabled = False
        self._released = False
        self._reset_backend = False
        self._pending_respawn: tuple[float, float] | None = None
        self.t = 0.0
        self.last: CycleResult | None = None

    def start(self) -> None:
        """Start the backend's clock (and arm when ``autostart``).

        Every object alive after the backend's start (the modules, numpy, python-can, canopen's
        object dictionaries, Zenoh) is then moved out of the cyclic garbage collector's reach
        (``gc.freeze``), as the service does: a full collection of them stopped the canopen
        lowlevel for 19–38 ms on 2 loaded cores — a stall of the loop that sends SYNC and the
        master heartbeat. After the freeze a full collection scans only what the loop allocates.
        No ``gc.collect()`` first: the backend is live by now (the master heartbeat is due every
        20 ms) and that collection is the very stall (up to 138 ms measured) the freeze avoids.
        """
        self.backend.start()
        heap.settle(collect=False)  # also keeps freed heap blocks in the process (core.heap)
        if self.autostart:
            refusal = self.preflight_gate() if self.preflight_gate is not None else None
            if refusal is None:
                self.supervisor.arm(0.0, "autostart")
            else:
                _LOG.warning("autostart: %s", refusal)

    # Thread-safe hand-over -------------------------------------------------
    def submit_plan(self, plan: messages.Plan) -> None:
        """Hand over a decoded plan (any thread); the newest one wins."""
        with self._lock:
            self._pending_plan = plan
            self.plans_received += 1

    def command(self, verb: str, request: messages.CommandRequest | None = None) -> messages.CommandReply:
        """Execute an operator command (any thread) and reply ok or why not (kept in the audit trail)."""
        operator = request.operator if request is not None else ""
        if verb not in LOOP_VERBS:
            error = f"unknown command {verb!r}; have {list(LOOP_VERBS)}"
            with self._lock:
                self._audit_command(verb, operator, ok=False, reason=error)
            return messages.CommandReply(ok=False, error=error)
        reason = request.reason if request is not None and request.reason else f"cmd/{verb}"
        if operator:
            reason = f"{reason} (by {operator})"
        if verb == "respawn":
            return self._respawn(request, operator, reason)
        if verb == "arm" and self.preflight_gate is not None:
            refusal = self.preflight_gate()
            override = request.override_preflight if request is not None else ""
            if refusal is not None and not override:
                with self._lock:
                    state = self.supervisor.state
                    self._audit_command(verb, operator, ok=False, reason=refusal)
                return messages.CommandReply(ok=False, error=refusal, state=state)
            if refusal is not None:
                _LOG.warning("arming without a passing preflight, overridden: %s (%s)", override, refusal)
                reason = f"{reason}; preflight overridden: {override}"
        with self._lock:
            result: CommandResult = getattr(self.supervisor, verb)(self.t, reason)
            if verb == "reset" and result.ok:
                self._reset_backend = True  # on the loop's thread, at the next cycle
            self._audit_command(verb, operator, ok=result.ok, reason=result.reason)
        return messages.CommandReply(ok=result.ok, error="" if result.ok else result.reason, state=result.state)

    def _respawn(self, request: messages.CommandRequest | None, operator: str, reason: str) -> messages.CommandReply:
        """Accept ``respawn`` (the supervisor to IDLE now, the backend's respawn at the next cycle) or say why not."""
        position_xy, error = respawn_position(request)
        if not self.backend.can_respawn:
            error = RESPAWN_REFUSAL
        with self._lock:
            sup = self.supervisor
            if error is not None:
                self._audit_command("respawn", operator, ok=False, reason=error)
                return messages.CommandReply(ok=False, error=error, state=sup.state)
            if sup.state == FAULT:
                sup.reset(self.t, f"respawn: {reason}")
                self._reset_backend = True
            elif sup.state != IDLE:
                sup.disarm(self.t, f"respawn: {reason}")
            self._pending_respawn = position_xy
            self._released = False  # held on its stand again: no tilt check until tracking starts
            x, y = position_xy
            self._audit_command("respawn", operator, ok=True, reason=f"respawn at ({x:.3f}, {y:.3f}) m")
            return messages.CommandReply(ok=True, state=sup.state, detail={"x_m": x, "y_m": y})

    def _audit_command(self, verb: str, operator: str, *, ok: bool, reason: str) -> None:
        """Keep one command in the audit trail (under the lock), texts cut to the wire's bounds."""
        name, text = messages.NAME_MAX, messages.TEXT_MAX
        entry = messages.AuditEntry(
            t=self.t, verb=verb[:name] or "?", operator=operator[:name], ok=ok, reason=reason[:text]
        )
        self._audit.append(entry)

    def service_lost(self) -> None:
        """The MPC service's liveliness token vanished."""
        with self._lock:
            self.supervisor.service_lost(self.t)

    # The cycle -----------------------------------------------------------------
    def cycle(self) -> CycleResult:
        """Run one period; never raises on bad sensors or plans (the supervisor takes over)."""
        with self._lock:
            respawn, self._pending_respawn = self._pending_respawn, None
            if respawn is not None:
                self.backend.respawn(respawn)  # can_respawn checked when accepted
                self.controller.reset()  # the estimate and the plan were of the fallen robot
        t = self.backend.wait_next()
        with self._lock:
            self.t = t
            plan, self._pending_plan = self._pending_plan, None
            sup = self.supervisor
            if self._reset_backend:
                self._reset_backend = False
                self.backend.reset_faults()
            self._check_position(t)
            if plan is not None:
                self._take_plan(plan, t)
            for code, message in self.backend.poll_faults():
                sup.fault(t, code, message)
            sup.tick(t)
            out = sup.output
            self._apply_drive_state(out.torque_enabled, out.quick_stop)
            command = self.controller.step(self.backend.read(), t, track_plan=out.track_plan)
            self._check_limits(command, t)
            out = sup.output
            active = out.torque_enabled and (out.track_plan or out.attitude_hold)
            state = sup.state
        if active:
            torques, foot = command.wheel_torques_nm, command.foot_force_n
        else:
            torques, foot = np.zeros(3), 0.0
        self.backend.write(torques, foot)
        self.last = CycleResult(t, command, torques, foot, state)
        return self.last

    def _take_plan(self, plan: messages.Plan, t: float) -> None:
        """Hand a plan to the controller and the supervisor — unless it must not replace the tracked one.

        A plan the service ``flagged`` (its previous plan shifted after a failed solve) is never
        tracked: the supervisor hears of it as an invalid plan (RUNNING → SAFE) and the tracked
        plan and its feed-forward stay as they were. A stale plan — robot time ``t`` already past
        its ``deadline`` or its last knot, or older than the tracked plan (``plan.t`` before the
        tracked plan's, a late delivery) — is dropped and counted in ``plans_stale``: it changes
        nothing, as the supervisor treats a plan stale on arrival, and the tracked plan's own
        deadline keeps running.

        The age limit (``plan_deadline``) counts from the robot time ``t`` the plan was
        taken: a 100 Hz service whose plans take ~10–20 ms to arrive would otherwise
        leave a 30 ms limit counted from the state's time no margin at all. How stale
        the plan's source state may be is the service's ``deadline`` (its publish time
        plus ``deadline_s``), which the plan carries and both checks honour.
        """
        if plan.flagged:
            self.plans_flagged += 1
            self.supervisor.plan_invalid(t, f"plan flagged by the service ({plan.status})")
            return
        if self._stale(plan, t):
            self.plans_stale += 1
            return
        try:
            self.controller.set_plan(plan, received_t=t)
        except PlanError as exc:
            self.plan_errors += 1
            self.supervisor.plan_invalid(t, f"invalid plan: {exc}")
            return
        self.supervisor.plan_received(t, plan_t=t, deadline=plan.deadline)
        if self.supervisor.state == RUNNING and not self._released:
            self.backend.release()
            self._released = True

    def _stale(self, plan: messages.Plan, t: float) -> bool:
        """``plan`` is of no use at robot time ``t``: past its deadline or last knot, or older than the tracked plan."""
        tracked_t = self.controller.tracker.plan_t
        return not t <= plan.deadline or not t <= plan.times[-1] or (tracked_t is not None and plan.t < tracked_t)

    def _apply_drive_state(self, enabled: bool, quick_stop: bool) -> None:
        if quick_stop and self._enabled:
            self.backend.quick_stop()
            self._enabled = False
        elif enabled != self._enabled:
            self.backend.set_enabled(enabled)
            self._enabled = enabled

    def _check_position(self, t: float) -> None:
        """Tell the supervisor, before the plan and the step, whether the estimated position is
        valid at ``t`` (a mocap sample fused within ``mocap_timeout``; this cycle's sample counts
        from the next): an invalid one takes RUNNING to SAFE and keeps a plan from starting it."""
        estimator = self.controller.estimator
        valid = estimator.position_valid(t)
        self.supervisor.position_check(t, valid=valid, mocap_age_s=0.0 if valid else estimator.mocap_age(t))

    def _check_limits(self, command: Command, t: float) -> None:
        if command.info.fault is not None:
            self._sensor_fault_run += 1
            if self._sensor_fault_run == self.sensor_fault_cycles:
                self.supervisor.fault(t, "sensor", f"{self.sensor_fault_cycles} faulted cycles: {command.info.fault}")
            return
        self._sensor_fault_run = 0
        if self._released:
            reference = self.controller.reference_quat_wxyz(t)
            self.supervisor.check_tilt(t, self.controller.estimate.quat_wxyz, reference, self.fault_tilt_rad)

    # Status ----------------------------------------------------------------------
    def status(self) -> messages.LowlevelStatus:
        """The ``lowlevel/status`` message now."""
        with self._lock:
            stats = self.controller.loop_stats()
            last = self.last
            age = self.controller.tracker.age(self.t)
            return messages.LowlevelStatus(
                t=self.t,
                state=self.supervisor.state,
                reason=self.supervisor.reason,
                backend=self.backend.name,
                loop_period_ms_p50=stats.period_ms_p50,
                loop_period_ms_p99=stats.period_ms_p99,
                loop_period_ms_max=stats.period_ms_max,
                overruns=stats.overruns,
                plan_age_ms=None if age is None else max(0.0, 1e3 * age),
                wheel_torques=messages.as_vec3(last.wheel_torques_nm if last else np.zeros(3)),
                foot_force=float(last.foot_force_n) if last else 0.0,
                faults=self.supervisor.faults,
                decode_errors=self.plan_errors,
                drives=self._drive_statuses(),
                audit=tuple(self._audit),
                transitions=tuple(
                    messages.SupervisorTransition(
                        t=tr.t, from_state=tr.from_state, to_state=tr.to_state, reason=tr.reason[: messages.TEXT_MAX]
                    )
                    for tr in self.supervisor.transitions[-messages.TRANSITIONS_MAX :]
                ),
            )

    def _drive_statuses(self) -> tuple[messages.DriveStatus, ...]:
        """The drives' CiA 402 states when the backend has drives (``canopen``), else none."""
        return tuple(self.backend.drive_statuses())


def respawn_position(request: messages.CommandRequest | None) -> tuple[tuple[float, float], str | None]:
    """Where ``respawn`` stands the robot: ``params`` ``x_m``, ``y_m`` (world m, 0 when absent; the wire
    checked they are finite), or why the request is refused (another key)."""
    params = request.params if request is not None else {}
    unknown = sorted(set(params) - set(RESPAWN_KEYS))
    if unknown:
        return (0.0, 0.0), f"respawn: unknown params {unknown}; have {list(RESPAWN_KEYS)} (world m)"
    return (float(params.get("x_m", 0.0)), float(params.get("y_m", 0.0))), None
