"""Wire messages of the robot's motion: ``State``/``Truth``, the MPC's ``Plan``, setpoints and their
``Trajectory``, ``Mocap`` samples (:mod:`core.messages` re-exports them).
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from core.wire_base import (
    FLIP_AXES,
    FLIP_PLAN_PHASES,
    FLIP_TRIGGERS,
    FOOT_DEFLECTION_RANGE_M,
    MODES,
    PLAN_HORIZON_MAX,
    PLAN_KNOTS_MAX,
    POSITION_LIMIT_M,
    TRAJECTORY_HEIGHT_MAX_M,
    TRAJECTORY_KINDS,
    TRAJECTORY_SIZE_MAX_M,
    FlipAxis,
    FlipPlanPhase,
    FlipTrigger,
    FootDeflection,
    Message,
    Mode,
    Name,
    NonNeg,
    NonNegInt,
    Position2,
    Position3,
    Quat,
    TrajectoryKind,
    Vec3,
    WireStruct,
    _fail,
    _finite,
    _int_range,
    _nonneg,
    _quat,
    _range,
    _rows,
    _vec,
)

# --------------------------------------------------------------------------- state


class _Kinematics(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    position: Position3
    quat_wxyz: Quat
    velocity: Vec3
    angular_velocity_body: Vec3
    contact: bool
    wheel_angles: Vec3
    wheel_speeds: Vec3
    foot_deflection: FootDeflection
    foot_velocity: float

    def __post_init__(self) -> None:
        super().__post_init__()
        _vec("$.position", self.position, 3, POSITION_LIMIT_M)
        _quat("$.quat_wxyz", self.quat_wxyz)
        _vec("$.velocity", self.velocity, 3)
        _vec("$.angular_velocity_body", self.angular_velocity_body, 3)
        _vec("$.wheel_angles", self.wheel_angles, 3)
        _vec("$.wheel_speeds", self.wheel_speeds, 3)
        _finite("$.foot_deflection", self.foot_deflection)
        _range("$.foot_deflection", self.foot_deflection, *FOOT_DEFLECTION_RANGE_M)
        _finite("$.foot_velocity", self.foot_velocity)


class State(_Kinematics, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """The lowlevel's state estimate (topic ``state``).

    ``position`` torso [x, y, z] world m; ``quat_wxyz`` torso orientation (body →
    world, unit within 1e-3); ``velocity`` torso linear velocity, world m/s;
    ``angular_velocity_body`` torso rate, body rad/s; ``contact`` foot on the
    ground; ``wheel_angles`` [3] rad; ``wheel_speeds`` [3] rad/s (relative to the
    torso); ``foot_deflection`` ℓ m (compression positive, in [-0.01, 0.15]);
    ``foot_velocity`` dℓ/dt m/s.
    """


class Truth(_Kinematics, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """The twin's ground truth (topic ``truth``); same fields and frames as :class:`State`."""


# --------------------------------------------------------------------------- plan


