"""The MPC service on Zenoh: latest state + active setpoint in, plan + stats out.

- subscribes ``state`` (latest wins) and ``setpoint`` (validated: the wire's
  checks, then a rate limit, the trajectory's parameters and whether this robot's limits
  can fly a flip, no flip while a square or Lissajous is flown (:mod:`core.feasibility`),
  and the workspace box of ``configs/service.toml``;
  refusals are counted, logged and reported in ``MpcStats.setpoint_status``);
- replans at ``mpc.toml``'s ``rate_hz`` from the newest state — at a tick it waits for the
  state about to arrive rather than plan from one that waited in the slot (``_next_state``), and
  the ticks lock to the stream's phase — publishing
  ``plan`` (BLOCK) and ``mpc/stats`` (DROP) every update; a flip's phase is this process's
  alone (one :class:`core.trajectory.FlipTimer` per setpoint, fed every state planned from)
  and every plan carries it with the next trigger (``Plan.flip_*``): the lowlevel never sees
  a setpoint; with no state, or a
  state older than ``state.timeout_s`` on the state's own clock, it publishes no
  plan (the lowlevel falls back to SAFE) and says so once per episode;
- answers ``cmd/set_params`` for bounded live tuning of the MPC weights (each
  change logged with old and new value);
- declares ``alive/service``.

Zenoh callbacks only store data (a state, a setpoint, a staged ``set_params`` config the
loop applies before its next update) and never wait for a solve; one thread runs the MPC. Before the loop starts, every
object alive after setup (Pinocchio, Zenoh, the modules: ~47k objects) is moved out of the
cyclic garbage collector's reach (``gc.freeze``): a full collection of them took 15–34 ms
here, an unbounded stall in a 100 Hz loop; after the freeze it takes microseconds. Freed
heap blocks stay in the process (``core.heap``): without it, each update page-faulted its
large numpy temporaries back in (240 faults, ≈ 1.2 ms of an update).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

import msgspec
import zenoh

from core import heap, messages, topics
from core.errors import WireError
from core.params import Robot
from core.publishers import declare_publisher
from service.config import MpcConfig
from service.mpc import Mpc
from service.qp_archive import QpArchive
from service.reference import SetpointReference
from service.settings import ServiceSettings, starting_at
from service.status import QpStatus, update_error

_LOG = logging.getLogger("archer.service")
#: The loop wakes this long (s) before the state it expects one period after the last planned one,
#: then waits for it (shorter than the lowlevel's state interval, 5 ms at 200 Hz).
WAKE_LEAD_S = 0.0005
#: The service's own entries of ``MpcStats.stages_ms`` beside the MPC's (ms): the state's decode in
#: the subscriber, its wait from arrival to the update's start, the plan's fields and encoding, its ``put``.
SERVICE_STAGES = ("state_decode", "state_wait", "plan_encode", "plan_put")


def apply_params(
    config: MpcConfig, params: dict[str, float], settings: ServiceSettings
) -> tuple[MpcConfig, list[tuple[str, float, float]]]:
    """The config with live ``params`` (``weights.*``) applied, and the (key, old, new) changes.

    Raises ValueError naming the key when it is not tunable or out of its bounds.
    """
    weights = config.weights
    changes: list[tuple[str, float, float]] = []
    for key, value in params.items():
        if key not in settings.tuning:
            raise ValueError(f"{key!r} is not live-tunable; tunable: {sorted(settings.tuning)}")
        lo, hi = settings.tuning[key]
        if not lo <= value <= hi:
            raise ValueError(f"{key} = {value} outside its bounds [{lo}, {hi}]")
        field = key.split(".", 1)[1]
        old = float(getattr(weights, field))
        weights = msgspec.structs.replace(weights, **{field: float(value)})
        changes.append((key, old, float(value)))
    return msgspec.structs.replace(config, weights=weights), changes


class ServiceNode:
    """Run an :class:`service.mpc.Mpc` for robot ``robot_id`` over a Zenoh session."""

    def __init__(
        self,
        robot: Robot,
        config: MpcConfig,
        settings: ServiceSettings,
        session: zenoh.Session,
        *,
        robot_id: str = topics.DEFAULT_ROBOT_ID,
        qp_archive: QpArchive | None = None,
    ) -> None:
        self.robot = robot
        self.settings = settings
        self.session = session
        self.robot_id = topics.validate_robot_id(robot_id)
        self.mpc = Mpc(robot, config, qp_archive=qp_archive)
        self._lock = threading.Lock()  # state, setpoint, staged config; never held during a solve
        self._state_arrived = threading.Condition(self._lock)  # notified by every new state
        self._pending_config: MpcConfig | None = None
        self._stop = threading.Event()
        self._state: messages.State | None = None
        self._state_wall = 0.0
        self._state_decode_ms = 0.0  # the decode time of the stored state
        self._state_interval: float | None = None  # running mean of the states' arrival intervals, s
        self._setpoint = messages.Setpoint(position=(0.0, 0.0), source="default")
        self._reference: SetpointReference | None = None
        self._setpoint_status = "default hold at (0.00, 0.00)"
        self._setpoint_seq = 0  # the seq of the setpoint _setpoint_status is about
        self._last_setpoint_wall = -1e9
        self.counts = {
            "plans": 0,
            "stats": 0,
            "decode_errors": 0,
            "setpoints_refused": 0,
            "qp_failures": 0,
            "update_errors": 0,
        }
        key = lambda name: topics.key(self.robot_id, name)  # noqa: E731
        self._pub_plan = declare_publisher(session, self.robot_id, "plan")
        self._pub_stats = declare_publisher(session, self.robot_id, "mpc_stats")
        self._entities: list[Any] = [
            session.declare_subscriber(key("state"), self._on_state),
            session.declare_subscriber(key("setpoint"), self._on_setpoint),
            session.declare_queryable(topics.cmd_key(self.robot_id, "set_params"), self._on_set_params, complete=True),
            session.liveliness().declare_token(topics.alive_key(self.robot_id, "service")),
        ]

    # Callbacks ---------------------------------------------------------------------------
    def _on_state(self, sample: zenoh.Sample) -> None:
        received = time.monotonic()
        try:
            state = messages.decode(sample.payload.to_bytes(), messages.State, key=str(sample.key_expr))
        except WireError as exc:
            self.counts["decode_errors"] += 1
            _LOG.warning("rejected state: %s", exc)
            return
        with self._lock:
            now = time.monotonic()
            if self._state is not None:
                gap = now - self._state_wall
                self._state_interval = gap if self._state_interval is None else 0.9 * self._state_interval + 0.1 * gap
            self._state = state
            self._state_wall = now
            self._state_decode_ms = (now - received) * 1e3
            self._state_arrived.notify_all()

    def _on_setpoint(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        try:
            setpoint = messages.decode(sample.payload.to_bytes(), messages.Setpoint, key=str(sample.key_expr))
        except WireError as exc:
            self._refuse(f"invalid setpoint: {exc}")
            return
        with self._lock:
            active = self._setpoint
        reason = self.settings.setpoints.refusal(
            setpoint, now - self._last_setpoint_wall, robot=self.robot, active=active
        )
        if reason is not None:
            self._refuse(reason, setpoint.seq)
            return
        with self._lock:
            # a trajectory starts when it arrives (robot time), unless the sender said when; a flip
            # without height gets the boost its turn needs
            setpoint = starting_at(setpoint, self._state.t if self._state is not None else 0.0)
            self._setpoint = setpoint
            kind = setpoint.trajectory.kind if setpoint.trajectory is not None else "hold"
            self._setpoint_status = f"accepted {kind} at ({setpoint.position[0]:.2f}, {setpoint.position[1]:.2f})"
            self._setpoint_seq = setpoint.seq
        self._last_setpoint_wall = now
        _LOG.info("setpoint %s", self._setpoint_status)

    def _refuse(self, reason: str, seq: int = 0) -> None:
        self.counts["setpoints_refused"] += 1
        with self._lock:
            self._setpoint_status = f"refused: {reason}"
            self._setpoint_seq = seq
        _LOG.warning("setpoint refused: %s", reason)

    def _on_set_params(self, query: zenoh.Query) -> None:
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b"{}"
            request = messages.decode(payload or b"{}", messages.CommandRequest)
            with self._lock:  # staged: the loop applies it before its next update (never mid-solve)
                base = self._pending_config if self._pending_config is not None else self.mpc.config
                new_config, changes = apply_params(base, dict(request.params), self.settings)
                self._pending_config = new_config
            for key, old, new in changes:
                _LOG.info("set_params %s: %g → %g (by %s)", key, old, new, request.operator or "unknown")
            reply = messages.CommandReply(ok=True, detail={k: new for k, _, new in changes})
        except WireError as exc:
            self.counts["decode_errors"] += 1
            reply = messages.CommandReply(ok=False, error=f"bad request: {exc}")
        except ValueError as exc:
            reply = messages.CommandReply(ok=False, error=str(exc))
        query.reply(query.key_expr, messages.encode(reply))

    # The loop ---------------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()

    def run(self, duration: float | None = None) -> None:
        """Replan at the configured rate until :meth:`stop` (or ``duration`` s of wall time)."""
        period = 1.0 / self.mpc.config.rate_hz
        heap.settle()  # see the module docstring
        start = time.monotonic()
        next_t = start
        waiting_since: float | None = start
        last_state_seq = -1
        seq = 0
        while not self._stop.is_set():
            now = time.monotonic()
            if duration is not None and now - start >= duration:
                break
            if now < next_t:
                time.sleep(min(next_t - now, 0.05))
                continue
            tick = next_t
            state, state_wall, decode_ms, setpoint, setpoint_status = self._next_state(last_state_seq, period)
            now = time.monotonic()
            if state is None or now - state_wall > self.settings.state.timeout_s:
                if waiting_since is None:
                    waiting_since = now
                    _LOG.warning("state stream stale; not planning until it resumes")
                elif now - waiting_since > 2.0:
                    _LOG.info("waiting for state on %s", topics.key(self.robot_id, "state"))
                    waiting_since = now - 1e-9
                continue
            if waiting_since is not None:
                _LOG.info("state received (t = %.3f s): planning", state.t)
                waiting_since = None
            if state.seq == last_state_seq:
                continue  # nothing new to plan from
            last_state_seq = state.seq
            # the next tick just before the state one period on (locked to the stream's phase), never
            # later than the rate's own grid (a stream slower or more irregular than 2× the rate would
            # otherwise stretch the period by the waits)
            next_t = min(tick + period, state_wall + period - WAKE_LEAD_S)
            seq += 1
            waited = {"state_decode": decode_ms, "state_wait": max(time.monotonic() - state_wall, 0.0) * 1e3}
            self._update(state, state_wall, setpoint, setpoint_status, seq, waited)

    def _next_state(
        self, last_seq: int, period: float
    ) -> tuple[messages.State | None, float, float, messages.Setpoint, tuple[str, int]]:
        """The state to plan from at a tick, its receive time, its decode ms, the setpoint and its
        verdict: a state that arrives within ``period`` if none is unplanned, or if the next one is
        due within half a period (the lowlevel publishes faster than the MPC plans: planning from
        the one waiting in the slot would add its age, up to a state interval, to the plan's
        latency); else the one waiting."""
        with self._lock:
            wall = self._state_wall
            if self._state is None or self._state.seq == last_seq:
                timeout = period
            else:
                interval = self._state_interval if self._state_interval is not None else math.inf
                due_s = wall + interval - time.monotonic()  # until the next state is expected
                timeout = min(period, due_s + 0.5 * interval) if due_s <= 0.5 * period else 0.0
            if timeout > 0.0:
                self._state_arrived.wait_for(lambda: self._state_wall > wall, timeout=timeout)
            return (
                self._state,
                self._state_wall,
                self._state_decode_ms,
                self._setpoint,
                (self._setpoint_status, self._setpoint_seq),
            )

    def _update(
        self,
        state: messages.State,
        state_wall: float,
        setpoint: messages.Setpoint,
        setpoint_status: tuple[str, int],
        seq: int,
        service_ms: dict[str, float] | None = None,
    ) -> None:
        """Plan from ``state`` (received at monotonic ``state_wall``) and publish plan and stats;
        ``setpoint_status`` is the verdict on the last setpoint and that setpoint's ``seq``.
        ``service_ms``: the service's own stages before the update (``state_decode``, ``state_wait``),
        sent with the MPC's in ``MpcStats.stages_ms`` together with ``plan_encode`` and ``plan_put``
        (:data:`SERVICE_STAGES`)."""
        verdict, verdict_seq = setpoint_status
        # One reference per setpoint, fed every state: a flip turns at the lift-off it sees.
        if self._reference is None or self._reference.setpoint is not setpoint:
            self._reference = SetpointReference(setpoint, z=self.settings.state.initial_height)
        reference = self._reference
        reference.observe(state)
        with self._lock:
            pending, self._pending_config = self._pending_config, None
        try:
            if pending is not None:
                self.mpc.config = pending
            result = self.mpc.update(state, reference)
        except Exception as exc:  # a failed update must never take the service down
            self.counts["update_errors"] += 1
            _LOG.exception("MPC update failed (state seq %d); no plan published", state.seq)
            stats = messages.MpcStats(
                t=state.t,
                seq=seq,
                state_seq=state.seq,
                solve_ms=0.0,
                status=update_error(exc),
                qp_failures=self.counts["qp_failures"],
                flagged=True,
                setpoint_status=verdict,
                setpoint_seq=verdict_seq,
            )
            self._pub_stats.put(messages.encode(stats))
            return
        if result.qp_status == QpStatus.INTERRUPTED:
            # OSQP swallows a SIGINT that lands inside a solve: honour it here.
            _LOG.info("solver interrupted: stopping")
            self.stop()
        if result.flagged:
            self.counts["qp_failures"] += 1
        if result.qp_file:
            _LOG.warning("QP %s at t = %.3f s saved to %s (archer log qp)", result.qp_status, state.t, result.qp_file)
        publish_start = time.monotonic()
        try:
            fields = result.plan_fields()
            fields["deadline"] = self.mpc.config.plan_deadline(state.t, publish_start - state_wall)
            fields |= reference.plan_fields(state.t)  # the flip's phase and next trigger: the lowlevel fires them
            payload = messages.encode(messages.Plan(seq=seq, state_seq=state.seq, **fields))
            put_start = time.monotonic()
            self._pub_plan.put(payload)
            self.counts["plans"] += 1
        except WireError as exc:
            _LOG.error("plan not published (seq %d): %s", seq, exc)
            put_start = time.monotonic()
        put_end = time.monotonic()
        stats_fields = result.stats_fields()
        stats_fields["stages_ms"] = {
            **stats_fields["stages_ms"],
            **(service_ms or {}),
            "plan_encode": (put_start - publish_start) * 1e3,
            "plan_put": (put_end - put_start) * 1e3,
        }
        stats = messages.MpcStats(
            t=state.t,
            seq=seq,
            state_seq=state.seq,
            qp_failures=self.counts["qp_failures"],
            setpoint_status=verdict,
            setpoint_seq=verdict_seq,
            **stats_fields,
        )
        self._pub_stats.put(messages.encode(stats))
        self.counts["stats"] += 1

    def close(self) -> None:
        for entity in (*self._entities, self._pub_plan, self._pub_stats):
            entity.undeclare()
