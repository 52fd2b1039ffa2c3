"""What the system decided about each setpoint: the service's verdict, matched to the setpoint by its ``seq``.

A setpoint is a put (no reply on the wire); the service says what it did with it in
``MpcStats.setpoint_status`` ("accepted hold at (x, y)" / "refused: why") and
``MpcStats.setpoint_seq`` (the ``seq`` of the setpoint that verdict is about), in every
``mpc/stats`` after it. :class:`Decisions` keeps the setpoints recently sent or seen on the
wire by ``seq``; the verdict for one of them makes it *accepted* (the reference the dashboard
draws and plots: what the service follows) or records the refusal. Until the verdict for
the operator's last setpoint arrives, :meth:`Decisions.text` says it is waiting; after
``timeout_s`` without one, that the service did not answer and what to check.

Sequence numbers start at the wall clock in ms (:func:`first_seq`) so a restarted dashboard
does not take the service's verdict on the previous run's setpoint #1 for its own.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

from core.messages import MpcStats, Setpoint

#: Setpoints remembered for matching verdicts (the service answers within a few of its updates).
REMEMBERED = 64
WAITING = "sent, waiting for the service"


def first_seq() -> int:
    """The first setpoint ``seq`` of this dashboard: ms since the epoch (unique across restarts)."""
    return time.time_ns() // 1_000_000


def describe(sp: Setpoint) -> str:
    """A setpoint in a few words: its kind and where (m)."""
    kind = sp.trajectory.kind if sp.trajectory is not None else "hold"
    return f"{kind} at ({sp.position[0]:.2f}, {sp.position[1]:.2f})"


@dataclass(frozen=True)
class Verdict:
    """The service's word on setpoint ``seq``: ``accepted`` and its text ("accepted ..." / "refused: ...")."""

    seq: int
    accepted: bool
    text: str


class Decisions:
    """Setpoints sent / seen and the service's verdicts on them (thread-safe)."""

    def __init__(self, timeout_s: float) -> None:
        self.timeout_s = timeout_s
        self._lock = threading.Lock()
        self._recent: OrderedDict[int, Setpoint] = OrderedDict()
        self._verdicts: OrderedDict[int, Verdict] = OrderedDict()
        self._last: tuple[Setpoint, float] | None = None  # the operator's last setpoint, monotonic s sent
        self._sent_at: dict[int, float] = {}  # monotonic s each remembered setpoint was sent from here
        self._accepted: Setpoint | None = None

    def _remember(self, sp: Setpoint) -> None:
        self._recent[sp.seq] = sp
        self._recent.move_to_end(sp.seq)
        while len(self._recent) > REMEMBERED:
            old, _ = self._recent.popitem(last=False)
            self._sent_at.pop(old, None)

    def sent(self, sp: Setpoint, now: float | None = None) -> None:
        """This dashboard published ``sp`` at monotonic ``now``: its verdict is awaited."""
        with self._lock:
            self._remember(sp)
            self._verdicts.pop(sp.seq, None)
            sent_at = time.monotonic() if now is None else now
            self._sent_at[sp.seq] = sent_at
            self._last = (sp, sent_at)

    def seen(self, sp: Setpoint) -> None:
        """``sp`` came on the wire (from any client): a verdict on it can be matched."""
        with self._lock:
            if sp.seq not in self._recent:
                self._remember(sp)

    def observe(self, stats: MpcStats) -> Verdict | None:
        """Take the verdict of ``stats``; the verdict if it is about a setpoint remembered here, else None."""
        status = stats.setpoint_status
        accepted = status.startswith("accepted")
        if not (accepted or status.startswith("refused")):
            return None
        with self._lock:
            sp = self._recent.get(stats.setpoint_seq)
            if sp is None:
                return None
            known = self._verdicts.get(sp.seq)
            if known is not None and known.text == status:
                return known
            verdict = Verdict(sp.seq, accepted, status)
            self._verdicts[sp.seq] = verdict
            while len(self._verdicts) > REMEMBERED:
                self._verdicts.popitem(last=False)
            if accepted:
                self._accepted = sp
            return verdict

    @property
    def accepted(self) -> Setpoint | None:
        """The newest setpoint the service accepted (the reference it follows), None before any."""
        with self._lock:
            return self._accepted

    @property
    def last(self) -> Setpoint | None:
        """The last setpoint this dashboard sent."""
        with self._lock:
            return None if self._last is None else self._last[0]

    def verdict(self, seq: int) -> Verdict | None:
        with self._lock:
            return self._verdicts.get(seq)

    def outcome(self, seq: int | None = None, now: float | None = None) -> tuple[str, str]:
        """``(kind, text)`` for setpoint ``seq`` (the last sent by default): kind ``accepted`` / ``refused`` /
        ``waiting`` / ``unanswered`` (no verdict within ``timeout_s``) / ``none``; text in plain words."""
        with self._lock:
            last = self._last
            if seq is None and last is not None:
                seq = last[0].seq
            sp = None if seq is None else self._recent.get(seq)
            sent_at = self._sent_at.get(seq) if seq is not None else None
            verdict = None if seq is None else self._verdicts.get(seq)
        if sp is None:
            return "none", "none sent"
        head = f"#{sp.seq} {describe(sp)}"
        if verdict is not None:
            if verdict.accepted:  # the service's own words say what it follows
                return "accepted", f"#{sp.seq} {verdict.text}"
            return "refused", f"{head} {verdict.text}"
        waited = (time.monotonic() if now is None else now) - (sent_at if sent_at is not None else -math.inf)
        if waited <= self.timeout_s:
            return "waiting", f"{head}: {WAITING}"
        return "unanswered", (
            f"{head}: the service did not answer within {self.timeout_s:g} s (no verdict on mpc/stats); "
            "is `archer service` running and receiving state? Check `archer status`, then send it again"
        )

    def text(self, seq: int | None = None, now: float | None = None) -> str:
        """What became of setpoint ``seq`` (the last sent by default), plain text."""
        return self.outcome(seq, now)[1]
