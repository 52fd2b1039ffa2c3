"""The lowlevel process on Zenoh: :class:`lowlevel.loop.LowlevelLoop` plus its wire.

- subscribes ``plan`` (decoded and validated; bad payloads are counted in
  ``LowlevelStatus.decode_errors``, never crash the loop);
- answers ``cmd/arm|disarm|estop|reset`` (complete queryables, a ``CommandReply``) and the ``estop`` put;
- publishes ``state`` every ``state_decimation`` cycles (200 Hz at 1 kHz, DROP),
  ``truth`` at the same rate when the backend has a ground truth (the twin),
  ``lowlevel/status`` at ``status_rate_hz`` and on every supervisor transition (BLOCK),
  through :class:`lowlevel.publisher.Handoff` (the loop thread encodes and queues, a thread per key
  calls Zenoh: a peer that stops reading never stalls the loop; drops in ``publish_dropped``);
- declares ``alive/lowlevel`` and watches ``alive/service``: the service's token
  vanishing sends the supervisor to SAFE at once (a hung service is caught by the
  plan deadline instead);
- when the backend has a CAN tap (``canopen`` with ``record_can``; the twin has none),
  publishes the frames the master sent and received as :class:`~core.messages.CanFrames`
  on ``lowlevel/can`` every ``can_period`` s of robot time (20 Hz, DROP: the loop never
  waits for a subscriber; a lost batch shows as a ``seq`` gap and in ``total``), and a last
  batch after the backend closed;
- subscribes ``recorder/status``: ``LowlevelStatus.recording`` is the latest
  :class:`~core.messages.RecorderStatus`'s ``recording``, False when none arrived within
  ``recorder_timeout`` s (wall clock; the recorder publishes every second and on change);
- subscribes ``setpoint`` and gives the controller the trajectory of every setpoint the
  service accepts (:meth:`~lowlevel.controller.LowlevelController.set_trajectory`; ``None``
  for a held position): a flip's foot boost and the tilt limit's reference need it.

The loop runs on the calling thread; Zenoh callbacks only hand data over (decoded and
checked), the loop thread applies them between cycles.

Flips: one timing in two processes
----------------------------------
The service and the lowlevel each run a :class:`core.trajectory.FlipTimer` for a flip
setpoint (the service for the reference it plans to, the lowlevel for the foot boost and
the tilt limit). A one-hop disagreement between them is a failed flip (the turn planned in
an unboosted flight) and a tilt FAULT, so the node keeps them in step:

1. *Same setpoints.* The wire's decode, then the service's own acceptance test
   (:meth:`service.settings.SetpointSettings.refusal`, which the service calls too): the
   rate limit (``setpoints.max_rate_hz``, counted from the last accepted setpoint, wall
   clock at arrival), then the workspace box of ``configs/service.toml``. A refused
   setpoint changes nothing here either. Undecodable payloads count in
   ``LowlevelStatus.decode_errors``.
2. *Same t0.* A trajectory sent with ``t0 = 0`` starts "when it arrives"
   (:func:`service.settings.starting_at`, as in the service): the service takes
   the ``t`` of the newest state it has received, the node the ``t`` of the newest state it
   has published — the same state unless one is still in flight at that instant, or one
   process handles the setpoint late (a starved Zenoh thread). A sender that sets ``t0``
   itself (the dashboard does: its newest state's ``t``) gives both exactly the same ``t0``.
3. *Same contact events.* Both timers fold in the lowlevel's estimated contact: the
   controller's at every cycle, the service's from the states it plans from (every
   ``mpc.rate_hz``, a subset of the published stream). They find the same lift-offs and
   touchdowns, the service a little later (≤ one MPC period), with two exceptions: a
   lift-off just before ``t0 + at`` that the controller ignores but the service, seeing it
   after ``t0 + at``, counts; and a flicker of the estimated contact shorter than the
   service's sampling, which only the controller sees.
   The node closes both (:class:`FlipFollower`): it keeps the published states (``seq``,
   ``t``, ``contact``), replays into a mirror timer exactly the states each plan says it
   started from (``Plan.state_seq``), and gives the controller's timer the mirror's events,
   no more and no fewer, at the controller's own times of those edges. Counted in
   :attr:`LowlevelNode.flip_adjustments` and logged. The plan is ≥ one MPC period behind,
   so for that long the foot may act on an event the service did not count.

Left: what the service refuses is decided on its side only; a setpoint arriving within a
fraction of a millisecond of the rate-limit boundary could be accepted by one process and
refused by the other (a sender pacing setpoints ≥ 1/max_rate_hz apart never meets it). The
mirror runs on this node's ``t0``: when the service's differs (``t0 = 0`` and a state in
flight, or the setpoint handled late) and a lift-off falls between the two, they still
disagree by a hop (a sender's own ``t0`` avoids it). A flicker the service *does* see is
a false event for both: measured on a starved loop (the 1 kHz loop at 6–30 ms periods), a
false touchdown ~40 ms into the prepare flight and a false lift-off ~15 ms later start the
turn in an unboosted flight (the flip fails). That needs a debounce in
:class:`core.trajectory.FlipTimer` (a flight or stance shorter than a hop's cannot be one)
or a steadier contact estimate, not this node.
"""

