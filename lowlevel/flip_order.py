r"""A flip as the lowlevel sees it: what the newest plan names (docs/decisions.md, "Flips").

The service owns a flip's phase (one :class:`core.trajectory.FlipTimer`, fed the states it
plans from); every plan carries that phase and the next trigger (``Plan.flip_*``). The
lowlevel keeps no timer of its own and never sees the setpoint. Per control step,
:meth:`FlipFollow.boost` turns the newest *fresh* plan's order and the loop's own estimated
contact edges into the foot's boost phase (:mod:`lowlevel.foot`):

- in flight, ``"prepare"`` (pre-load ℓ_b) when the plan's phase is ``"prepare"``, or when its
  trigger is ``"prepare_at_liftoff"`` and this flight's lift-off (the loop's own edge) came at
  or after ``flip_armed_at``: the service sees that lift-off up to one MPC period later and its
  plans say ``"prepare"`` from then on;
- at a touchdown, ``"boost"`` when the plan names ``"boost_at_touchdown"`` (or is in ``"boost"``):
  the foot latches the boost stance at its own touchdown edge, so the boost starts on the
  lowlevel's edge, not a sample later, and no one-hop disagreement is possible while the plan is
  fresh;
- otherwise ``"idle"`` (a normal hop) — also whenever no fresh plan is held (stale, flagged, SAFE):
  a boost is never started on an old plan's word.

A contact flicker the service does not count (its timer debounces edges) can at most start a
boost stance that the flicker's lift-off ends at once; the plan still names the boost, so the
real touchdown fires it again.

The tilt limit's reference (:meth:`FlipFollow.reference_quat_wxyz`) is upright except during
the plan's turn (phase ``"turn"``, until ``flip_t_start`` + :data:`~core.trajectory.FLIP_DURATION_S`),
when it is the one flip profile (:func:`core.trajectory.flip_profile`) about the plan's
``flip_axis`` from the plan's ``flip_t_start``: the turn the service planned, evaluated by a
stateless function (no second timer), and independent of the robot's own estimate, so a torso
that does not turn, or turns the wrong way, is caught during the turn and not only after it.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from core import messages
from core.trajectory import FLIP_DURATION_S, flip_profile, flip_quats_wxyz
from lowlevel.foot import BoostPhase

_LOG = logging.getLogger("archer.lowlevel")
#: Fired flip events kept in :attr:`FlipFollow.events`.
EVENTS_KEPT = 16


@dataclass(frozen=True, slots=True)
class FlipOrder:
    """A plan's flip: its phase and next trigger, the arming time and turn start (robot s), the boost (m)."""

    phase: messages.FlipPlanPhase
    trigger: messages.FlipTrigger
    armed_at: float
    boost_height_m: float
    t_start: float | None
    axis: str = "pitch"

    @classmethod
    def of(cls, plan: messages.Plan) -> FlipOrder | None:
        """The plan's flip, ``None`` when it names none (``flip_phase == "none"``)."""
        if plan.flip_phase == "none":
            return None
        return cls(
            plan.flip_phase,
            plan.flip_trigger,
            plan.flip_armed_at,
            plan.flip_boost_height_m,
            plan.flip_t_start,
            plan.flip_axis or "pitch",
        )

    def turning(self, t: float) -> bool:
        """The plan's turn is on at robot time ``t`` (s)."""
        return self.phase == "turn" and self.t_start is not None and t < self.t_start + FLIP_DURATION_S


class FlipFollow:
    """The newest plan's flip order and the loop's own lift-off time (module doc)."""

    def __init__(self) -> None:
        self.order: FlipOrder | None = None
        #: What was fired, newest last: ("prepare", t of the lift-off) / ("boost", t of the touchdown).
        self.events: deque[tuple[str, float]] = deque(maxlen=EVENTS_KEPT)
        self.reset()

    def reset(self) -> None:
        """Forget the order, the contact and the fired events."""
        self.order = None
        self.events.clear()
        self._contact: bool | None = None
        self._liftoff_t = -math.inf
        self._prepared_t = math.nan  # the lift-off whose flight was last reported as prepared

    def set_plan(self, plan: messages.Plan) -> None:
        """The newest accepted plan's order."""
        self.order = FlipOrder.of(plan)

    def boost(self, t: float, contact: bool, fresh: bool) -> tuple[BoostPhase, float]:
        """The foot's boost phase and height (m) at robot time ``t`` (s) with the estimated ``contact``;
        ``fresh`` whether the held plan may be used now (module doc). Call every step, in time order."""
        was, self._contact = self._contact, contact
        if was and not contact:
            self._liftoff_t = t
        order = self.order
        if order is None or not fresh:
            return "idle", 0.0
        if contact:
            if order.trigger == "boost_at_touchdown" or order.phase == "boost":
                if was is False:
                    self._fired("boost", t)
                return "boost", order.boost_height_m
            return "idle", 0.0
        armed = order.trigger == "prepare_at_liftoff" and self._liftoff_t >= order.armed_at
        if order.phase == "prepare" or armed:
            if self._prepared_t != self._liftoff_t:
                self._prepared_t = self._liftoff_t
                self._fired("prepare", self._liftoff_t)
            return "prepare", order.boost_height_m
        return "idle", 0.0

    def _fired(self, event: str, t: float) -> None:
        self.events.append((event, t))
        _LOG.info("flip: %s from t = %.3f s (the plan's %s)", event, t, self.order.phase if self.order else "none")

    def reference_quat_wxyz(self, t: float) -> npt.NDArray[np.float64] | None:
        """The planned turn's orientation (w, x, y, z) at robot time ``t`` (s) during the plan's turn, else
        ``None`` (upright): the flip profile about the plan's axis from its ``flip_t_start`` (module doc)."""
        order = self.order
        if order is None or order.t_start is None or not order.turning(t):
            return None
        angle, _ = flip_profile([t], order.t_start)
        return flip_quats_wxyz(angle, order.axis)[0]
