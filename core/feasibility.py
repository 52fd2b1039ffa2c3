r"""What a hopping robot can follow: the semantic checks of a trajectory request, and the flip's needs.

The wire (:class:`core.messages.Trajectory`) bounds each field on its own; this module
decides whether the request as a whole can be flown, and fills in the one default that
depends on the physics (the flip's boost ``height``). One function answers for the
service, the lowlevel and the scenario harness: :func:`trajectory_refusal` (a reason, or
``None``), and :func:`resolve_trajectory` (the request as flown); :func:`sequence_refusal` judges
a request against the trajectory being flown (no flip during a square or Lissajous).

**The hop.** A steady hop flies :data:`HOP_FLIGHT_S` (0.34 s, apex 0.50 m) and stands
:data:`HOP_STANCE_S` (≈ 0.07 s): the robot can change its horizontal velocity only in
stance, once per :data:`HOP_PERIOD_S` (0.41 s). A square's four corners each need a
velocity change, a Lissajous figure's second harmonic (y at 2ω) needs two stances per
half period to be resolved (Nyquist); so a periodic trajectory needs at least four hops per
period: :data:`TRAJECTORY_PERIOD_MIN_S` = 4 × 0.41 = 1.64 s. (The MPC's 100 Hz rate is
not the bound: it replans 41 times per hop.)

**The flip** (``docs/decisions.md``, "Flips"). In flight the angular momentum about the
centre of mass stays ≈ 0: with ``I_c`` the robot's centroidal inertia (wheels locked),
``J_s`` a wheel's spin inertia and ``A`` the wheel axes (columns, torso frame, orthonormal),
a body rate ω needs the wheel rates ``φ̇ = −Aᵀ I_c ω / J_s`` and, per body acceleration ω̇,
the wheel torques ``τ = −Aᵀ (I_c − J_s 𝟙) ω̇``. The minimum-jerk turn of 2π over
``T = FLIP_DURATION_S`` peaks at ``ω = 1.875·2π/T`` and ``ω̇ = 5.7735·2π/T²``
(:func:`flip_needs`). ``I_c`` is taken with the foot at its stop (ℓ = 0: the largest
inertia of the flight, an upper bound). The turn starts at a lift-off and must end
:data:`FLIP_LANDING_MARGIN_S` before touchdown; a boost ``h`` (m of extra apex) lengthens
the flight from ``T₀ = HOP_FLIGHT_S`` to ``T(h) = √(T₀² + 8h/g)`` (ballistic: the apex rise
``g T²/8`` grows by ``h``), so the turn needs ``h ≥ g ((T + margin)² − T₀²)/8`` (0.30 m).
The foot's boost (:mod:`lowlevel.foot`) can add at most ``f₀ Δℓ / (m g)``: the cable
force it holds at touchdown (``f₀ = k ℓ_b``, ℓ_b :func:`boost_compression_m`) over the
travel left below the stop margin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import msgspec
import numpy as np
import numpy.typing as npt

from core.messages import FLIP_AXES, Trajectory
from core.params import Robot
from core.trajectory import FLIP_ANGLE_RAD, FLIP_DURATION_S

FloatArray = npt.NDArray[np.float64]

#: Flight of a steady hop, s (apex 0.50 m, measured: docs/decisions.md "Flips").
HOP_FLIGHT_S = 0.34
#: Stance of a steady hop, s (measured).
HOP_STANCE_S = 0.07
#: One hop, s: the robot changes its horizontal velocity once per hop.
HOP_PERIOD_S = HOP_FLIGHT_S + HOP_STANCE_S
#: Hops a periodic trajectory (square, Lissajous) needs per period (four corners / Nyquist of 2ω).
TRAJECTORY_HOPS_PER_PERIOD_MIN = 4
#: Shortest period of a square or Lissajous trajectory, s (1.64 s).
TRAJECTORY_PERIOD_MIN_S = TRAJECTORY_HOPS_PER_PERIOD_MIN * HOP_PERIOD_S
#: The turn ends at least this long before touchdown, s (the measured flip's: 0.16 s, lands ≤ 1° tilted).
FLIP_LANDING_MARGIN_S = 0.15
#: The boost (m of apex) of a flip request without ``height``: what :func:`flip_height_needed_m` gives
#: (0.2997 m at g = 9.81 m/s²) rounded up to the cm, the height ``ci_flip``/``flip`` fly with.
FLIP_HEIGHT_DEFAULT_M = 0.30
#: Latest flip arming time after ``t0``, s (an hour: anything later is a mistake, not a plan).
FLIP_AT_MAX_S = 3600.0
#: Peak rate and acceleration of the minimum-jerk angle profile per (angle/T) and (angle/T²).
_MIN_JERK_PEAK_RATE = 1.875
_MIN_JERK_PEAK_ACCELERATION = 10.0 / math.sqrt(3.0)
_AXIS_VECTORS = {"roll": np.array([1.0, 0.0, 0.0]), "pitch": np.array([0.0, 1.0, 0.0])}

#: Fraction of the cable's pull the boost pre-load uses (the rest is the foot PD's margin).
BOOST_CABLE_FRACTION = 0.95
#: Upper bound of the boost pre-load ℓ_b, m (a soft spring would otherwise use most of the travel).
BOOST_COMPRESSION_MAX_M = 0.05
#: The boost stance lets go this far (m) before the end of the foot's travel.
BOOST_TRAVEL_MARGIN_M = 0.01


class FeasibilityError(ValueError):
    """A flip axis this module does not know (a programming error: the wire checks the axis)."""


def boost_compression_m(robot: Robot) -> float:
    """The boost pre-load ℓ_b, m: ``min(BOOST_CABLE_FRACTION f_max / k, BOOST_COMPRESSION_MAX_M)``."""
    return min(
        BOOST_CABLE_FRACTION * robot.foot.cable_force_max / float(robot.limits.spring_stiffness),
        BOOST_COMPRESSION_MAX_M,
    )


def boost_height_max_m(robot: Robot) -> float:
    """The most apex (m) the boost can add: ``k ℓ_b (ℓ_max − margin − ℓ_b) / (m g)``."""
    lb = boost_compression_m(robot)
    travel = float(robot.foot.travel[1]) - BOOST_TRAVEL_MARGIN_M - lb
    return float(robot.limits.spring_stiffness) * lb * max(travel, 0.0) / (robot.total_mass * robot.gravity)


def flight_time_s(height_m: float, gravity: float) -> float:
    """Flight (s) of a hop boosted by ``height_m`` m of apex: ``√(T₀² + 8h/g)``, T₀ = :data:`HOP_FLIGHT_S`."""
    return math.sqrt(HOP_FLIGHT_S**2 + 8.0 * height_m / gravity)


def flip_flight_needed_s() -> float:
    """Flight (s) a flip's turn needs: :data:`FLIP_DURATION_S` + :data:`FLIP_LANDING_MARGIN_S`."""
    return FLIP_DURATION_S + FLIP_LANDING_MARGIN_S