from __future__ import annotations

import logging
import math
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import msgspec
import zenoh

from core import messages, topics
from core.errors import WireError
from core.trajectory import FlipTimer
from lowlevel.can_tap import CanTap
from lowlevel.errors import LowlevelError
from lowlevel.loop import LOOP_VERBS, LowlevelLoop
from lowlevel.publisher import Handoff
from service.settings import SetpointSettings, load_service_settings, starting_at

_LOG = logging.getLogger("archer.lowlevel")
#: s without a ``recorder/status`` after which ``LowlevelStatus.recording`` is False.
RECORDER_STATUS_TIMEOUT = 3.0
#: Rate of the ``lowlevel/can`` batches, Hz (robot time).
CAN_RATE_HZ = 20.0
#: Published states kept to replay what the service planned from (2 s at 200 Hz).
STATE_HISTORY = 400
#: Contact edges the loop remembers (its own times of them).
EDGE_HISTORY = 16


#: A :class:`FlipTimer`'s events in their order (a flip without ``height`` has only the turn).
_BOOSTED_EVENTS = ("t_prepare", "t_boost", "t_start")
_PLAIN_EVENTS = ("t_start",)


def _events(timer: FlipTimer) -> tuple[str, ...]:
    return _BOOSTED_EVENTS if timer.boosted else _PLAIN_EVENTS


def _count(timer: FlipTimer) -> int:
    """How many of the timer's events have happened."""
    n = 0
    for name in _events(timer):
        if getattr(timer, name) is None:
            break
        n += 1
    return n


@dataclass(frozen=True, slots=True)
class FlipAdjustment:
    """What :meth:`FlipFollower.follow` did to the controller's timer: ``"followed"`` (took the service's
    events ``events``, at the controller's own times of those edges) or ``"reverted"`` (dropped events the
    service will never count); ``service_t`` the time the service saw the edge, or its newest observed state."""

    kind: Literal["followed", "reverted"]
    events: tuple[str, ...]
    service_t: float


