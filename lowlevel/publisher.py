"""The hand-off between the real-time loop and Zenoh: the loop never waits on the network.

:meth:`Handoff.put` (the loop thread) appends an already encoded payload to the key's
bounded queue and returns: it takes one lock held for a ``deque`` append, never a Zenoh
call. Each key has its own daemon thread (a *lane*) that takes payloads oldest first and
calls the Zenoh publisher's ``put``. A full queue drops its **oldest** payload (the newest
state is the one worth sending) and counts it in :attr:`Handoff.dropped`.

One lane per key, not one for all: a put can wait inside Zenoh (a DROP put up to
``transport.link.tx.queue.congestion_control.drop.wait_before_drop``, 1 ms by default,
per message; a BLOCK put until a slot frees or ``block.wait_before_close``, 5 s by default,
closes the link to the peer that stopped reading). ``lowlevel/status`` is BLOCK
(DESIGN's wire table): on its own lane, a peer that stops reading delays only the status,
while ``state`` keeps flowing to everyone else (measured: a BLOCK put waiting 5.0 s on a
hung peer left DROP puts from another thread at ≤ 4.4 ms, and Zenoh's ``put`` releases
the GIL while it waits). docs/decisions.md has the reasoning.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Mapping
from typing import Protocol

from lowlevel.errors import LowlevelError

_LOG = logging.getLogger("archer.lowlevel.publisher")
#: Payloads each key's queue holds before the oldest is dropped.
DEFAULT_DEPTH = 8


class Publisher(Protocol):
    """What a lane needs of a ``zenoh.Publisher``."""

    def put(self, payload: bytes) -> None: ...


class _Lane:
    """One key's bounded queue and the thread that publishes it."""

    def __init__(self, key: str, publisher: Publisher, depth: int) -> None:
        self.key = key
        self.publisher = publisher
        self.queue: deque[bytes] = deque()
        self.depth = depth
        self.cond = threading.Condition(threading.Lock())
        self.closing = False
        self.busy = False  # a put is in Zenoh now
        self.dropped = 0
        self.published = 0
        self.errors = 0
        self.thread = threading.Thread(target=self._run, name=f"archer-publish-{key}", daemon=True)
        self.thread.start()

    def push(self, payload: bytes) -> bool:
        """Queue ``payload``; False when the oldest one was dropped to make room."""
        with self.cond:
            if self.closing:
                self.dropped += 1
                return False
            dropped = len(self.queue) >= self.depth
            if dropped:
                self.queue.popleft()
                self.dropped += 1
            self.queue.append(payload)
            self.cond.notify()
        return not dropped

    def _run(self) -> None:
        while True:
            with self.cond:
                while not self.queue and not self.closing:
                    self.cond.wait()
                if not self.queue:
                    return
                payload = self.queue.popleft()
                self.busy = True
            try:
                self.publisher.put(payload)
                self.published += 1
            except Exception as exc:  # a closed session, an undeclared publisher: count, keep the lane
                self.errors += 1
                if self.errors == 1 or self.errors % 1000 == 0:
                    _LOG.warning("publishing %s failed (%d so far): %s", self.key, self.errors, exc)
            finally:
                with self.cond:
                    self.busy = False
                    self.cond.notify_all()

    def idle(self) -> bool:
        return not self.queue and not self.busy


class Handoff:
    """Bounded, drop-oldest queues from the loop thread to one publishing thread per key.

    ``publishers`` maps a key name (``"state"``, ``"lowlevel_status"``, ...) to its Zenoh
    publisher; ``depth`` payloads are kept per key (≥ 1).
    """

    def __init__(self, publishers: Mapping[str, Publisher], *, depth: int = DEFAULT_DEPTH) -> None:
        if not (isinstance(depth, int) and depth >= 1):
            raise LowlevelError(f"publisher hand-off: depth must be an integer >= 1, got {depth!r}")
        self._lanes = {key: _Lane(key, pub, depth) for key, pub in publishers.items()}

    def put(self, key: str, payload: bytes) -> bool:
        """Hand ``payload`` over for ``key`` (never waits on Zenoh); False when an older one was dropped."""
        lane = self._lanes.get(key)
        if lane is None:
            raise LowlevelError(f"publisher hand-off: no publisher for key {key!r} (have {sorted(self._lanes)})")
        return lane.push(payload)

    @property
    def dropped(self) -> dict[str, int]:
        """Payloads dropped per key: the queue was full (the lane's put was waiting) or the hand-off closed."""
        return {key: lane.dropped for key, lane in self._lanes.items()}

    @property
    def dropped_total(self) -> int:
        return sum(lane.dropped for lane in self._lanes.values())

    @property
    def published(self) -> dict[str, int]:
        """Payloads Zenoh's ``put`` accepted, per key."""
        return {key: lane.published for key, lane in self._lanes.items()}

    @property
    def errors(self) -> dict[str, int]:
        """Puts that raised, per key (logged; the lane keeps going)."""
        return {key: lane.errors for key, lane in self._lanes.items()}

    def busy(self) -> list[str]:
        """Keys whose lane is inside a Zenoh ``put`` now."""
        return [key for key, lane in self._lanes.items() if lane.busy]

    def idle_publishers(self) -> list[Publisher]:
        """The publishers no lane is using now (safe to undeclare once the hand-off is closed)."""
        return [lane.publisher for lane in self._lanes.values() if not lane.busy]

    def flush(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s (wall clock) for every queue to be published; True if all were."""
        end = time.monotonic() + timeout
        for lane in self._lanes.values():
            with lane.cond:
                while not lane.idle():
                    left = end - time.monotonic()
                    if left <= 0.0:
                        return False
                    lane.cond.wait(left)
        return True

    def close(self, timeout: float = 1.0) -> bool:
        """Publish what is queued (up to ``timeout`` s in all), then stop the lanes; True if all was sent.

        Later :meth:`put` calls are counted as dropped. A lane still waiting in Zenoh after the
        timeout is left to its daemon thread (its put ends when Zenoh gives up or the session closes).
        """
        end = time.monotonic() + timeout
        flushed = self.flush(timeout)
        for lane in self._lanes.values():
            with lane.cond:
                lane.closing = True
                lane.dropped += len(lane.queue)
                lane.queue.clear()
                lane.cond.notify_all()
        for lane in self._lanes.values():
            lane.thread.join(max(0.0, end - time.monotonic()))
        if not flushed:
            _LOG.warning("publisher hand-off closed with %s still waiting in Zenoh", self.busy() or "nothing")
        return flushed
