"""A scenario's ``[[faults]]``: what the harness breaks, when, and what the supervisor did about it.

Kinds (:data:`FAULT_KINDS`), each active for ``t_start ≤ t < t_end`` (s of simulated time):

- ``"mpc_outage"``: no plan reaches the lowlevel. The MPC keeps running (one sequential process
  that plans as usual, as a service does behind a broken link); a plan whose delivery time falls in
  the outage is lost. The lowlevel's supervisor sees the tracked plan's deadline pass (RUNNING →
  SAFE, "plan stale") and, with auto-resume as in ``archer up --profile sim``, goes back to RUNNING
  on the first plan after the outage — unless ``safe_timeout`` disarmed it first (SAFE → IDLE).
- ``"mocap_dropout"``: the twin backend's readings carry no mocap sample
  (:attr:`sim.twin_backend.TwinBackend.mocap_dropped`); after the estimator's
  ``mocap_timeout`` the position is invalid → SAFE ("position invalid"), and a fresh plan resumes
  RUNNING only once samples are fused again.

:class:`TransitionLog` keeps every transition of the real supervisor for the metrics'
``supervisor_transitions`` (``[t, state, reason]``: the state entered at robot time ``t``).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Annotated, Literal

import msgspec

from lowlevel.supervisor import Supervisor

FaultKind = Literal["mpc_outage", "mocap_dropout"]
#: Every fault kind a scenario may name.
FAULT_KINDS: tuple[FaultKind, ...] = ("mpc_outage", "mocap_dropout")
_Time = Annotated[float, msgspec.Meta(ge=0.0, le=3600.0)]


class FaultSpec(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One ``[[faults]]`` entry: ``kind`` (:data:`FAULT_KINDS`) for ``t_start ≤ t < t_end`` (s)."""

    kind: str
    t_start: _Time
    t_end: _Time

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"kind {self.kind!r}: expected one of {', '.join(FAULT_KINDS)}")
        if not self.t_end > self.t_start:
            raise ValueError(f"{self.kind}: t_end ({self.t_end!r} s) must be after t_start ({self.t_start!r} s)")

    def active(self, t: float) -> bool:
        """True at simulated time ``t`` (s) within ``[t_start, t_end)``."""
        return self.t_start <= t < self.t_end


class FaultSchedule:
    """The scenario's faults by kind: :meth:`active` at a time."""

    def __init__(self, faults: Iterable[FaultSpec]) -> None:
        self._by_kind: dict[str, tuple[FaultSpec, ...]] = {
            kind: tuple(f for f in faults if f.kind == kind) for kind in FAULT_KINDS
        }
        self._by_kind = {kind: specs for kind, specs in self._by_kind.items() if specs}

    def active(self, kind: FaultKind, t: float) -> bool:
        """True when a fault of ``kind`` is active at simulated time ``t`` (s)."""
        return any(f.active(t) for f in self._by_kind.get(kind, ()))


class TransitionLog:
    """Every transition of a supervisor, drained each cycle from its publishing queue
    (:meth:`lowlevel.supervisor.Supervisor.take_transitions`, bounded per call, not per run)."""

    def __init__(self) -> None:
        self.rows: list[list[float | str]] = []

    def collect(self, supervisor: Supervisor) -> None:
        """Append the transitions since the previous call as ``[t, state entered, reason]``."""
        for tr in supervisor.take_transitions():
            self.rows.append([round(tr.t, 6), tr.to_state, tr.reason])