class FlipFollower:
    """Keeps the controller's flip timer on the service's flip events (module doc, point 3).

    Fed by the loop thread with the states it publishes (:meth:`published`) and its own
    contact edges (:meth:`edge`), and from any thread with the ``state_seq`` of every plan
    (:meth:`planned`: the states the service planned from, hence the ones its timer
    observed). :meth:`follow` replays those into a mirror of the service's timer, then makes
    the controller's timer have the service's events, no more and no fewer:

    - the service counted an edge the controller did not (a lift-off just before ``t0 + at``,
      which the service sees after it): the controller takes it, at its own time of that edge;
    - the controller counted an edge and the service, having observed a later state, did not
      (the estimated contact flickered between two of the service's samples: a false
      touchdown and lift-off within ~15 ms, seen on a starved loop in the prepare flight):
      the controller drops it and waits for the next real edge, as the service does.
    """

    def __init__(self, history: int = STATE_HISTORY) -> None:
        self._published: deque[tuple[int, float, bool]] = deque(maxlen=history)
        self._planned: deque[int] = deque(maxlen=history)  # appended by Zenoh threads: deque ops are atomic
        self._edges: deque[tuple[float, bool]] = deque(maxlen=EDGE_HISTORY)  # (t, contact after the edge)
        self.mirror: FlipTimer | None = None
        self._from_seq = 0
        self._observed_t = -math.inf

    def start(self, trajectory: messages.Trajectory | None, from_seq: int) -> None:
        """A new active trajectory (the very object the controller got), the service observing the
        states from about ``from_seq`` (the newest published when it arrived) on."""
        self.mirror = FlipTimer(trajectory) if trajectory is not None and trajectory.kind == "flip" else None
        self._from_seq = from_seq
        self._observed_t = -math.inf
        self._planned.clear()

    def published(self, seq: int, t: float, contact: bool) -> None:
        self._published.append((seq, t, contact))

    def edge(self, t: float, contact: bool) -> None:
        """The loop's estimated contact changed to ``contact`` at ``t`` (a touchdown if True)."""
        self._edges.append((t, contact))

    def planned(self, state_seq: int) -> None:
        self._planned.append(state_seq)

    @property
    def pending(self) -> bool:
        """Plans came in since the last :meth:`follow`."""
        return bool(self._planned)

    def _state(self, seq: int) -> tuple[float, bool] | None:
        """(t, contact) of the published state ``seq``, if still kept."""
        history = self._published
        if not history:
            return None
        index = seq - history[0][0]
        if 0 <= index < len(history) and history[index][0] == seq:  # consecutive seqs: direct
            return history[index][1], history[index][2]
        for s, t, contact in reversed(history):  # a state that failed to publish left a gap
            if s == seq:
                return t, contact
        return None

    def _own_edge(self, service_t: float, touchdown: bool) -> float:
        """The loop's time of the edge the service saw at ``service_t`` (the latest such edge before it)."""
        own = [t for t, contact in self._edges if contact == touchdown and t <= service_t]
        return own[-1] if own else service_t

    def follow(self, timer: FlipTimer | None) -> FlipAdjustment | None:
        """Replay the planned-from states into the mirror, then give ``timer`` (the controller's, for the
        same trajectory) the mirror's events (class doc). Returns what changed, if anything."""
        mirror = self.mirror
        if mirror is None:
            self._planned.clear()
            return None
        while self._planned:
            state_seq = self._planned.popleft()
            if state_seq >= self._from_seq:
                state = self._state(state_seq)
                if state is not None:
                    mirror.observe(*state)
                    self._observed_t = max(self._observed_t, state[0])
        if timer is None or timer.traj is not mirror.traj:
            return None
        names = _events(timer)
        n_service, n_own = _count(mirror), _count(timer)
        if n_service > n_own:
            for name in names[n_own:n_service]:
                setattr(timer, name, self._own_edge(getattr(mirror, name), touchdown=name == "t_boost"))
            return FlipAdjustment("followed", names[n_own:n_service], getattr(mirror, names[n_service - 1]))
        if n_own > n_service and self._observed_t > getattr(timer, names[n_service]):
            for name in names[n_service:n_own]:
                setattr(timer, name, None)
            return FlipAdjustment("reverted", names[n_service:n_own], self._observed_t)
        return None


