"""Hop phases seen on the twin's truth, and the pushes they trigger (``[[disturbances]] phase = ...``).

A hop is flight → touchdown → stance → lift-off → flight. The events, from the truth
``contact`` flag (MuJoCo's foot–floor contact) and the torso's world vertical velocity
``v_z`` (m/s), each found on the physics step where it happens:

- ``"liftoff"``: contact goes from true to false;
- ``"touchdown"``: contact goes from false to true;
- ``"apex"``: in flight, ``v_z`` goes from > 0 to ≤ 0 (the top of the flight);
- ``"mid_stance"``: in stance, ``v_z`` goes from < 0 to ≥ 0 (the deepest compression).

A :class:`PhaseTrigger` waits for the first event of its phase at ``t ≥ after`` (s) and then
schedules its force for ``[t_event + delay, t_event + delay + duration)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

Phase = Literal["liftoff", "apex", "touchdown", "mid_stance"]
PHASES: tuple[Phase, ...] = ("liftoff", "apex", "touchdown", "mid_stance")


@dataclass
class PhaseDetector:
    """The hop events of a stream of ``(t, contact, v_z)`` samples (see the module docstring)."""

    _contact: bool | None = None
    _vz: float = 0.0

    def observe(self, contact: bool, vz: float) -> tuple[Phase, ...]:
        """The events between the previous sample and this one (``contact``, ``vz`` m/s world)."""
        events: list[Phase] = []
        if self._contact is not None:
            if self._contact and not contact:
                events.append("liftoff")
            elif not self._contact and contact:
                events.append("touchdown")
            elif not contact and self._vz > 0.0 >= vz:
                events.append("apex")
            elif contact and self._vz < 0.0 <= vz:
                events.append("mid_stance")
        self._contact = contact
        self._vz = vz
        return tuple(events)


@dataclass
class PhaseTrigger:
    """One phase-triggered push: ``force_world`` (N) for ``duration`` s, ``delay`` s after the first
    ``phase`` event at or after ``after`` s. ``fired_at`` is the event's time once it happened."""

    phase: Phase
    after: float
    delay: float
    duration: float
    force_world: tuple[float, float, float]
    fired_at: float | None = field(default=None)

    def window(self, t: float, events: tuple[Phase, ...]) -> tuple[float, float] | None:
        """The force's ``(t_start, t_end)`` (s) if this sample at ``t`` (s) fires the trigger, else ``None``."""
        if self.fired_at is not None or t < self.after or self.phase not in events:
            return None
        self.fired_at = t
        start = t + self.delay
        return start, start + self.duration