def flip_height_needed_m(gravity: float) -> float:
    """The boost (m of apex) that gives the turn its flight: ``g ((T + margin)² − T₀²)/8``."""
    return gravity * (flip_flight_needed_s() ** 2 - HOP_FLIGHT_S**2) / 8.0


def centroidal_inertia(robot: Robot, deflection_m: float = 0.0) -> FloatArray:
    """The whole robot's inertia (3, 3) kg m² about its centre of mass, torso frame, wheels locked,
    foot at deflection ``deflection_m`` m (parallel-axis sum of torso, wheels and foot)."""
    jt, _, js = robot.wheels.inertia_diag
    bodies: list[tuple[float, FloatArray, FloatArray]] = [
        (robot.torso.mass, np.zeros(3), np.diag(robot.torso.inertia_diag))
    ]
    for position, axis in zip(robot.wheels.positions, robot.wheels.axes, strict=True):
        a = np.asarray(axis, dtype=float)
        spin = np.outer(a, a)
        bodies.append((robot.wheels.mass, np.asarray(position, dtype=float), jt * (np.eye(3) - spin) + js * spin))
    foot_at = np.array([0.0, 0.0, robot.foot.rest_offset_z + deflection_m])
    bodies.append((robot.foot.mass, foot_at, np.diag(robot.foot.inertia_diag)))
    mass = sum(m for m, _, _ in bodies)
    com = sum((m * p for m, p, _ in bodies), np.zeros(3)) / mass
    inertia = np.zeros((3, 3))
    for m, p, body_inertia in bodies:
        d = p - com
        inertia += body_inertia + m * (float(d @ d) * np.eye(3) - np.outer(d, d))
    return inertia


