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
- never sees a setpoint: a flip's phase is the service's (its plans carry the phase and the next
  trigger, ``Plan.flip_*``), and the controller fires what the newest fresh plan names on its
  own contact edges (:mod:`lowlevel.flip_order`). No setpoint subscription, no ``service`` import.

The loop runs on the calling thread; Zenoh callbacks only hand data over (decoded and
checked), the loop thread applies them between cycles.
"""

from __future__ import annotations

import logging
import math
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

import msgspec
import zenoh

from core import messages, topics
from core.errors import WireError
from core.publishers import declare_publisher
from lowlevel.can_tap import CanTap
from lowlevel.errors import LowlevelError
from lowlevel.loop import LOOP_VERBS, LowlevelLoop
from lowlevel.publisher import Handoff

_LOG = logging.getLogger("archer.lowlevel")
#: s without a ``recorder/status`` after which ``LowlevelStatus.recording`` is False.
RECORDER_STATUS_TIMEOUT = 3.0
#: Rate of the ``lowlevel/can`` batches, Hz (robot time).
CAN_RATE_HZ = 20.0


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
        self.can_tap: CanTap | None = loop.backend.can_tap
        self._can_seq = 0
        self._recorder: tuple[bool, float] | None = None
        self._stop = threading.Event()
        self._service_seen = False
        key = lambda name: topics.key(self.robot_id, name)  # noqa: E731
        publisher = lambda name: declare_publisher(session, self.robot_id, name)  # noqa: E731
        self._pub_state = publisher("state")
        self._pub_truth = publisher("truth")
        self._pub_status = publisher("lowlevel_status")
        self._pub_can = publisher("lowlevel_can") if self.can_tap else None
        publishers = {"state": self._pub_state, "truth": self._pub_truth, "lowlevel_status": self._pub_status}
        publishers |= {"lowlevel_can": self._pub_can} if self._pub_can is not None else {}
        #: The loop thread's only way to Zenoh (module doc); its ``dropped`` counts are in the status.
        self.handoff = Handoff(publishers)
        self._subs = [
            session.declare_subscriber(key("plan"), self._on_plan),
            session.declare_subscriber(key("recorder_status"), self._on_recorder_status),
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
        self.loop.submit_plan(plan)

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
        while not self._stop.is_set():
            result = loop.cycle()
            if duration is not None and result.t >= duration:
                break
            seq += 1
            if seq % decimation == 0:
                self._publish_state(seq // decimation, result.t)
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

    def _publish_state(self, seq: int, t: float) -> None:
        try:
            state = self.loop.controller.estimate.to_message(seq)
            self.handoff.put("state", messages.encode(state))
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
            mocap_samples=self.loop.backend.mocap_samples,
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