class LowlevelNode:
    """Wire a :class:`LowlevelLoop` to a Zenoh session for robot ``robot_id``."""

    def __init__(
        self,
        loop: LowlevelLoop,
        session: zenoh.Session,
        *,
        robot_id: str = topics.DEFAULT_ROBOT_ID,
        status_rate_hz: float = 20.0,
        publish_truth: bool = True,
        can_rate_hz: float = CAN_RATE_HZ,
        recorder_timeout: float = RECORDER_STATUS_TIMEOUT,
        setpoint_settings: SetpointSettings | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        for name, value in (("can_rate_hz", can_rate_hz), ("recorder_timeout", recorder_timeout)):
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
                raise LowlevelError(f"lowlevel node: {name} must be a finite number > 0, got {value!r}")
        self.loop = loop
        self.session = session
        self.robot_id = topics.validate_robot_id(robot_id)
        self.status_period = 1.0 / status_rate_hz
        self.publish_truth = publish_truth
        self.can_period = 1.0 / can_rate_hz
        self.recorder_timeout = float(recorder_timeout)
        self._clock = clock
        self.decode_errors = 0
        #: Command and recorder-status payloads rejected (in ``LowlevelStatus.decode_errors`` with the plans).
        self.command_errors = 0
        self.counts = {"state": 0, "truth": 0, "lowlevel_status": 0, "lowlevel_can": 0}
        #: CAN frames published on ``lowlevel/can`` (and dropped by the tap when its buffer was full).
        self.can_frames = 0
        self.can_dropped = 0
        tap = getattr(loop.backend, "can_tap", None)
        self.can_tap: CanTap | None = tap if isinstance(tap, CanTap) else None
        self._can_seq = 0
        self._recorder: tuple[bool, float] | None = None
        # Setpoints: the service's rules (configs/service.toml; the service's `--set service.*` overrides are
        # not seen here: pass `setpoint_settings`), checked on arrival, applied by the loop.
        self.setpoint_settings = (
            setpoint_settings if setpoint_settings is not None else load_service_settings().setpoints
        )
        self.setpoints_accepted = 0
        self.setpoints_refused = 0
        #: Why the last setpoint was accepted / refused (as the service says it).
        self.setpoint_status = "no setpoint yet"
        self._setpoint_lock = threading.Lock()
        self._pending_setpoint: tuple[messages.Setpoint, int] | None = None
        self._last_setpoint_wall = -math.inf
        self.active_setpoint: messages.Setpoint | None = None
        # The flip's two timers (module doc, point 3).
        self._last_state: tuple[int, float] = (0, 0.0)  # (seq, t) of the newest published state
        self.flip_follower = FlipFollower()
        #: Times the controller's flip timer was made to agree with the service's (module doc, point 3).
        self.flip_adjustments = 0
        self._flip_logged: tuple[FlipTimer | None, int] = (None, 0)  # the timer and how many of its events logged
        self._stop = threading.Event()
        self._service_seen = False
        key = lambda name: topics.key(self.robot_id, name)  # noqa: E731
        drop, block = zenoh.CongestionControl.DROP, zenoh.CongestionControl.BLOCK
        self._pub_state = session.declare_publisher(key("state"), congestion_control=drop)
        self._pub_truth = session.declare_publisher(key("truth"), congestion_control=drop)
        self._pub_status = session.declare_publisher(key("lowlevel_status"), congestion_control=block)
        self._pub_can = (
            session.declare_publisher(key("lowlevel_can"), congestion_control=drop) if self.can_tap else None
        )
        publishers = {"state": self._pub_state, "truth": self._pub_truth, "lowlevel_status": self._pub_status}
        publishers |= {"lowlevel_can": self._pub_can} if self._pub_can is not None else {}
        #: The loop thread's only way to Zenoh (module doc); its ``dropped`` counts are in the status.
        self.handoff = Handoff(publishers)
        self._subs = [
            session.declare_subscriber(key("plan"), self._on_plan),
            session.declare_subscriber(key("recorder_status"), self._on_recorder_status),
            session.declare_subscriber(key("setpoint"), self._on_setpoint),
            session.declare_subscriber(topics.estop_key(self.robot_id), self._on_estop),
        ]
        self._queryables = [
            session.declare_queryable(topics.cmd_key(self.robot_id, verb), self._make_handler(verb), complete=True)
            for verb in LOOP_VERBS
        ]
        self._token = session.liveliness().declare_token(topics.alive_key(self.robot_id, "lowlevel"))
        self._alive_sub = session.liveliness().declare_subscriber(
            topics.alive_key(self.robot_id, "service"), self._on_service_alive, history=True
        )

    # Callbacks (Zenoh threads) ------------------------------------------------------
    def _on_plan(self, sample: zenoh.Sample) -> None:
        try:  # a payload beyond the Plan's byte limit is refused before it is copied or parsed
            plan = messages.decode(sample.payload, messages.Plan, key=str(sample.key_expr))
        except WireError as exc:
            self.decode_errors += 1
            self.loop.plan_errors += 1
            _LOG.warning("rejected plan: %s", exc)
            return
        self.flip_follower.planned(plan.state_seq)  # the service observed that state
        self.loop.submit_plan(plan)

    def _on_setpoint(self, sample: zenoh.Sample) -> None:
        """Decode and check as the service does (module doc); the loop applies what passes."""
        now = self._clock()
        try:
            setpoint = messages.decode(sample.payload, messages.Setpoint, key=str(sample.key_expr))
        except WireError as exc:
            self.decode_errors += 1
            self.command_errors += 1
            self._refuse_setpoint(f"invalid setpoint: {exc}")
            return
        reason = self.setpoint_settings.refusal(setpoint, now - self._last_setpoint_wall, robot=self.loop.robot)
        if reason is not None:
            self._refuse_setpoint(reason)
            return
        seq, state_t = self._last_state
        setpoint = starting_at(setpoint, state_t)  # when it arrives, as the service reads it
        with self._setpoint_lock:
            self._pending_setpoint = (setpoint, seq)
        self._last_setpoint_wall = now
        self.setpoints_accepted += 1
        kind = setpoint.trajectory.kind if setpoint.trajectory is not None else "hold"
        self.setpoint_status = f"accepted {kind} at ({setpoint.position[0]:.2f}, {setpoint.position[1]:.2f})"
        _LOG.info("setpoint %s", self.setpoint_status)

    def _refuse_setpoint(self, reason: str) -> None:
        self.setpoints_refused += 1
        self.setpoint_status = f"refused: {reason}"
        _LOG.warning("setpoint refused: %s", reason)

    def _on_recorder_status(self, sample: zenoh.Sample) -> None:
        try:
            status = messages.decode(sample.payload, messages.RecorderStatus, key=str(sample.key_expr))
        except WireError as exc:
            self.decode_errors += 1
            self.command_errors += 1
            _LOG.warning("rejected recorder status: %s", exc)
            return
        self._recorder = (status.recording, self._clock())

    @property
    def recording(self) -> bool:
        """The recorder said it is recording, within the last ``recorder_timeout`` s."""
        latest = self._recorder
        return latest is not None and latest[0] and self._clock() - latest[1] <= self.recorder_timeout

    def _on_estop(self, sample: zenoh.Sample) -> None:
        request: messages.CommandRequest | None = None  # E-STOP by put: as cmd/estop, even unreadable
        try:
            request = messages.decode(sample.payload, messages.CommandRequest, key=str(sample.key_expr))
        except WireError as exc:  # counted as a decode error
            self.decode_errors += 1
            _LOG.warning("E-STOP put, unreadable payload (stopping anyway): %s", exc)
        _LOG.warning("estop (put): %s", self.loop.command("estop", request))

    def _make_handler(self, verb: str) -> Callable[[zenoh.Query], None]:
        def handle(query: zenoh.Query) -> None:
            request: messages.CommandRequest | None = None
            if query.payload is not None and query.payload.to_bytes().strip():
                try:
                    request = messages.decode(query.payload.to_bytes(), messages.CommandRequest)
                except WireError as exc:
                    self.decode_errors += 1
                    self.command_errors += 1
                    reply = messages.CommandReply(
                        ok=False, error=f"bad request: {exc}", state=self.loop.supervisor.state
                    )
                    query.reply(query.key_expr, messages.encode(reply))
                    return
            reply = self.loop.command(verb, request)
            _LOG.info("cmd/%s → %s %s", verb, "ok" if reply.ok else "refused", reply.error or reply.state)
            query.reply(query.key_expr, messages.encode(reply))

        return handle

    def _on_service_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._service_seen = True
        elif sample.kind == zenoh.SampleKind.DELETE and self._service_seen:
            _LOG.warning("service liveliness lost")
            self.loop.service_lost()

    # The loop ---------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()

    def run(self, duration: float | None = None) -> None:
        """Run cycles until :meth:`stop` (or ``duration`` s of robot time); always ends with torque off:
        :meth:`_shutdown` disables the drives first, then runs the other steps each on its own (a failing
        one, e.g. a closed session, is logged and skips nothing); the first failure is raised afterwards
        unless the loop itself raised."""
        failed = True
        try:
            self._cycles(duration)
            failed = False
        finally:
            errors = self._shutdown()
        if errors and not failed:
            raise LowlevelError(f"lowlevel shutdown: {len(errors)} step(s) failed, first: {errors[0]}") from errors[0]

    def _cycles(self, duration: float | None) -> None:
        loop = self.loop
        decimation = loop.config.state_decimation
        loop.start()
        seq = 0
        next_status = 0.0
        next_can = 0.0
        last_state = ""
        contact = False
        while not self._stop.is_set():
            if self._pending_setpoint is not None:
                self._apply_setpoint()
            result = loop.cycle()
            if duration is not None and result.t >= duration:
                break
            was, contact = contact, result.command.info.contact  # (building the Estimate costs ~30 µs)
            if was != contact:
                self.flip_follower.edge(result.t, contact)
            seq += 1
            if seq % decimation == 0:
                self._publish_state(seq // decimation, result.t)
            if self.flip_follower.pending:
                self._follow_service()
            if loop.controller.flip is not None:
                self._log_flip_events()
            if result.t >= next_status or result.state != last_state:
                self._publish_status()
                next_status = result.t + self.status_period
                last_state = result.state
            if self.can_tap is not None and result.t >= next_can:
                self._publish_can(result.t)
                next_can = result.t + self.can_period

    def _shutdown(self) -> list[Exception]:
        """Torque off first, then the rest, each step on its own (:meth:`run`); the steps' exceptions."""
        loop = self.loop
        steps: list[tuple[str, Callable[[], object]]] = [
            ("disable the drives", lambda: loop.backend.set_enabled(False)),
            ("disarm", lambda: loop.supervisor.disarm(loop.t, "lowlevel stopping")),
            ("publish the last status", self._publish_status),
            ("close the backend", loop.backend.close),
        ]
        if self.can_tap is not None:
            steps.append(("publish the last CAN batch", lambda: self._publish_can(loop.t)))
        errors: list[Exception] = []
        for what, step in steps:
            try:
                step()
            except Exception as exc:
                _LOG.exception("lowlevel shutdown: could not %s", what)
                errors.append(exc)
        return errors

    # Setpoints and the flip (loop thread) ---------------------------------------------------
    def _apply_setpoint(self) -> None:
        """Hand the newest accepted setpoint's trajectory to the controller (between cycles)."""
        with self._setpoint_lock:
            pending, self._pending_setpoint = self._pending_setpoint, None
        if pending is None:
            return
        setpoint, seq = pending
        traj = setpoint.trajectory
        self.active_setpoint = setpoint
        self.loop.controller.set_trajectory(traj)
        self.flip_follower.start(traj, seq)
        if traj is not None and traj.kind == "flip":
            armed = traj.t0 + traj.at
            _LOG.info("flip %s armed at t = %.3f s (t0 + at), height %.2f m", traj.axis, armed, traj.height)

    def _follow_service(self) -> None:
        timer = self.loop.controller.flip
        change = self.flip_follower.follow(timer)
        if change is not None and timer is not None:
            self.flip_adjustments += 1
            if change.kind == "followed":
                _LOG.warning(
                    "flip: the service counted %s (at t = %.3f s, t0 + at = %.3f s) which the loop ignored: following",
                    "/".join(change.events),
                    change.service_t,
                    timer.armed_at,
                )
            else:
                _LOG.warning(
                    "flip: the service, at t = %.3f s, never counted %s (a contact flicker between its samples): "
                    "dropped, waiting for the next real edge",
                    change.service_t,
                    "/".join(change.events),
                )
            self._flip_logged = (timer, _count(timer))

    def _log_flip_events(self) -> None:
        """Log each of the controller's flip events once (prepare lift-off, boost touchdown, turn lift-off)."""
        timer = self.loop.controller.flip
        if timer is None:
            return
        events = (("prepare flight", timer.t_prepare), ("boost stance", timer.t_boost), ("turn", timer.t_start))
        seen = [(name, t) for name, t in events if t is not None]
        logged_timer, logged = self._flip_logged
        if logged_timer is timer and logged == len(seen):
            return
        for name, t in seen[logged if logged_timer is timer else 0 :]:
            _LOG.info("flip: %s from t = %.3f s", name, t)
        self._flip_logged = (timer, len(seen))

    def _publish_state(self, seq: int, t: float) -> None:
        try:
            state = self.loop.controller.estimate.to_message(seq)
            self.handoff.put("state", messages.encode(state))
            self._last_state = (seq, state.t)
            self.flip_follower.published(seq, state.t, state.contact)
            self.counts["state"] += 1
            if self.publish_truth:
                truth = self.loop.backend.truth()
                if truth is not None:
                    self.handoff.put("truth", messages.encode(truth.to_message(seq)))
                    self.counts["truth"] += 1
        except WireError as exc:  # an estimate outside the wire's bounds: report, keep running
            _LOG.warning("state not published at t=%.3f: %s", t, exc)

    def _publish_status(self) -> None:
        status = msgspec.structs.replace(
            self.loop.status(),
            decode_errors=self.loop.plan_errors + self.command_errors,
            recording=self.recording,
            publish_dropped=self.handoff.dropped_total,
            mocap_samples=getattr(self.loop.backend, "mocap_samples", 0),
        )
        self.handoff.put("lowlevel_status", messages.encode(status))
        self.counts["lowlevel_status"] += 1

    def _publish_can(self, t: float) -> None:
        """Drain the CAN tap into one ``lowlevel/can`` batch (also when empty: a steady 20 Hz channel)."""
        tap = self.can_tap
        if tap is None:
            return
        batch = tap.drain()
        self._can_seq += 1
        msg = messages.CanFrames.pack(
            batch.records, seq=self._can_seq, t=t, channel=tap.channel, dropped=batch.dropped, total=batch.total
        )
        self.handoff.put("lowlevel_can", messages.encode(msg))
        self.counts["lowlevel_can"] += 1
        self.can_frames += batch.count
        self.can_dropped += batch.dropped
        if batch.dropped:
            _LOG.warning("CAN tap full: %d frames not recorded (%d so far)", batch.dropped, self.can_dropped)

    def close(self, flush_timeout: float = 1.0) -> None:
        """Publish what the hand-off holds (≤ ``flush_timeout`` s), then undeclare each entity (failures logged;
        a publisher whose lane is still inside ``put`` is left to the session's close)."""
        self.handoff.close(flush_timeout)
        entities: list[Any] = [*self._subs, *self._queryables, self._alive_sub, self._token]
        entities += self.handoff.idle_publishers()
        for entity in entities:
            try:
                entity.undeclare()
            except zenoh.ZError as exc:
                _LOG.warning("lowlevel node close: %s", exc)


def install_signal_handlers(node: LowlevelNode) -> None:
    """SIGINT/SIGTERM stop the loop cleanly (torque off, final status published)."""

    def handler(signum: int, frame: Any) -> None:
        node.stop()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
