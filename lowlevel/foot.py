r"""Foot compression regulation: pre-load the spring in flight, let it go in stance.

The foot's spring (stiffness ``k`` N/m, damping ``b`` N·s/m) pushes the foot
against its hard stop ℓ = 0; the pull-only cable (force ``f ∈ [0, f_max]`` N,
along +ℓ) compresses it. One hop:

- **flight**: after ``compress_delay`` s the compression reference rises
  smoothly from its value ℓ₀ at the phase start to ``ℓ* = target_compression``
  over ``T = compress_time`` s, ``ℓ_ref = ℓ₀ + (ℓ* − ℓ₀) h(s)``, ``h(s) = 3s² − 2s³``,
  ``s = clip((t − t₀ − delay)/T, 0, 1)``; the cable force is the inverse dynamics of
  the leg's relative coordinate plus a PD,

      f = k ℓ_ref + b ℓ̇_ref + μ ℓ̈_ref + Kp (ℓ_ref − ℓ) + Kd (ℓ̇_ref − ℓ̇),
      μ = m_foot (m − m_foot) / m     (the reduced mass of foot and rest, kg),

  so in steady flight ``f = k ℓ*`` holds the pre-load (the feed-forward carries the
  spring; the PD only corrects). The smooth ramp keeps the tracking error small,
  which keeps the contact detector (:mod:`lowlevel.estimator`) quiet in flight.
- **stance** (contact detected): after ``release_delay`` s the cable force ramps
  from its touchdown value to 0 over ``release_time`` s (0: at once). The spring
  then returns its pre-load energy ``½ k ℓ*²`` plus what the landing stored: the
  energy that keeps hopping going.

Boosted hop (the hop before a flip, :class:`core.trajectory.FlipTimer`; the caller
passes the timer's phase and the trajectory's ``height`` h):

- ``"prepare"`` flight: as above with ``ℓ*`` raised to what the cable can hold,
  ``ℓ_b = min(BOOST_CABLE_FRACTION f_max / k, BOOST_COMPRESSION_MAX_M)``
  (:func:`core.feasibility.boost_compression_m`) (3.9 cm with the
  sim spring: 455 of 480 N, the rest for the PD);
- ``"boost"`` stance: the cable keeps its touchdown force ``f₀`` while the landing
  compresses the spring, and lets go (at once) when its work ``f₀ (ℓ − ℓ₀)`` reaches
  ``m g h`` (m the robot's mass), when the compression stops (ℓ̇ ≤ 0), or near the end of
  the travel. The spring then returns what the cable added on top of the landing: about
  ``h`` m more apex (``BOOST_COMPRESSION_MAX_M``, ``f_max`` and the landing speed bound it).

Phases follow the estimated contact flag. Every output is clamped to
``[0, f_max]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from core.feasibility import BOOST_TRAVEL_MARGIN_M, boost_compression_m
from core.params import Robot
from core.trajectory import FlipPhase
from lowlevel.config import FootConfig

FootPhase = Literal["flight", "stance"]
#: What a flip asks of the foot is the :class:`core.trajectory.FlipTimer` phase: ``"prepare"``
#: flight, ``"boost"`` stance; anything else is a normal hop.
BoostPhase = FlipPhase


@dataclass(frozen=True, slots=True)
class FootCommand:
    """Cable force ``force_n`` (N, ≥ 0), the phase, and the compression reference ℓ_ref (m)."""

    force_n: float
    phase: FootPhase
    compression_ref_m: float


def smoothstep(s: float) -> tuple[float, float, float]:
    """``h(s) = 3s² − 2s³`` on [0, 1] (clamped) and its first two derivatives in ``s``."""
    if s <= 0.0:
        return 0.0, 0.0, 0.0
    if s >= 1.0:
        return 1.0, 0.0, 0.0
    return 3.0 * s * s - 2.0 * s**3, 6.0 * s * (1.0 - s), 6.0 - 12.0 * s


class FootController:
    """The flight/stance foot regulator of one robot (``k`` from its limits profile)."""

    def __init__(self, robot: Robot, config: FootConfig) -> None:
        self.config = config
        self.stiffness = float(robot.limits.spring_stiffness)
        self.damping = float(robot.foot.spring_damping)
        self.force_max = float(robot.foot.cable_force_max)
        m, mf = robot.total_mass, robot.foot.mass
        self.reduced_mass = mf * (m - mf) / m
        self.weight_n = m * float(robot.gravity)
        self.travel_max = float(robot.foot.travel[1])
        self.boost_compression = boost_compression_m(robot)
        self.phase: FootPhase = "flight"
        self._t_phase: float | None = None
        self._compression_start = 0.0
        self._force_at_touchdown = 0.0
        self._last_force = 0.0
        self._boost_holding = False

    def reset(self) -> None:
        """Back to the flight phase, restarting at the next update."""
        self.phase = "flight"
        self._t_phase = None
        self._compression_start = 0.0
        self._force_at_touchdown = 0.0
        self._last_force = 0.0
        self._boost_holding = False

    def _clamp(self, force: float) -> float:
        return min(max(force, 0.0), self.force_max)

    def update(
        self,
        t: float,
        contact: bool,
        deflection_m: float,
        deflection_rate_m_s: float,
        *,
        boost: BoostPhase = "idle",
        boost_height_m: float = 0.0,
    ) -> FootCommand:
        """The cable force at time ``t`` (s) from the contact flag, ℓ (m) and ℓ̇ (m/s).

        ``boost`` the flip's phase and ``boost_height_m`` its apex boost h (m): a
        ``"prepare"`` flight pre-loads ℓ_b, a ``"boost"`` stance holds the cable (module doc).
        """
        phase: FootPhase = "stance" if contact else "flight"
        if phase != self.phase or self._t_phase is None:
            self.phase = phase
            self._t_phase = t
            self._compression_start = deflection_m
            self._force_at_touchdown = self._last_force
            self._boost_holding = phase == "stance" and boost == "boost" and boost_height_m > 0.0
        cfg = self.config
        elapsed = t - self._t_phase
        if self.phase == "flight":
            s = (elapsed - cfg.compress_delay) / cfg.compress_time
            if s < 0.0:
                self._last_force = 0.0
                return FootCommand(0.0, "flight", self._compression_start)
            h, dh, ddh = smoothstep(s)
            target = self.boost_compression if boost == "prepare" else cfg.target_compression
            span = target - self._compression_start
            ref = self._compression_start + span * h
            ref_rate = span * dh / cfg.compress_time
            ref_acc = span * ddh / cfg.compress_time**2
            force = (
                self.stiffness * ref
                + self.damping * ref_rate
                + self.reduced_mass * ref_acc
                + cfg.kp * (ref - deflection_m)
                + cfg.kd * (ref_rate - deflection_rate_m_s)
            )
            self._last_force = self._clamp(force)
            return FootCommand(self._last_force, "flight", ref)
        if self._boost_holding:
            work = self._force_at_touchdown * (deflection_m - self._compression_start)
            self._boost_holding = (
                work < self.weight_n * boost_height_m
                and deflection_rate_m_s > 0.0
                and deflection_m < self.travel_max - BOOST_TRAVEL_MARGIN_M
            )
            if self._boost_holding:
                self._last_force = self._clamp(self._force_at_touchdown)
                return FootCommand(self._last_force, "stance", 0.0)
            self._force_at_touchdown = 0.0  # let go at once, for the rest of the stance
        hold = elapsed - cfg.release_delay
        if hold < 0.0:
            force = self._force_at_touchdown
        elif cfg.release_time > 0.0:
            force = self._force_at_touchdown * max(0.0, 1.0 - hold / cfg.release_time)
        else:
            force = 0.0
        self._last_force = self._clamp(force if math.isfinite(force) else 0.0)
        return FootCommand(self._last_force, "stance", 0.0)
