"""Where the canopen backend's mocap samples come from: the :class:`MocapSource` protocol, a
thread-safe latest-sample buffer, and that buffer fed by the ``mocap`` Zenoh topic.

A sample is (marker position in the world frame m, latency s, arrival ``time.monotonic()`` s):
published with ``latency`` L, it was taken L s before it arrived.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


class MocapSource(Protocol):
    """Where mocap samples come from: :meth:`take` the newest since the last call; ``received`` the
    samples it accepted since it opened (valid ones, including any a newer one replaced before a take)."""

    received: int

    def take(self) -> tuple[FloatArray, float, float] | None:
        """(marker position world m, latency s, arrival ``time.monotonic()``) or None."""
        ...

    def close(self) -> None: ...


class MocapBuffer:
    """A thread-safe latest-sample holder: :meth:`push` from any thread, :meth:`take` in the loop."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: tuple[FloatArray, float, float] | None = None
        self.received = 0
        self.rejected = 0

    def push(self, position: FloatArray | tuple[float, float, float], latency: float) -> None:
        """A sample of the marker (world m) taken ``latency`` s ago; non-finite ones are rejected."""
        p = np.asarray(position, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)) or not (math.isfinite(latency) and latency >= 0.0):
            self.rejected += 1
            return
        with self._lock:
            self._latest = (p.copy(), float(latency), self._clock())
            self.received += 1

    def take(self) -> tuple[FloatArray, float, float] | None:
        with self._lock:
            sample, self._latest = self._latest, None
        return sample

    def close(self) -> None:
        """Nothing to release."""


def declare_mocap_subscriber(
    session: Any, robot_id: str, on_mocap: Callable[[Any], None], on_error: Callable[[], None]
) -> Any:
    """Subscribe the ``mocap`` topic of ``robot_id``: each payload decoded and checked as a
    ``core.messages.Mocap`` goes to ``on_mocap``; one that fails (a ``WireError``) calls ``on_error``."""
    from core import messages, topics
    from core.errors import WireError

    def on_sample(sample: Any) -> None:
        try:
            msg = messages.decode(sample.payload.to_bytes(), messages.Mocap, key=str(sample.key_expr))
        except WireError:
            on_error()
            return
        on_mocap(msg)

    return session.declare_subscriber(topics.key(robot_id, "mocap"), on_sample)


class ZenohMocapSource(MocapBuffer):
    """A :class:`MocapBuffer` fed by the ``mocap`` topic (``core.messages.Mocap``) of a Zenoh session."""

    def __init__(self, session: Any, robot_id: str, *, owns_session: bool = False) -> None:
        super().__init__()
        self._session = session
        self._owns = owns_session
        self.decode_errors = 0
        self._sub = declare_mocap_subscriber(
            session, robot_id, lambda msg: self.push(msg.position, msg.latency), self._count_error
        )

    def _count_error(self) -> None:
        self.decode_errors += 1

    def close(self) -> None:
        self._sub.undeclare()
        if self._owns:
            self._session.close()