@dataclass(frozen=True)
class FlipNeeds:
    """What a flip about ``axis`` asks of the robot: the peak wheel speed (rad/s) and torque (N·m) of
    the turn, the wheel rate per body rate (rad/s per rad/s), the flight (s) and the boost (m) it needs,
    and the most boost the foot gives (m)."""

    axis: str
    wheel_speed_rad_s: float
    wheel_torque_nm: float
    wheel_rate_per_body_rate: float
    flight_s: float
    height_m: float
    height_max_m: float


def flip_needs(robot: Robot, axis: str) -> FlipNeeds:
    """The needs of a 2π minimum-jerk turn over :data:`FLIP_DURATION_S` about body ``axis`` (module doc)."""
    if axis not in _AXIS_VECTORS:
        raise FeasibilityError(f"flip axis {axis!r}: expected one of {FLIP_AXES}")
    e = _AXIS_VECTORS[axis]
    inertia = centroidal_inertia(robot)
    js = float(robot.wheels.inertia_diag[2])
    axes = robot.wheels.axes_matrix
    per_rate = float(np.max(np.abs(axes.T @ inertia @ e))) / js
    per_acceleration = float(np.max(np.abs(axes.T @ (inertia - js * np.eye(3)) @ e)))
    rate = _MIN_JERK_PEAK_RATE * FLIP_ANGLE_RAD / FLIP_DURATION_S
    acceleration = _MIN_JERK_PEAK_ACCELERATION * FLIP_ANGLE_RAD / FLIP_DURATION_S**2
    return FlipNeeds(
        axis=axis,
        wheel_speed_rad_s=per_rate * rate,
        wheel_torque_nm=per_acceleration * acceleration,
        wheel_rate_per_body_rate=per_rate,
        flight_s=flip_flight_needed_s(),
        height_m=flip_height_needed_m(robot.gravity),
        height_max_m=boost_height_max_m(robot),
    )


def flip_refusal(traj: Trajectory, robot: Robot) -> str | None:
    """Why the flip ``traj`` cannot be flown by ``robot`` (its limits profile), or ``None``: the wheel
    speed and torque of the turn, then the flight its ``height`` gives (``height = 0``: the default,
    the height the turn needs, :func:`resolve_trajectory`), then what the foot can boost."""
    needs = flip_needs(robot, traj.axis)
    limits, profile = robot.limits, robot.profile
    if needs.wheel_speed_rad_s > limits.wheel_speed_max:
        return (
            f"flip ({traj.axis}) needs >= {needs.wheel_speed_rad_s:.0f} rad/s of wheel speed "
            f"({needs.wheel_rate_per_body_rate:.1f} per rad/s of body rate), the {profile} limits allow "
            f"{limits.wheel_speed_max:g}"
        )
    if needs.wheel_torque_nm > limits.wheel_torque_max:
        return (
            f"flip ({traj.axis}) needs >= {needs.wheel_torque_nm:.1f} N·m of wheel torque, the {profile} limits "
            f"allow {limits.wheel_torque_max:g}"
        )
    if needs.height_m > needs.height_max_m:
        return (
            f"flip ({traj.axis}) needs a {needs.height_m:.2f} m boost for {needs.flight_s:.2f} s of flight, "
            f"the foot can add at most {needs.height_max_m:.2f} m with the {profile} spring"
        )
    if traj.height > 0.0:
        flight = flight_time_s(traj.height, robot.gravity)
        if flight < needs.flight_s:
            return (
                f"flip height = {traj.height:g} m gives {flight:.2f} s of flight, the turn needs "
                f">= {needs.flight_s:.2f} s: height must be within [{needs.height_m:.2f}, {needs.height_max_m:.2f}] m "
                "(or 0: the default)"
            )
        if traj.height > needs.height_max_m:
            return (
                f"flip height = {traj.height:g} m: the foot can add at most {needs.height_max_m:.2f} m; "
                f"height must be within [{needs.height_m:.2f}, {needs.height_max_m:.2f}] m (or 0: the default)"
            )
    return None


