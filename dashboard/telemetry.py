"""The dashboard's intake: Zenoh callbacks that only decode and keep the latest message of each topic.

A callback does three things: decode the payload with
:func:`core.messages.decode`, store the result under its topic (replacing
the previous one), count it. An invalid payload is counted per topic and
its error kept for display, never raised. The render thread reads the
latest values with :meth:`Telemetry.latest`; all heavy work happens there,
at its own decimated rates, so a 1 kHz publisher costs one decode per
message here and nothing more.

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

#: Topics the dashboard reads (names of :data:`core.topics.TOPICS`).
SUBSCRIBED_TOPICS = ("state", "truth", "plan", "setpoint", "mpc_stats", "lowlevel_status")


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
        """Declare the subscribers (topics and liveliness) on ``session``; callbacks only call :meth:`ingest`."""
        for name in SUBSCRIBED_TOPICS:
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

    def close(self) -> None:
        """Undeclare the subscribers."""
        for sub in self._subscribers:
            sub.undeclare()
        self._subscribers.clear()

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

