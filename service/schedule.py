r"""The hybrid mode schedule over the MPC horizon.

A pure function of the measured state, the robot's parameters and the
schedule config: node times, the mode of every node and where the impacts fall.

Flight → touchdown (ballistic, with the ½ g t² the reference code omitted). The
foot contact point is the model's ``foot_contact`` frame (the point r below the
foot origin along the leg, the point the stance model pins and whose height is
the touchdown guard), at the *current* tilt:

    h   = p_z + R₃₃ (z_rest + ℓ − r),
    ḣ   = v_z + (R (ω × e₃))_z (z_rest + ℓ − r) + R₃₃ ℓ̇,

(R = R(q) body → world, z_rest < 0 the foot offset, ℓ the deflection, r the foot
sphere radius), and the
touchdown time is the first t ≥ 0 with ``h + ḣ t − ½ g t² = 0``:
``t = (ḣ + √(ḣ² + 2 g h)) / g`` (0 if the foot is already at or below the ground).

Ground → lift-off (spring–mass phase). With the foot pinned and the cable
released (the low level releases it in stance), the leg deflection obeys
``m ℓ̈ = −k ℓ + m g cos(tilt)`` (m the mass above the spring, damping neglected:
ζ ≈ 0.01). With ω₀ = √(k/m), ℓₑ = m g cos(tilt)/k and
``ℓ(t) − ℓₑ = C cos(ω₀ t − φ)``, lift-off is the first decreasing crossing of ℓ = 0:
``t = ((arccos(−ℓₑ/C) + φ) mod 2π) / ω₀``. From a touchdown at ℓ ≈ 0 this is the
half period π/ω₀ (≈ 0.07 s with the sim spring, the paper's assumption). For a
touchdown predicted in the horizon the phase starts from the held deflection and
the torso's predicted approach speed along the leg. ``ground_duration`` may
instead fix the stance time of a predicted touchdown (a stance already under
way always uses the measured phase: the touchdown time is not in the state).

After a predicted lift-off the next touchdown is ``next_touchdown_s`` later.

Nodes: step k lasts ``dt_flight`` or ``dt_ground`` by the mode of node k; a step
that would cross a predicted impact is shortened so that the impact falls on
the node boundary (but never below ``min_step_s``). ``impacts[k]`` names the
impact applied at the end of step k (between node k and node k + 1).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from core import so3
from core.params import Robot
from service.config import ScheduleConfig

FLIGHT = "flight"
GROUND = "ground"
TOUCHDOWN = "touchdown"
LIFTOFF = "liftoff"

#: An event this close past a regular node boundary (rounding of summed steps) lands on it.
_EVENT_TOLERANCE_S = 1e-9


class StateLike(Protocol):
    """What the MPC reads from a state (the wire ``State`` message has exactly these)."""

    @property
    def t(self) -> float: ...
    @property
    def position(self) -> npt.ArrayLike: ...
    @property
    def quat_wxyz(self) -> npt.ArrayLike: ...
    @property
    def velocity(self) -> npt.ArrayLike: ...
    @property
    def angular_velocity_body(self) -> npt.ArrayLike: ...
    @property
    def wheel_angles(self) -> npt.ArrayLike: ...
    @property
    def wheel_speeds(self) -> npt.ArrayLike: ...
    @property
    def foot_deflection(self) -> float: ...
    @property
    def foot_velocity(self) -> float: ...
    @property
    def contact(self) -> bool: ...


@dataclass(frozen=True)
class Schedule:
    """Node times and modes over the horizon.

    ``times`` (N+1,) absolute robot times, s; ``dts`` (N,) step lengths, s;
    ``modes`` (N+1,) ``"flight"``/``"ground"`` (the mode of the step starting at
    each node; node N's is the terminal mode); ``impacts`` (N,) the impact at the
    end of step k (``"touchdown"``, ``"liftoff"`` or ``None``);
    ``t_touchdown``/``t_liftoff`` the first predicted events (absolute, s) or None.
    """

    times: np.ndarray
    dts: np.ndarray
    modes: tuple[str, ...]
    impacts: tuple[str | None, ...]
    t_touchdown: float | None
    t_liftoff: float | None

    @property
    def n(self) -> int:
        return len(self.dts)


def foot_height(
    robot: Robot,
    position: npt.ArrayLike,
    quat_wxyz: npt.ArrayLike,
    foot_deflection: float,
    *,
    rot: npt.NDArray[np.float64] | None = None,
) -> float:
    """Height (m, world z) of the foot contact point: ``p_z + R₃₃ (z_rest + ℓ − r)`` (``rot``:
    R(quat) if the caller has it)."""
    r33 = (so3.quat_to_matrix_wxyz(np.asarray(quat_wxyz, dtype=float)) if rot is None else rot)[2, 2]
    lever = robot.foot.rest_offset_z + foot_deflection - robot.foot.contact_radius
    return float(np.asarray(position, dtype=float)[2] + r33 * lever)


def foot_height_rate(
    robot: Robot,
    quat_wxyz: npt.ArrayLike,
    velocity_world: npt.ArrayLike,
    angular_velocity_body: npt.ArrayLike,
    foot_deflection: float,
    foot_velocity: float,
    *,
    rot: npt.NDArray[np.float64] | None = None,
) -> float:
    """d/dt of :func:`foot_height` (m/s): ``v_z + (R (ω × e₃))_z (z_rest + ℓ − r) + R₃₃ ℓ̇``
    (``rot``: R(quat) if the caller has it)."""
    if rot is None:
        rot = so3.quat_to_matrix_wxyz(np.asarray(quat_wxyz, dtype=float))
    w = np.asarray(angular_velocity_body, dtype=float)
    w_cross_e3 = np.array([w[1], -w[0], 0.0])
    lever = robot.foot.rest_offset_z + foot_deflection - robot.foot.contact_radius
    return float(np.asarray(velocity_world, dtype=float)[2] + (rot[2] @ w_cross_e3) * lever + rot[2, 2] * foot_velocity)


def time_to_touchdown(height: float, height_rate: float, gravity: float) -> float:
    """First t ≥ 0 (s) with ``h + ḣ t − ½ g t² = 0``; 0 if the foot is at/below ground and not rising out."""
    disc = height_rate * height_rate + 2.0 * gravity * height
    if height <= 0.0 or disc <= 0.0:
        return 0.0
    return (height_rate + math.sqrt(disc)) / gravity


def time_to_liftoff(
    deflection: float, deflection_rate: float, stiffness: float, mass: float, gravity_along_leg: float
) -> float:
    """First t ≥ 0 (s) at which the undamped spring–mass deflection decreases through ℓ = 0.

    ``ℓ̈ = −(k/m) ℓ + g_leg``. If the oscillation never reaches ℓ = 0 (amplitude
    below the static deflection) the half period π/ω₀ is returned.
    """
    w0 = math.sqrt(stiffness / mass)
    l_eq = gravity_along_leg / (w0 * w0)
    a = deflection - l_eq
    b = deflection_rate / w0
    amp = math.hypot(a, b)
    if amp <= abs(l_eq) or amp == 0.0:
        return math.pi / w0
    phase = math.atan2(b, a)
    alpha = math.acos(max(-1.0, min(1.0, -l_eq / amp)))
    angle = (alpha + phase) % (2.0 * math.pi)
    if angle > 2.0 * math.pi - 1e-9:
        angle = 0.0
    return angle / w0


def stance_mass(robot: Robot) -> float:
    """Mass (kg) the spring carries with the foot pinned: everything but the foot."""
    return robot.total_mass - robot.foot.mass


def stance_duration(
    robot: Robot, cfg: ScheduleConfig, deflection: float, deflection_rate: float, cos_tilt: float
) -> float:
    """Stance time (s) from a touchdown state: fixed ``ground_duration`` or the spring–mass phase."""
    if cfg.ground_duration != "spring":
        return float(cfg.ground_duration)
    return time_to_liftoff(
        deflection, deflection_rate, robot.limits.spring_stiffness, stance_mass(robot), robot.gravity * cos_tilt
    )


def build_schedule(state: StateLike, robot: Robot, cfg: ScheduleConfig, horizon: int) -> Schedule:
    """The mode schedule for ``horizon`` steps from ``state`` (see the module docstring)."""
    return schedule_from_floats(
        float(state.t),
        np.asarray(state.quat_wxyz, dtype=float).tolist(),
        float(np.asarray(state.position, dtype=float)[2]),
        np.asarray(state.velocity, dtype=float).tolist(),
        np.asarray(state.angular_velocity_body, dtype=float).tolist(),
        float(state.foot_deflection),
        float(state.foot_velocity),
        bool(state.contact),
        robot,
        cfg,
        horizon,
    )


def schedule_from_floats(
    t0: float,
    quat_wxyz: Sequence[float],
    height_m: float,
    velocity: Sequence[float],
    angular_velocity_body: Sequence[float],
    ell: float,
    ell_dot: float,
    contact: bool,
    robot: Robot,
    cfg: ScheduleConfig,
    horizon: int,
) -> Schedule:
    """:func:`build_schedule` from the state's fields as Python floats: time (s), orientation (w, x, y, z),
    torso height p_z (m), world velocity (m/s), body rates (rad/s), deflection ℓ (m), its rate ℓ̇ (m/s)
    and the contact flag (:func:`foot_height` and :func:`foot_height_rate` evaluated in floats)."""
    g = robot.gravity
    rot = so3.quat_to_matrix_rows_wxyz(*quat_wxyz)
    r02, r12, r22 = rot[0][2], rot[1][2], rot[2][2]
    cos_tilt = max(r22, 0.0)

    # Predicted events (absolute times) in order, alternating from the current mode.
    events: list[tuple[float, str]] = []
    if contact:
        mode0 = GROUND
        # In stance the remaining time always comes from the measured spring phase
        # (the touchdown time is not part of the state).
        t_lo = t0 + time_to_liftoff(ell, ell_dot, robot.limits.spring_stiffness, stance_mass(robot), g * cos_tilt)
        events.append((t_lo, LIFTOFF))
        events.append((t_lo + cfg.next_touchdown_s, TOUCHDOWN))
    else:
        mode0 = FLIGHT
        vx, vy, vz = velocity
        w0, w1, _ = angular_velocity_body
        # foot_height and foot_height_rate in floats (the same arithmetic, the dots summed in order)
        lever = robot.foot.rest_offset_z + ell - robot.foot.contact_radius
        h = height_m + r22 * lever
        w_cross_e3_z = rot[2][0] * w1 + rot[2][1] * -w0 + r22 * 0.0  # (R (ω × e₃))_z
        hdot = vz + w_cross_e3_z * lever + r22 * ell_dot
        t_td = time_to_touchdown(h, hdot, g)
        approach = -((vx - 0.0) * r02 + (vy - 0.0) * r12 + (vz - g * t_td) * r22)  # −v(t_td) · R e₃
        t_lo = t_td + stance_duration(robot, cfg, ell, max(approach, 0.0), cos_tilt)
        events.append((t0 + t_td, TOUCHDOWN))
        events.append((t0 + t_lo, LIFTOFF))
        events.append((t0 + t_lo + cfg.next_touchdown_s, TOUCHDOWN))

    # the first predicted touchdown and lift-off (stance: lift-off, touchdown; flight: the other way round)
    t_liftoff, t_touchdown = (events[0][0], events[1][0]) if contact else (events[1][0], events[0][0])

    times = [t0]
    dts: list[float] = []
    modes: list[str] = [mode0]
    impacts: list[str | None] = [None] * horizon
    mode = mode0
    dt_mode = cfg.dt_flight if mode == FLIGHT else cfg.dt_ground
    ev = 0
    t_event = events[0][0]
    t = t0
    for k in range(horizon):
        dt = dt_mode
        if t_event <= t + dt + _EVENT_TOLERANCE_S:
            dt = max(t_event - t, cfg.min_step_s)
            impact = events[ev][1]
            impacts[k] = impact
            mode = GROUND if impact == TOUCHDOWN else FLIGHT
            dt_mode = cfg.dt_flight if mode == FLIGHT else cfg.dt_ground
            ev += 1
            # An event swallowed by the minimum step shifts the later ones by the same amount.
            lag = t + dt - t_event
            if lag > 0.0:
                events[ev:] = [(te + lag, kind) for te, kind in events[ev:]]
            t_event = events[ev][0] if ev < len(events) else math.inf
        t = t + dt
        dts.append(dt)
        times.append(t)
        modes.append(mode)
    return Schedule(
        times=np.array(times, dtype=float),
        dts=np.array(dts, dtype=float),
        modes=tuple(modes),
        impacts=tuple(impacts),
        t_touchdown=t_touchdown,
        t_liftoff=t_liftoff,
    )