def trajectory_refusal(traj: Trajectory, robot: Robot | None = None) -> str | None:
    """Why ``traj`` cannot be followed, or ``None``; the message names the field, the value and the
    allowed range. Every number finite; a square or Lissajous ``size`` > 0 and ``period`` ≥
    :data:`TRAJECTORY_PERIOD_MIN_S`; a flip's ``at`` within [0, :data:`FLIP_AT_MAX_S`] and ``height``
    ≥ 0, then, with ``robot``, :func:`flip_refusal` (its limits). The workspace box is the caller's
    (``service.settings.SetpointSettings``)."""
    for name in ("size", "period", "at", "height", "t0"):
        value = getattr(traj, name)
        if not (isinstance(value, int | float) and math.isfinite(value)):
            return f"trajectory {name} = {value!r}: must be a finite number"
    if not all(isinstance(c, int | float) and math.isfinite(c) for c in traj.center):
        return f"trajectory center = {traj.center!r}: must be finite (m)"
    if traj.kind in ("square", "lissajous"):
        if not traj.size > 0.0:
            return f"trajectory size = {traj.size!r} m: must be > 0 m"
        if not traj.period >= TRAJECTORY_PERIOD_MIN_S:
            return (
                f"trajectory period = {traj.period!r} s: must be >= {TRAJECTORY_PERIOD_MIN_S:.2f} s "
                f"({TRAJECTORY_HOPS_PER_PERIOD_MIN} hops of {HOP_PERIOD_S:.2f} s per period)"
            )
    if traj.kind == "flip":
        if not 0.0 <= traj.at <= FLIP_AT_MAX_S:
            return f"flip at = {traj.at!r} s: must be within [0, {FLIP_AT_MAX_S:g}] s"
        if not traj.height >= 0.0:
            return f"flip height = {traj.height!r} m: must be >= 0 m (0: the default)"
        if robot is not None:
            return flip_refusal(traj, robot)
    return None


#: The trajectory kinds that move the robot along a path; periodic, they repeat until a setpoint replaces them.
MOVING_KINDS = ("square", "lissajous")


def sequence_refusal(active: Trajectory | None, requested: Trajectory | None) -> str | None:
    """Why ``requested`` may not replace ``active`` (the trajectory of the accepted setpoint being
    flown, ``None`` for a hold), or ``None``. A flip while a square or Lissajous runs is refused: the
    flip would silently drop the path mid-way (its reference holds the flip's centre), and a moving
    trajectory never ends by itself (:func:`core.trajectory.trajectory_positions` repeats it every
    ``period``), so the operator stops it first with a hold. The one rule of the service
    (``service.settings.SetpointSettings.refusal``) and of the synthetic feed's judge."""
    if requested is None or requested.kind != "flip" or active is None or active.kind not in MOVING_KINDS:
        return None
    return (
        f"a flip during a {active.kind} trajectory is refused: send a hold (the {active.kind} repeats "
        "until a setpoint replaces it), then the flip"
    )


def resolve_trajectory(traj: Trajectory) -> Trajectory:
    """``traj`` as flown: a flip without ``height`` (0, the wire's default) gets
    :data:`FLIP_HEIGHT_DEFAULT_M`, the boost its turn needs, so the default request is one that
    flies; anything else is returned as is (the same object)."""
    if traj.kind != "flip" or traj.height > 0.0:
        return traj
    return msgspec.structs.replace(traj, height=FLIP_HEIGHT_DEFAULT_M)
