"""The dashboard's intake: Zenoh callbacks that only decode and keep the latest message of each topic.

Two intake paths, both ending in :meth:`Telemetry.ingest` (decode with
:func:`core.messages.decode`, keep the result as the topic's latest, count
it; an invalid payload is counted per topic and its error kept for display,
never raised):

- latest-wins streams (:data:`SAMPLED_TOPICS`: ``state``, ``truth``, ``plan``,
  ``mpc/stats``, 100–200 Hz) go into a Zenoh ``RingChannel`` of one sample:
  Zenoh itself keeps only the newest, without running any Python per
  message, and the render thread's :meth:`Telemetry.poll` decodes that one
  at the scene rate. A Python callback per message cost ~6 % of a core at
  600 messages/s here before doing anything. Decode errors on these topics
  are therefore counted among the samples the dashboard looks at;
- low-rate streams where every message matters (:data:`EVERY_TOPICS`:
  ``lowlevel/status``, ``setpoint``, ``replay/status`` of ``archer replay``, ``preflight``) use
  a callback that decodes and stores each one.

Liveliness tokens under ``archer/<robot>/alive/*`` (subscribed with history,
so processes that were up before the dashboard are seen) are kept as a table
process → :class:`Liveness`.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import zenoh

from core import topics
from core.errors import WireError
from core.messages import decode

#: Latest-wins topics, sampled by :meth:`Telemetry.poll` (names of :data:`core.topics.TOPICS`).
SAMPLED_TOPICS = ("state", "truth", "plan", "mpc_stats")
#: Topics of which every message is decoded in a callback.
EVERY_TOPICS = ("lowlevel_status", "setpoint", "replay_status", "preflight")
SUBSCRIBED_TOPICS = SAMPLED_TOPICS + EVERY_TOPICS


@dataclass(frozen=True)
class Received:
    """The latest message of a topic and when it arrived (``time.monotonic()``, s)."""

    message: Any
    arrived: float
    count: int


@dataclass(frozen=True)
class Liveness:
    """A process's liveliness: ``alive`` and since when (``time.time()``, s)."""

    alive: bool
    since: float


class Telemetry:
    """Latest message per topic, decode-error counts, liveliness; fed by Zenoh callbacks."""

    def __init__(self, robot_id: str) -> None:
        self.robot_id = topics.validate_robot_id(robot_id)
        self._lock = threading.Lock()
        self._latest: dict[str, Received] = {}
        self._errors: dict[str, int] = dict.fromkeys(SUBSCRIBED_TOPICS, 0)
        self._last_error: str = ""
        self._alive: dict[str, Liveness] = {}
        self._subscribers: list[Any] = []
        self._rings: list[tuple[str, Any]] = []

    # ------------------------------------------------------------------ intake

    def ingest(self, name: str, payload: bytes, key: str | None = None) -> bool:
        """Decode ``payload`` as topic ``name``'s message and keep it; False (and counted) if invalid."""
        cls = topics.TOPICS[name].message_type
        try:
            msg = decode(payload, cls, key=key)
        except WireError as exc:
            with self._lock:
                self._errors[name] = self._errors.get(name, 0) + 1
                self._last_error = str(exc)
            return False
        now = time.monotonic()
        with self._lock:
            previous = self._latest.get(name)
            self._latest[name] = Received(msg, now, 1 if previous is None else previous.count + 1)
        return True

    def set_alive(self, process: str, alive: bool) -> None:
        with self._lock:
            self._alive[process] = Liveness(alive, time.time())

    # ------------------------------------------------------------------ zenoh

    def subscribe(self, session: zenoh.Session) -> None:
        """Declare the subscribers (topics and liveliness) on ``session``."""
        for name in SAMPLED_TOPICS:
            sub = session.declare_subscriber(topics.key(self.robot_id, name), zenoh.handlers.RingChannel(1))
            self._subscribers.append(sub)
            self._rings.append((name, sub.handler))
        for name in EVERY_TOPICS:
            key = topics.key(self.robot_id, name)
            self._subscribers.append(session.declare_subscriber(key, self._topic_callback(name)))
        self._subscribers.append(
            session.liveliness().declare_subscriber(
                topics.alive_keyexpr(self.robot_id), self._on_liveliness, history=True
            )
        )

    def _topic_callback(self, name: str) -> Any:
        def callback(sample: zenoh.Sample) -> None:
            self.ingest(name, sample.payload.to_bytes(), str(sample.key_expr))

        return callback

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        process = str(sample.key_expr).rsplit("/", 1)[-1]
        self.set_alive(process, sample.kind == zenoh.SampleKind.PUT)

    def poll(self) -> int:
        """Decode the newest sample waiting on each latest-wins topic (the render thread calls this); how many."""
        taken = 0
        for name, handler in self._rings:
            sample = handler.try_recv()
            if sample is not None:
                self.ingest(name, sample.payload.to_bytes(), str(sample.key_expr))
                taken += 1
        return taken

    def close(self) -> None:
        """Undeclare the subscribers."""
        for sub in self._subscribers:
            sub.undeclare()
        self._subscribers.clear()
        self._rings.clear()

    # ------------------------------------------------------------------ reading

    def latest(self, name: str) -> Received | None:
        with self._lock:
            return self._latest.get(name)

    def message(self, name: str) -> Any:
        """The latest message of ``name`` (a struct), or None."""
        received = self.latest(name)
        return None if received is None else received.message

    @property
    def decode_errors(self) -> Mapping[str, int]:
        with self._lock:
            return dict(self._errors)

    @property
    def last_decode_error(self) -> str:
        with self._lock:
            return self._last_error

    @property
    def liveliness(self) -> Mapping[str, Liveness]:
        with self._lock:
            return dict(self._alive)
