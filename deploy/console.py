"""``archer up``'s console: supervisor state changes and a periodic health line, from the wire.

:class:`ConsoleWatcher` subscribes ``lowlevel/status`` and ``mpc/stats`` (with the measurements
of :class:`deploy.status.StatusMonitor`) in the ``archer up`` process itself and writes lines:

- one per supervisor state change, ``supervisor: RUNNING → SAFE (plan stale: 1.2 ms past its
  deadline)``, the first time that change (from, to and reason with its numbers masked,
  :func:`lowlevel.supervisor.fault_key`) is seen in :data:`COLLAPSE_S` s; a change seen again
  within that time is counted instead, and the count is written at the next health line as
  ``supervisor: RUNNING → SAFE (plan stale: …) ×3 in 2.1 s`` (robot time from the first to the
  last of them; the reason is the latest's);
- every :data:`HEALTH_PERIOD_S` s, :func:`deploy.status.health_line` over that period.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import zenoh

from core import messages
from deploy.recorder_channels import SupervisorTracker
from deploy.status import StatusMonitor, health_line
from lowlevel.supervisor import fault_key

#: Seconds (robot time) within which a repeated state change is counted, not written again.
COLLAPSE_S = 10.0
#: Seconds between two health lines.
HEALTH_PERIOD_S = 10.0


@dataclass
class _Repeats:
    """A state change written once, then counted: robot times of the first and last repeat, the latest reason."""

    written_t: float
    count: int = 0
    first_t: float = 0.0
    last_t: float = 0.0
    reason: str = ""


class ConsoleWatcher:
    """Writes the supervisor's state changes and health lines through ``say`` (see the module docstring)."""

    def __init__(self, session: zenoh.Session, robot_id: str, say: Callable[[str], None]) -> None:
        self._say = say
        self._lock = threading.Lock()
        self._tracker = SupervisorTracker()
        self._changes: dict[tuple[str, str, tuple[str, str]], _Repeats] = {}
        self.statuses_received = 0
        self._monitor = StatusMonitor(session, robot_id, "", on_status=self.on_status)

    def on_status(self, status: messages.LowlevelStatus) -> None:
        """Write (or count) the state change ``status`` shows, if any."""
        with self._lock:
            self.statuses_received += 1
            for event in self._tracker.update(status):
                if event.kind != "transition" or not event.previous:
                    continue
                key = (event.previous, event.state, fault_key("", event.reason))
                seen = self._changes.get(key)
                if seen is not None and event.t - seen.written_t <= COLLAPSE_S:
                    if not seen.count:
                        seen.first_t = event.t
                    seen.count += 1
                    seen.last_t, seen.reason = event.t, event.reason
                    continue
                self._changes[key] = _Repeats(written_t=event.t)
                self._say(f"supervisor: {_change(event.previous, event.state, event.reason)}")

    def flush(self) -> None:
        """Write the counted repeats of state changes (one line each) and the health line; start a new period."""
        with self._lock:
            for (before, after, _), seen in self._changes.items():
                if seen.count:
                    span = seen.last_t - seen.first_t
                    self._say(f"supervisor: {_change(before, after, seen.reason)} ×{seen.count} in {span:.1f} s")
                    seen.count = 0
                    seen.written_t = seen.last_t
        self._say(health_line(self._monitor.take()))

    def close(self) -> None:
        self._monitor.close()


def _change(before: str, after: str, reason: str) -> str:
    return f"{before} → {after} ({reason})" if reason else f"{before} → {after}"


@contextmanager
def watching(
    session: zenoh.Session, robot_id: str, say: Callable[[str], None], period_s: float = HEALTH_PERIOD_S
) -> Iterator[ConsoleWatcher]:
    """A :class:`ConsoleWatcher` with a thread writing its health line every ``period_s`` s, until the block ends."""
    watcher = ConsoleWatcher(session, robot_id, say)
    done = threading.Event()

    def periodic() -> None:
        while not done.wait(period_s):
            watcher.flush()

    thread = threading.Thread(target=periodic, name="archer-console", daemon=True)
    thread.start()
    try:
        yield watcher
    finally:
        done.set()
        thread.join(timeout=period_s)
        watcher.close()


@contextmanager
def watching_stack(zenoh_config: str | None, robot_id: str, say: Callable[[str], None], *, role: str) -> Iterator[None]:
    """:func:`watching` on a session of its own (the stack's Zenoh config, else ``role``'s credentials),
    for ``archer up``."""
    from deploy.zenoh_session import open_session

    with open_session(zenoh_config, role=role) as session, watching(session, robot_id, say):
        yield