class Plan(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """The MPC's horizon (topic ``plan``), N intervals / N+1 knots (1 <= N <= :data:`PLAN_HORIZON_MAX`).

    ``t`` is the robot time of the state the plan was computed from,
    ``state_seq`` that state's ``seq``. Per knot (N+1 rows): ``times`` absolute
    robot times s (strictly increasing), ``modes`` ("flight" | "ground"),
    ``positions`` world m, ``quats_wxyz`` (body → world, unit),
    ``velocities`` world m/s, ``angular_velocities_body`` body rad/s. Per
    interval (N rows): ``inputs`` wheel torques N·m. ``status`` e.g. "solved",
    "shifted"; ``flagged`` is True when this is the previous plan shifted in
    time after a failed solve; ``deadline`` robot time s after which the plan
    must not be used.

    The flip (the service owns its phase; docs/decisions.md "Flips"): ``flip_phase``
    the phase at ``t`` ("none" without a flip); ``flip_trigger`` what the robot's next
    contact edge does: "prepare_at_liftoff" (the foot pre-loads ℓ_b in that flight),
    "boost_at_touchdown" (the foot holds the cable in that stance until the boost's apex
    height is paid), "turn_at_liftoff" (the turn, planned by the MPC), "" nothing;
    ``flip_armed_at`` robot time s (t0 + at) from which a lift-off counts for the trigger;
    ``flip_boost_height_m`` m of apex the boost stance adds; ``flip_axis`` "roll" | "pitch" ("" without a
    flip); ``flip_t_start`` the turn's start (the lift-off the service counted, robot time s),
    ``None`` before it. The lowlevel fires only what the newest fresh plan names, on its own
    contact edges, and during the turn measures the tilt limit from the plan's attitude.
    """

    state_seq: NonNegInt = 0
    times: Annotated[tuple[float, ...], msgspec.Meta(max_length=PLAN_KNOTS_MAX)]
    modes: Annotated[tuple[Mode, ...], msgspec.Meta(max_length=PLAN_KNOTS_MAX)]
    positions: Annotated[tuple[Position3, ...], msgspec.Meta(max_length=PLAN_KNOTS_MAX)]
    quats_wxyz: Annotated[tuple[Quat, ...], msgspec.Meta(max_length=PLAN_KNOTS_MAX)]
    velocities: Annotated[tuple[Vec3, ...], msgspec.Meta(max_length=PLAN_KNOTS_MAX)]
    angular_velocities_body: Annotated[tuple[Vec3, ...], msgspec.Meta(max_length=PLAN_KNOTS_MAX)]
    inputs: Annotated[tuple[Vec3, ...], msgspec.Meta(max_length=PLAN_HORIZON_MAX)]
    status: Name
    flagged: bool = False
    deadline: float
    flip_phase: FlipPlanPhase = "none"
    flip_trigger: FlipTrigger = ""
    flip_armed_at: float = 0.0
    flip_boost_height_m: Annotated[float, msgspec.Meta(ge=0.0, le=TRAJECTORY_HEIGHT_MAX_M)] = 0.0
    flip_axis: Literal["", "roll", "pitch"] = ""
    flip_t_start: float | None = None

    @property
    def horizon(self) -> int:
        """N, the number of intervals (rows of ``inputs``)."""
        return len(self.inputs)

    def __post_init__(self) -> None:
        super().__post_init__()
        _int_range("$.state_seq", self.state_seq, 0)
        knots = len(self.times)
        if not 2 <= knots <= PLAN_KNOTS_MAX:
            raise _fail("$.times", f"must have 2 to {PLAN_KNOTS_MAX} knots (1 <= N <= {PLAN_HORIZON_MAX}), got {knots}")
        _vec("$.times", self.times, knots)
        for i in range(1, knots):
            if not self.times[i] > self.times[i - 1]:
                raise _fail(
                    f"$.times[{i}]", f"must be strictly increasing, got {self.times[i]!r} after {self.times[i - 1]!r}"
                )
        if len(self.modes) != knots:
            raise _fail("$.modes", f"must have {knots} entries (len(times)), got {len(self.modes)}")
        for i, mode in enumerate(self.modes):
            if mode not in MODES:
                raise _fail(f"$.modes[{i}]", f"must be one of {MODES}, got {mode!r}")
        _rows("$.positions", self.positions, knots, 3, POSITION_LIMIT_M)
        if len(self.quats_wxyz) != knots:
            raise _fail("$.quats_wxyz", f"must have {knots} rows, got {len(self.quats_wxyz)}")
        for i, q in enumerate(self.quats_wxyz):
            _quat(f"$.quats_wxyz[{i}]", q)
        _rows("$.velocities", self.velocities, knots, 3)
        _rows("$.angular_velocities_body", self.angular_velocities_body, knots, 3)
        _rows("$.inputs", self.inputs, knots - 1, 3)
        _finite("$.deadline", self.deadline)
        _finite("$.flip_armed_at", self.flip_armed_at)
        if self.flip_t_start is not None:
            _finite("$.flip_t_start", self.flip_t_start)
        if self.flip_phase not in FLIP_PLAN_PHASES:
            raise _fail("$.flip_phase", f"must be one of {FLIP_PLAN_PHASES}, got {self.flip_phase!r}")
        if self.flip_trigger not in FLIP_TRIGGERS:
            raise _fail("$.flip_trigger", f"must be one of {FLIP_TRIGGERS}, got {self.flip_trigger!r}")
        if (self.flip_phase == "none") != (self.flip_axis == ""):
            raise _fail(
                "$.flip_axis",
                f"must be '' exactly when flip_phase is 'none' (phase {self.flip_phase!r}, axis {self.flip_axis!r})",
            )
        if self.flip_phase == "none" and self.flip_trigger:
            raise _fail("$.flip_trigger", f"must be '' without a flip (flip_phase 'none'), got {self.flip_trigger!r}")


# --------------------------------------------------------------------------- setpoint


class Trajectory(WireStruct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """A generated reference (the scenario's ``[trajectory]`` table); see :mod:`core.trajectory`.

    ``kind`` "hold" | "square" | "lissajous" | "flip"; ``size`` m (square
    half-size / Lissajous amplitude, in (0, 10]); ``period`` s (> 0); ``axis``
    "roll" | "pitch" (flip); ``at`` s after ``t0`` the flip starts (≥ 0);
    ``center`` [x, y] world m; ``height`` flip apex boost m (0 = none); ``t0``
    robot time s the trajectory starts.
    """

    kind: TrajectoryKind
    size: Annotated[float, msgspec.Meta(gt=0.0, le=TRAJECTORY_SIZE_MAX_M)] = 1.0
    period: Annotated[float, msgspec.Meta(gt=0.0)] = 20.0
    axis: FlipAxis = "pitch"
    at: NonNeg = 3.0
    center: Position2 = (0.0, 0.0)
    height: Annotated[float, msgspec.Meta(ge=0.0, le=TRAJECTORY_HEIGHT_MAX_M)] = 0.0
    t0: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in TRAJECTORY_KINDS:
            raise _fail("$.kind", f"must be one of {TRAJECTORY_KINDS}, got {self.kind!r}")
        if self.axis not in FLIP_AXES:
            raise _fail("$.axis", f"must be one of {FLIP_AXES}, got {self.axis!r}")
        _finite("$.size", self.size)
        if not 0.0 < self.size <= TRAJECTORY_SIZE_MAX_M:
            raise _fail("$.size", f"must be within (0, {TRAJECTORY_SIZE_MAX_M}], got {self.size!r}")
        _finite("$.period", self.period)
        if self.period <= 0.0:
            raise _fail("$.period", f"must be > 0, got {self.period!r}")
        _nonneg("$.at", self.at)
        _vec("$.center", self.center, 2, POSITION_LIMIT_M)
        _finite("$.height", self.height)
        _range("$.height", self.height, 0.0, TRAJECTORY_HEIGHT_MAX_M)
        _finite("$.t0", self.t0)


class Setpoint(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """A target for the MPC (topic ``setpoint``).

    ``position`` [x, y] world m; ``trajectory`` a generated reference that
    replaces ``position`` when given; ``source`` who sent it (free text).
    """

    position: Position2
    trajectory: Trajectory | None = None
    source: Name = ""

    def __post_init__(self) -> None:
        super().__post_init__()
        _vec("$.position", self.position, 2, POSITION_LIMIT_M)


# --------------------------------------------------------------------------- mocap


#: :attr:`Mocap.flags` bit: the bridge could not compare the orientation with the IMU (no fresh ``state``).
MOCAP_FLAG_ORIENTATION_UNCHECKED = 0x01
#: :attr:`Mocap.flags` bit: the first sample after the bridge re-anchored on a jumped track.
MOCAP_FLAG_REACQUIRED = 0x02
#: Every defined :attr:`Mocap.flags` bit.
MOCAP_FLAGS_MASK = 0x03


class Mocap(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """A motion-capture sample (topic ``mocap``).

    ``position`` marker [x, y, z] world m; ``latency`` s between the
    measurement and ``t`` (the sample describes the robot at ``t - latency``);
    ``flags`` bits of ``MOCAP_FLAG_*`` (0: every check of the bridge passed; a
    sample that failed a check is not published at all, see
    :mod:`lowlevel.mocap_bridge`).
    """

    position: Position3
    latency: NonNeg = 0.0
    flags: Annotated[int, msgspec.Meta(ge=0, le=MOCAP_FLAGS_MASK)] = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        _vec("$.position", self.position, 3, POSITION_LIMIT_M)
        _nonneg("$.latency", self.latency)
        _int_range("$.flags", self.flags, 0, MOCAP_FLAGS_MASK)
