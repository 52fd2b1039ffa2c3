"""The lowlevel process on Zenoh: :class:`lowlevel.loop.LowlevelLoop` plus its wire.

- subscribes ``plan`` (decoded and validated; bad payloads are counted in
  ``LowlevelStatus.decode_errors``, never crash the loop);
- answers ``cmd/arm|disarm|estop|reset`` (queryables replying a ``CommandReply``);
- publishes ``state`` every ``state_decimation`` cycles (200 Hz at 1 kHz, DROP),
  ``truth`` at the same rate when the backend has a ground truth (the twin),
  ``lowlevel/status`` at ``status_rate_hz`` and on every supervisor transition (BLOCK);
- declares ``alive/lowlevel`` and watches ``alive/service``: the service's token
  vanishing sends the supervisor to SAFE at once (a hung service is caught by the
  plan deadline instead).

The loop runs on the calling thread; Zenoh callbacks only hand data over.
"""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Callable
from typing import Any

import msgspec
import zenoh

from core import messages, topics
from core.errors import WireError
from lowlevel.loop import LOOP_VERBS, LowlevelLoop

_LOG = logging.getLogger("archer.lowlevel")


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
    ) -> None:
        self.loop = loop
        self.session = session
        self.robot_id = topics.validate_robot_id(robot_id)
        self.status_period = 1.0 / status_rate_hz
        self.publish_truth = publish_truth
        self.decode_errors = 0
        #: Command payloads rejected (reported in ``LowlevelStatus.decode_errors`` with the plans).
        self.command_errors = 0
        self.counts = {"state": 0, "truth": 0, "lowlevel_status": 0}
        self._stop = threading.Event()
        self._service_seen = False
        key = lambda name: topics.key(self.robot_id, name)  # noqa: E731
        drop, block = zenoh.CongestionControl.DROP, zenoh.CongestionControl.BLOCK
        self._pub_state = session.declare_publisher(key("state"), congestion_control=drop)
        self._pub_truth = session.declare_publisher(key("truth"), congestion_control=drop)
        self._pub_status = session.declare_publisher(key("lowlevel_status"), congestion_control=block)
        self._subs = [session.declare_subscriber(key("plan"), self._on_plan)]
        self._queryables = [
            session.declare_queryable(topics.cmd_key(self.robot_id, verb), self._make_handler(verb))
            for verb in LOOP_VERBS
        ]
        self._token = session.liveliness().declare_token(topics.alive_key(self.robot_id, "lowlevel"))
        self._alive_sub = session.liveliness().declare_subscriber(
            topics.alive_key(self.robot_id, "service"), self._on_service_alive, history=True
        )

    # Callbacks (Zenoh threads) ------------------------------------------------------
    def _on_plan(self, sample: zenoh.Sample) -> None:
        try:
            plan = messages.decode(sample.payload.to_bytes(), messages.Plan, key=str(sample.key_expr))
        except WireError as exc:
            self.decode_errors += 1
            self.loop.plan_errors += 1
            _LOG.warning("rejected plan: %s", exc)
            return
        self.loop.submit_plan(plan)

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
        """Run cycles until :meth:`stop` (or ``duration`` s of robot time); always ends with torque off."""
        loop = self.loop
        decimation = loop.config.state_decimation
        loop.start()
        seq = 0
        next_status = 0.0
        last_state = ""
        try:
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
        finally:
            loop.backend.set_enabled(False)
            loop.supervisor.disarm(loop.t, "lowlevel stopping")
            self._publish_status()
            loop.backend.close()

    def _publish_state(self, seq: int, t: float) -> None:
        try:
            self._pub_state.put(messages.encode(self.loop.controller.estimate.to_message(seq)))
            self.counts["state"] += 1
            if self.publish_truth:
                truth = self.loop.backend.truth()
                if truth is not None:
                    self._pub_truth.put(messages.encode(truth.to_message(seq)))
                    self.counts["truth"] += 1
        except WireError as exc:  # an estimate outside the wire's bounds: report, keep running
            _LOG.warning("state not published at t=%.3f: %s", t, exc)

    def _publish_status(self) -> None:
        status = self.loop.status()
        if self.command_errors:
            status = msgspec.structs.replace(status, decode_errors=status.decode_errors + self.command_errors)
        self._pub_status.put(messages.encode(status))
        self.counts["lowlevel_status"] += 1

    def close(self) -> None:
        entities: list[Any] = [*self._subs, *self._queryables, self._alive_sub, self._token]
        entities += [self._pub_state, self._pub_truth, self._pub_status]
        for entity in entities:
            entity.undeclare()


def install_signal_handlers(node: LowlevelNode) -> None:
    """SIGINT/SIGTERM stop the loop cleanly (torque off, final status published)."""

    def handler(signum: int, frame: Any) -> None:
        node.stop()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
