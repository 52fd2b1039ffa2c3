"""The wire contract: every message exchanged over Zenoh, as JSON-encoded ``msgspec`` structs.

Every message carries an envelope: ``schema`` (the wire schema version,
:data:`SCHEMA_VERSION`), ``seq`` (the producer's sequence number, ≥ 0) and ``t``
(robot time in seconds: the lowlevel loop's monotonic clock). All envelope
fields have defaults, so a client may send ``{"position": [0.5, 0.0]}`` as a
:class:`Setpoint`.

Frames and units: positions and linear velocities are in the world frame (m,
m/s, z up); angular velocities are in the torso (body) frame (rad/s);
quaternions are ``w, x, y, z`` (Hamilton, body → world), named ``quat_wxyz``.
Torques are N·m, forces N, times s, durations in fields ending ``_ms`` are ms.

Validation happens in two places, both raising :class:`core.errors.WireError`
with ``.field`` set to the offending field path (``$.position[1]``):

- on construction (``__post_init__``): finiteness of every float, vector
  lengths, ranges, unit quaternions, consistent :class:`Plan` shapes, schema
  version. A producer bug (a NaN estimate) fails where it is made.
- on :func:`decode`: additionally malformed JSON, wrong types, unknown
  fields, missing fields and bad enum values (msgspec's checks, at C speed).

Structs are frozen; arrays are tuples of floats (use :func:`as_vec3`,
:func:`as_rows` ... to convert numpy arrays, which ``msgspec`` does not encode).
"""

from __future__ import annotations

import base64
import binascii
import math
import re
import struct
from collections.abc import Iterable, Mapping, Sequence
from types import MappingProxyType
from typing import Annotated, Any, Literal, NamedTuple, Protocol, TypeVar

import msgspec

from core.errors import WireError

#: Wire schema version carried in every message's ``schema`` field.
SCHEMA_VERSION = 1

#: Largest accepted |coordinate| of any position on the wire, m.
POSITION_LIMIT_M = 1000.0
#: Largest accepted deviation of a quaternion's norm from 1.
QUAT_NORM_TOLERANCE = 1e-3
#: Accepted foot deflection ℓ (compression positive), m.
FOOT_DEFLECTION_RANGE_M = (-0.01, 0.15)
#: Largest trajectory size (square half-size / Lissajous amplitude), m.
TRAJECTORY_SIZE_MAX_M = 10.0
#: Largest flip apex boost, m.
TRAJECTORY_HEIGHT_MAX_M = 5.0
#: Largest 16-bit CANopen value (statusword, EMCY code).
UINT16_MAX = 0xFFFF
#: Largest 32-bit value (injected fault codes).
UINT32_MAX = 0xFFFF_FFFF
#: Largest counter or sequence number (a signed 64-bit integer: what C and numpy readers hold).
COUNTER_MAX = 2**63 - 1

#: Largest MPC horizon N (intervals) a plan may carry; the service's ``mpc.horizon`` is bounded by it.
#: Impacts fall on node boundaries (``service.schedule``), so a plan always has N + 1 knots.
PLAN_HORIZON_MAX = 200
#: Largest number of knots of a :class:`Plan` (N + 1).
PLAN_KNOTS_MAX = PLAN_HORIZON_MAX + 1

#: Bytes of the longest JSON a float encodes to (``-1.2345678901234567e-308``, 24) plus a separator, with room.
FLOAT_JSON_BYTES_MAX = 32
#: Bytes one character of a string takes at worst in msgspec's JSON (a control character as ``\u00XX``).
CHAR_JSON_BYTES_MAX = 6
#: Bytes of a message's envelope and field names, with room.
ENVELOPE_JSON_BYTES_MAX = 1024

#: Longest name-like string (a fault code, a drive state, a backend, a channel, a source, a status word), chars.
NAME_MAX = 128
#: Longest free-text string (a reason, a fault message, an error, a status line), chars.
TEXT_MAX = 1024
#: Longest file path or token, chars.
PATH_MAX = 4096
#: Most entries of a small name → value map (``params``, ``stages_ms``, ``detail``).
ENTRIES_MAX = 64
#: Longest Zenoh key a message names (a :class:`RecorderStatus` count's key), chars.
KEY_MAX = 256
#: Most wire keys a :class:`RecorderStatus` counts.
RECORDER_KEYS_MAX = 64
#: Most faults a :class:`LowlevelStatus` carries (the supervisor keeps at most this many).
FAULTS_MAX = 32
#: Most operator commands a :class:`LowlevelStatus` carries in its audit trail (the newest).
AUDIT_MAX = 32
#: Most drives a :class:`LowlevelStatus` carries (one per CANopen node id).
DRIVES_MAX = 127

#: Supervisor states of the lowlevel process, in order of the nominal sequence.
SUPERVISOR_STATES = ("IDLE", "ARMED", "RUNNING", "SAFE", "FAULT")
#: Hybrid modes of a plan knot.
MODES = ("flight", "ground")
#: Kinds of generated reference trajectories.
TRAJECTORY_KINDS = ("hold", "square", "lissajous", "flip")
#: Body axes a flip may rotate about (roll = body x, pitch = body y).
FLIP_AXES = ("roll", "pitch")

SupervisorState = Literal["IDLE", "ARMED", "RUNNING", "SAFE", "FAULT"]
Mode = Literal["flight", "ground"]
TrajectoryKind = Literal["hold", "square", "lissajous", "flip"]
FlipAxis = Literal["roll", "pitch"]
#: A plan's flip phase (:attr:`Plan.flip_phase`): "none" without a flip, else the service's
#: :class:`core.trajectory.FlipTimer` phase at the plan's ``t``.
FLIP_PLAN_PHASES = ("none", "idle", "waiting", "prepare", "boost", "turn", "done")
FlipPlanPhase = Literal["none", "idle", "waiting", "prepare", "boost", "turn", "done"]
#: What the robot's next contact edge does in a flip (:attr:`Plan.flip_trigger`; "" nothing).
FLIP_TRIGGERS = ("", "prepare_at_liftoff", "boost_at_touchdown", "turn_at_liftoff")
FlipTrigger = Literal["", "prepare_at_liftoff", "boost_at_touchdown", "turn_at_liftoff"]

NonNegInt = Annotated[int, msgspec.Meta(ge=0, le=COUNTER_MAX)]
NonNeg = Annotated[float, msgspec.Meta(ge=0.0)]
Coord = Annotated[float, msgspec.Meta(ge=-POSITION_LIMIT_M, le=POSITION_LIMIT_M)]
Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Position2 = tuple[Coord, Coord]
Position3 = tuple[Coord, Coord, Coord]
NodeId = Annotated[int, msgspec.Meta(ge=1, le=127)]
FootDeflection = Annotated[float, msgspec.Meta(ge=FOOT_DEFLECTION_RANGE_M[0], le=FOOT_DEFLECTION_RANGE_M[1])]
Probability = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
NonEmptyStr = Annotated[str, msgspec.Meta(min_length=1, max_length=NAME_MAX)]
#: A name-like string (:data:`NAME_MAX`), a free text (:data:`TEXT_MAX`), a path or token (:data:`PATH_MAX`).
Name = Annotated[str, msgspec.Meta(max_length=NAME_MAX)]
Text = Annotated[str, msgspec.Meta(max_length=TEXT_MAX)]
PathText = Annotated[str, msgspec.Meta(max_length=PATH_MAX)]
WireKey = Annotated[str, msgspec.Meta(max_length=KEY_MAX)]

M = TypeVar("M", bound=msgspec.Struct)


# --------------------------------------------------------------------------- checks


def _fail(field: str, problem: str) -> WireError:
    return WireError(f"{field}: {problem}", field=field)


def _finite(field: str, x: float) -> None:
    if not math.isfinite(x):
        raise _fail(field, f"must be finite, got {x!r}")


def _range(field: str, x: float, lo: float, hi: float) -> None:
    if not (lo <= x <= hi):
        raise _fail(field, f"must be within [{lo!r}, {hi!r}], got {x!r}")


def _nonneg(field: str, x: float) -> None:
    _finite(field, x)
    if x < 0.0:
        raise _fail(field, f"must be >= 0, got {x!r}")


def _int_range(field: str, x: int, lo: int, hi: int | None = None) -> None:
    if x < lo or (hi is not None and x > hi):
        bound = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise _fail(field, f"must be {bound}, got {x!r}")


def _vec(field: str, v: Sequence[float], n: int, limit: float | None = None) -> None:
    """``v`` has ``n`` finite entries, each within ±``limit`` when given."""
    if len(v) != n:
        raise _fail(field, f"must have {n} entries, got {len(v)}")
    if not math.isfinite(sum(v)):
        for i, x in enumerate(v):
            _finite(f"{field}[{i}]", x)
    if limit is not None and (max(v) > limit or min(v) < -limit):
        for i, x in enumerate(v):
            _range(f"{field}[{i}]", x, -limit, limit)


def _quat(field: str, q: Sequence[float]) -> None:
    """``q`` is a finite quaternion with norm within :data:`QUAT_NORM_TOLERANCE` of 1."""
    _vec(field, q, 4)
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
        raise _fail(field, f"must be a unit quaternion (|q| within {QUAT_NORM_TOLERANCE}), got |q| = {norm:.6g}")


def _rows(field: str, rows: Sequence[Sequence[float]], n_rows: int, width: int, limit: float | None = None) -> None:
    if len(rows) != n_rows:
        raise _fail(field, f"must have {n_rows} rows, got {len(rows)}")
    for i, row in enumerate(rows):
        _vec(f"{field}[{i}]", row, width, limit)


def _finite_values(field: str, d: Mapping[str, Any]) -> None:
    for k, v in d.items():
        if isinstance(v, float):
            _finite(f"{field}[{k!r}]", v)


# --------------------------------------------------------------------------- conversion helpers


def as_vec2(values: Iterable[Any]) -> Vec2:
    """Two Python floats from any sequence or numpy array (``msgspec`` does not encode numpy)."""
    x, y = (float(v) for v in values)
    return (x, y)


def as_vec3(values: Iterable[Any]) -> Vec3:
    """Three Python floats from any sequence or numpy array."""
    x, y, z = (float(v) for v in values)
    return (x, y, z)


def as_quat_wxyz(values: Iterable[Any]) -> Quat:
    """Four Python floats (w, x, y, z) from any sequence or numpy array."""
    w, x, y, z = (float(v) for v in values)
    return (w, x, y, z)


def as_floats(values: Iterable[Any]) -> tuple[float, ...]:
    """A tuple of Python floats from any 1-D sequence or numpy array."""
    return tuple(float(v) for v in values)


def as_rows(rows: Iterable[Iterable[Any]]) -> tuple[tuple[float, ...], ...]:
    """A tuple of float tuples from any 2-D sequence or numpy array (e.g. ``(N+1) × 3`` positions)."""
    return tuple(tuple(float(v) for v in row) for row in rows)


# --------------------------------------------------------------------------- bases


class WireStruct(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """Base of every wire struct: keyword-only, immutable, unknown fields rejected."""


class Message(WireStruct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """Base of every top-level message: the envelope.

    Fields: ``schema`` (wire schema version, must equal :data:`SCHEMA_VERSION`),
    ``seq`` (producer sequence number, ≥ 0), ``t`` (robot time, s).
    """

    schema: int = SCHEMA_VERSION
    seq: NonNegInt = 0
    t: float = 0.0

    def __post_init__(self) -> None:
        if self.schema != SCHEMA_VERSION:
            raise _fail("$.schema", f"wire schema version {self.schema!r} is not supported (expected {SCHEMA_VERSION})")
        _int_range("$.seq", self.seq, 0, COUNTER_MAX)
        _finite("$.t", self.t)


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


# --------------------------------------------------------------------------- stats and status


class MpcStats(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """One MPC update's statistics (topic ``mpc/stats``).

    ``solve_ms`` total update time ms; ``stages_ms`` per-stage times ms;
    ``status`` plan status ("solved", "shifted", ...); ``qp_status`` OSQP's
    status string; ``iterations`` OSQP iterations summed over SQP iterations;
    ``sqp_iterations``; ``primal_residual`` / ``dual_residual`` of the last QP
    (None when the solver reported none or a non-finite value);
    ``qp_failures`` cumulative failed QPs; ``flagged`` the published plan is a
    shifted previous one; ``state_seq`` the state's ``seq``; ``state_age_ms``
    age of that state when the plan was published, ms; ``setpoint_status`` the
    service's word on the last setpoint ("accepted hold at (x, y)" or "refused: why");
    ``setpoint_seq`` the ``seq`` of the setpoint that word is about (0: none, or unreadable).
    """

    solve_ms: NonNeg
    stages_ms: Annotated[dict[Name, NonNeg], msgspec.Meta(max_length=ENTRIES_MAX)] = {}
    status: Text
    qp_status: Name = ""
    iterations: NonNegInt = 0
    sqp_iterations: NonNegInt = 0
    primal_residual: NonNeg | None = None
    dual_residual: NonNeg | None = None
    qp_failures: NonNegInt = 0
    flagged: bool = False
    state_seq: NonNegInt = 0
    state_age_ms: float = 0.0
    setpoint_status: Text = ""
    setpoint_seq: NonNegInt = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        _nonneg("$.solve_ms", self.solve_ms)
        for name, ms in self.stages_ms.items():
            _nonneg(f"$.stages_ms[{name!r}]", ms)
        _int_range("$.iterations", self.iterations, 0)
        _int_range("$.sqp_iterations", self.sqp_iterations, 0)
        if self.primal_residual is not None:
            _nonneg("$.primal_residual", self.primal_residual)
        if self.dual_residual is not None:
            _nonneg("$.dual_residual", self.dual_residual)
        _int_range("$.qp_failures", self.qp_failures, 0)
        _int_range("$.state_seq", self.state_seq, 0)
        _finite("$.state_age_ms", self.state_age_ms)
        _int_range("$.setpoint_seq", self.setpoint_seq, 0, COUNTER_MAX)


class Fault(WireStruct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """A fault the lowlevel recorded: robot time ``t`` s, a short ``code``, a human ``message``.

    A fault that repeats is one entry: ``count`` occurrences (≥ 1), the first at robot time
    ``first_t`` s and the latest at ``last_t`` s (both default to ``t``, the first occurrence,
    which identifies the entry); ``message`` is the latest occurrence's.
    """

    t: float
    code: NonEmptyStr
    message: Text = ""
    count: Annotated[int, msgspec.Meta(ge=1, le=COUNTER_MAX)] = 1
    first_t: float | None = None
    last_t: float | None = None

    def __post_init__(self) -> None:
        _finite("$.t", self.t)
        if not self.code:
            raise _fail("$.code", "must not be empty")
        _int_range("$.count", self.count, 1, COUNTER_MAX)
        for name in ("first_t", "last_t"):
            if getattr(self, name) is None:
                msgspec.structs.force_setattr(self, name, self.t)
            _finite(f"$.{name}", getattr(self, name))
        if self.last_t < self.first_t:  # type: ignore[operator]  # both set just above
            raise _fail("$.last_t", f"must be >= first_t = {self.first_t!r}, got {self.last_t!r}")


class AuditEntry(WireStruct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """One operator command the lowlevel handled: robot time ``t`` s, the ``verb``, the ``operator``
    who asked ("" when none was named), whether it was accepted (``ok``) and the ``reason`` (the
    transition's reason when accepted, the refusal's when not)."""

    t: float
    verb: NonEmptyStr
    operator: Name = ""
    ok: bool
    reason: Text = ""

    def __post_init__(self) -> None:
        _finite("$.t", self.t)
        if not self.verb:
            raise _fail("$.verb", "must not be empty")


class DriveStatus(WireStruct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """One CiA 402 drive as the master sees it.

    ``node`` CANopen node id 1..127; ``state`` CiA 402 state name; ``statusword``
    0x6041 value; ``last_emcy`` last EMCY error code (0 = none); ``last_emcy_t``
    robot time s of that EMCY.
    """

    node: NodeId
    state: Name
    statusword: Annotated[int, msgspec.Meta(ge=0, le=UINT16_MAX)]
    last_emcy: Annotated[int, msgspec.Meta(ge=0, le=UINT16_MAX)] = 0
    last_emcy_t: float = 0.0

    def __post_init__(self) -> None:
        _int_range("$.node", self.node, 1, 127)
        _int_range("$.statusword", self.statusword, 0, UINT16_MAX)
        _int_range("$.last_emcy", self.last_emcy, 0, UINT16_MAX)
        _finite("$.last_emcy_t", self.last_emcy_t)


class LowlevelStatus(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """The lowlevel's health (topic ``lowlevel/status``).

    ``state`` supervisor state (IDLE, ARMED, RUNNING, SAFE, FAULT) and the
    ``reason`` of the last transition; ``backend`` ("twin", "canopen", ...);
    loop period percentiles ms; ``overruns`` count; ``plan_age_ms`` age of the
    plan in use (None when no plan was received); ``wheel_torques`` last
    commanded [3] N·m; ``foot_force`` last commanded cable force N (≥ 0);
    ``faults`` recent faults; ``decode_errors`` count of rejected payloads;
    ``drives`` per-drive status (canopen backend); ``recording``; ``publish_dropped``
    payloads the lowlevel's publishing hand-off dropped (a full queue: a put waiting in Zenoh);
    ``audit`` the newest operator commands (:class:`AuditEntry`, oldest first, at most :data:`AUDIT_MAX`);
    ``mocap_samples`` the ``mocap`` samples the backend accepted since it opened (canopen; 0 otherwise).
    """

    state: SupervisorState
    reason: Text = ""
    backend: Name
    loop_period_ms_p50: NonNeg
    loop_period_ms_p99: NonNeg
    loop_period_ms_max: NonNeg
    overruns: NonNegInt = 0
    plan_age_ms: NonNeg | None = None
    wheel_torques: Vec3
    foot_force: NonNeg
    faults: Annotated[tuple[Fault, ...], msgspec.Meta(max_length=FAULTS_MAX)] = ()
    decode_errors: NonNegInt = 0
    drives: Annotated[tuple[DriveStatus, ...], msgspec.Meta(max_length=DRIVES_MAX)] = ()
    recording: bool = False
    publish_dropped: NonNegInt = 0
    audit: Annotated[tuple[AuditEntry, ...], msgspec.Meta(max_length=AUDIT_MAX)] = ()
    mocap_samples: NonNegInt = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.state not in SUPERVISOR_STATES:
            raise _fail("$.state", f"must be one of {SUPERVISOR_STATES}, got {self.state!r}")
        _nonneg("$.loop_period_ms_p50", self.loop_period_ms_p50)
        _nonneg("$.loop_period_ms_p99", self.loop_period_ms_p99)
        _nonneg("$.loop_period_ms_max", self.loop_period_ms_max)
        _int_range("$.overruns", self.overruns, 0)
        if self.plan_age_ms is not None:
            _nonneg("$.plan_age_ms", self.plan_age_ms)
        _vec("$.wheel_torques", self.wheel_torques, 3)
        _nonneg("$.foot_force", self.foot_force)
        _int_range("$.decode_errors", self.decode_errors, 0)
        _int_range("$.mocap_samples", self.mocap_samples, 0)
        for field, length, limit in (
            ("$.reason", len(self.reason), TEXT_MAX),
            ("$.backend", len(self.backend), NAME_MAX),
            ("$.faults", len(self.faults), FAULTS_MAX),
            ("$.drives", len(self.drives), DRIVES_MAX),
            ("$.audit", len(self.audit), AUDIT_MAX),
        ):
            if length > limit:
                raise _fail(field, f"must have length <= {limit}, got {length}")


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


# --------------------------------------------------------------------------- CAN frames

#: One record of :attr:`CanFrames.records`, little-endian, 24 bytes: ``t`` f64 (offset 0),
#: ``id`` u32 (8), ``flags`` u8 (12), ``dlc`` u8 (13), two zero bytes (14), ``data`` 8 bytes (16).
CAN_RECORD = struct.Struct("<dIBB2x8s")
#: Bytes per record.
CAN_RECORD_SIZE = CAN_RECORD.size
#: ``flags`` bit: the master received the frame (clear: the master sent it).
CAN_FLAG_RX = 0x01
#: ``flags`` bit: an error frame (``id`` holds the SocketCAN error class bits).
CAN_FLAG_ERROR = 0x02
#: ``flags`` bit: a remote transmission request (no data; ``dlc`` the length requested).
CAN_FLAG_REMOTE = 0x04
#: ``flags`` bit: a 29-bit (extended) identifier.
CAN_FLAG_EXTENDED = 0x08
#: ``flags`` bit: the frame carried more than 8 data bytes (CAN FD); only the first 8 are kept.
CAN_FLAG_TRUNCATED = 0x10
#: Every defined ``flags`` bit.
CAN_FLAGS_MASK = 0x1F
#: Largest number of records in one :class:`CanFrames`.
CAN_FRAMES_MAX = 65536
#: Largest 29-bit CAN identifier (error frames may set the class bits up to 0x1FFFFFFF too).
CAN_ID_MAX = 0x1FFF_FFFF
_BASE64 = r"^[A-Za-z0-9+/]*={0,2}$"


class CanFrame(NamedTuple):
    """One decoded record of :class:`CanFrames` (``data`` the frame's bytes, at most 8)."""

    t: float
    arbitration_id: int
    rx: bool
    error: bool
    remote: bool
    extended: bool
    dlc: int
    data: bytes


class CanFrames(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """A batch of the CAN frames the lowlevel's CANopen master sent and received (topic ``lowlevel/can``).

    ``t`` robot time s the batch was taken; ``seq`` the batch number (1, 2, ...: a gap is a
    batch lost on the wire); ``channel`` the CAN channel ("can0"); ``count`` frames in
    ``records``; ``records`` those frames, oldest first, as the base64 (RFC 4648, padded) of
    ``count`` packed records of 24 bytes (:data:`CAN_RECORD`, little-endian):

    ======  ========  ====================================================================
    offset  type      field
    ======  ========  ====================================================================
    0       f64       ``t`` robot time s the frame was sent / received (commissioning
                      happens before robot time 0: negative)
    8       u32       ``id`` arbitration id (11 or 29 bits; error frames: the error class)
    12      u8        ``flags``: bit 0 received (clear: sent by the master), 1 error frame,
                      2 remote request, 3 extended id, 4 more than 8 data bytes (truncated)
    13      u8        ``dlc`` data length
    14      2 bytes   zero
    16      8 bytes   ``data``, zero-padded (the first ``min(dlc, 8)`` bytes are the frame's)
    ======  ========  ====================================================================

    ``dropped`` frames lost since the previous batch because the master's buffer was full;
    ``total`` frames the master has seen (recorded or dropped) up to this batch, so a
    recording missing batches shows ``sum(count) + sum(dropped) < total`` of the last one.
    Decode the records with :meth:`frames`.
    """

    channel: NonEmptyStr = "can0"
    count: Annotated[int, msgspec.Meta(ge=0, le=CAN_FRAMES_MAX)]
    records: Annotated[str, msgspec.Meta(pattern=_BASE64, max_length=4 * ((CAN_FRAMES_MAX * CAN_RECORD_SIZE + 2) // 3))]
    dropped: NonNegInt = 0
    total: NonNegInt = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.channel:
            raise _fail("$.channel", "must not be empty")
        _int_range("$.count", self.count, 0, CAN_FRAMES_MAX)
        _int_range("$.dropped", self.dropped, 0)
        _int_range("$.total", self.total, 0)
        expected = 4 * ((self.count * CAN_RECORD_SIZE + 2) // 3)
        if len(self.records) != expected:
            raise _fail(
                "$.records",
                f"must be the base64 of {self.count} records of {CAN_RECORD_SIZE} bytes "
                f"({expected} characters), got {len(self.records)} characters",
            )
        if self.total < self.count + self.dropped:
            raise _fail("$.total", f"must be >= count + dropped ({self.count + self.dropped}), got {self.total}")

    @classmethod
    def pack(cls, raw: bytes | bytearray | memoryview, **fields: Any) -> CanFrames:
        """A batch of the packed records ``raw`` (a multiple of :data:`CAN_RECORD_SIZE` bytes); ``fields`` the rest."""
        if len(raw) % CAN_RECORD_SIZE:
            raise _fail("$.records", f"{len(raw)} bytes is not a whole number of {CAN_RECORD_SIZE}-byte records")
        return cls(count=len(raw) // CAN_RECORD_SIZE, records=base64.b64encode(raw).decode("ascii"), **fields)

    def raw(self) -> bytes:
        """The packed records (``count`` × :data:`CAN_RECORD_SIZE` bytes); :class:`WireError` if they are not."""
        try:
            raw = base64.b64decode(self.records, validate=True)
        except (binascii.Error, ValueError) as exc:
            raise _fail("$.records", f"not valid base64: {exc}") from None
        if len(raw) != self.count * CAN_RECORD_SIZE:
            raise _fail(
                "$.records",
                f"must hold {self.count} records of {CAN_RECORD_SIZE} bytes ({self.count * CAN_RECORD_SIZE} bytes), "
                f"got {len(raw)} bytes (padded base64?)",
            )
        return raw

    def frames(self) -> list[CanFrame]:
        """The decoded records, oldest first. Raises :class:`WireError` on an undefined flag or a bad value."""
        out = []
        for i, (t, can_id, flags, dlc, data) in enumerate(CAN_RECORD.iter_unpack(self.raw())):
            if flags & ~CAN_FLAGS_MASK:
                raise _fail(f"$.records[{i}].flags", f"undefined bits 0x{flags & ~CAN_FLAGS_MASK:02X}")
            if not math.isfinite(t):
                raise _fail(f"$.records[{i}].t", f"must be finite, got {t!r}")
            if can_id > CAN_ID_MAX:
                raise _fail(f"$.records[{i}].id", f"must be <= 0x{CAN_ID_MAX:X}, got 0x{can_id:X}")
            remote = bool(flags & CAN_FLAG_REMOTE)
            out.append(
                CanFrame(
                    t=t,
                    arbitration_id=can_id,
                    rx=bool(flags & CAN_FLAG_RX),
                    error=bool(flags & CAN_FLAG_ERROR),
                    remote=remote,
                    extended=bool(flags & CAN_FLAG_EXTENDED),
                    dlc=dlc,
                    data=b"" if remote else data[: min(dlc, 8)],
                )
            )
        return out


# --------------------------------------------------------------------------- commands


class FaultSpec(WireStruct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """A fault to inject (``cmd/inject_fault``).

    ``kind`` fault name (interpreted by the HIL bus / twin); ``node`` CANopen
    node id (0 = not node-specific); ``code`` e.g. an EMCY code; ``probability``
    per-opportunity probability in [0, 1]; ``duration`` s (0 = one shot /
    until reset).
    """

    kind: NonEmptyStr
    node: Annotated[int, msgspec.Meta(ge=0, le=127)] = 0
    code: Annotated[int, msgspec.Meta(ge=0, le=UINT32_MAX)] = 0
    probability: Probability = 1.0
    duration: NonNeg = 0.0

    def __post_init__(self) -> None:
        if not self.kind:
            raise _fail("$.kind", "must not be empty")
        _int_range("$.node", self.node, 0, 127)
        _int_range("$.code", self.code, 0, UINT32_MAX)
        _finite("$.probability", self.probability)
        _range("$.probability", self.probability, 0.0, 1.0)
        _nonneg("$.duration", self.duration)


class CommandRequest(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """The payload of a ``cmd/<verb>`` query (every field optional).

    ``operator`` who asks (recorded, not trusted); ``reason`` free text recorded with
    the transition; ``params`` name → value for ``set_params``; ``fault`` for
    ``inject_fault``; ``override_preflight`` (``arm`` on a lowlevel that requires a preflight):
    the operator's written reason to arm without a passing one, recorded with the transition.
    ``token`` is deprecated: ignored and never sent (old payloads still decode). Authorization is
    the Zenoh identity of the caller (its role's certificate and the ACL of ``deploy/acl.py``);
    the dashboard's operator token gates browsers at the dashboard and never travels on the wire.
    """

    operator: Name = ""
    token: PathText = ""
    reason: Text = ""
    params: Annotated[dict[Name, float], msgspec.Meta(max_length=ENTRIES_MAX)] = {}
    fault: FaultSpec | None = None
    override_preflight: Text = ""

    def __post_init__(self) -> None:
        super().__post_init__()
        _finite_values("$.params", self.params)


class CommandReply(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """The reply to a ``cmd/<verb>`` query.

    ``ok``; ``error`` why not; ``state`` the supervisor state after the
    command; ``detail`` extra name → value.
    """

    ok: bool
    error: Text = ""
    state: Name = ""
    detail: Annotated[dict[Name, Text | float | int | bool], msgspec.Meta(max_length=ENTRIES_MAX)] = {}

    def __post_init__(self) -> None:
        super().__post_init__()
        _finite_values("$.detail", self.detail)


# --------------------------------------------------------------------------- codec


class RecorderStatus(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """The recorder's health (key ``archer/<robot>/recorder/status``, ~1 Hz and on change).

    ``recording`` a file is open and being written; ``path`` that file (or the
    last one); ``error`` why not recording ("" when recording); ``received``
    samples received; ``written`` messages written (wire and derived);
    ``decode_errors`` received payloads that failed to decode (still written);
    ``unrecorded`` samples received while not recording; ``dropped`` samples
    lost because the writer queue was full; ``failed`` samples the recorder's writer
    raised on (counted, logged, skipped); ``counts`` / ``errors`` per wire key
    received and failed-to-decode; ``started_utc`` ISO time the recorder started.
    ``t`` is the robot time of the last message seen (0 before any).
    """

    recording: bool
    path: PathText = ""
    error: Text = ""
    received: NonNegInt = 0
    written: NonNegInt = 0
    decode_errors: NonNegInt = 0
    unrecorded: NonNegInt = 0
    dropped: NonNegInt = 0
    failed: NonNegInt = 0
    counts: Annotated[dict[WireKey, NonNegInt], msgspec.Meta(max_length=RECORDER_KEYS_MAX)] = {}
    errors: Annotated[dict[WireKey, NonNegInt], msgspec.Meta(max_length=RECORDER_KEYS_MAX)] = {}
    started_utc: Name = ""


class ReplayStatus(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """A replay's position (key ``archer/<replay id>/replay/status``, ~10 Hz and on change).

    ``source`` the MCAP file; ``robot_id`` the id it was recorded under;
    ``position`` s into the session, of ``duration`` s; ``playing``; ``speed``
    the playback rate (1 = real time); ``t`` the robot time at ``position``.
    """

    source: PathText
    robot_id: Name
    position: NonNeg
    duration: NonNeg
    playing: bool
    speed: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] = 1.0


#: States of the mocap bridge (:class:`MocapStatus`).
MOCAP_BRIDGE_STATES = ("connecting", "streaming", "occluded", "stalled", "jump_hold", "error")
#: Results of the bridge's orientation check against the IMU.
MOCAP_IMU_CHECKS = ("agrees", "disagrees", "no_state")

MocapBridgeState = Literal["connecting", "streaming", "occluded", "stalled", "jump_hold", "error"]
MocapImuCheck = Literal["agrees", "disagrees", "no_state"]


class MocapStatus(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """The mocap bridge's health (topic ``mocap/status``, a few Hz; :mod:`lowlevel.mocap_bridge`).

    ``state``: "connecting" (no frame yet), "streaming", "occluded" (frames arrive, the body is
    not in them), "stalled" (no frame for the configured bound), "jump_hold" (samples dropped
    after a position jump), "error" (the library failed; ``error`` says how). ``system`` the
    ``motioncapture`` type, ``rigid_body`` the body's name. ``frames`` frames the library
    delivered; ``published`` samples put on ``mocap``; ``dropped`` / ``flagged`` counts by reason
    (see the bridge's table). ``rate_hz`` measured frame rate; ``latency_ms_p50`` / ``_p99`` of the
    published samples' latency (ms). ``imu_check`` the last orientation check ("no_state": no fresh
    lowlevel ``state`` to compare with, the check was skipped); ``tilt_error_deg`` the angle between
    the gravity directions in the body of mocap and IMU (None unchecked). ``position`` the torso
    origin [x, y, z] archer world m and ``tilt_deg`` the torso's tilt from vertical, of the last
    visible sample (None before one).
    """

    state: MocapBridgeState
    system: Name
    rigid_body: Name
    frames: NonNegInt = 0
    published: NonNegInt = 0
    dropped: Annotated[dict[Name, NonNegInt], msgspec.Meta(max_length=ENTRIES_MAX)] = {}
    flagged: Annotated[dict[Name, NonNegInt], msgspec.Meta(max_length=ENTRIES_MAX)] = {}
    rate_hz: NonNeg = 0.0
    latency_ms_p50: NonNeg = 0.0
    latency_ms_p99: NonNeg = 0.0
    imu_check: MocapImuCheck = "no_state"
    tilt_error_deg: NonNeg | None = None
    position: Position3 | None = None
    tilt_deg: NonNeg | None = None
    error: Text = ""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.state not in MOCAP_BRIDGE_STATES:
            raise _fail("$.state", f"must be one of {MOCAP_BRIDGE_STATES}, got {self.state!r}")
        if self.imu_check not in MOCAP_IMU_CHECKS:
            raise _fail("$.imu_check", f"must be one of {MOCAP_IMU_CHECKS}, got {self.imu_check!r}")
        _nonneg("$.rate_hz", self.rate_hz)
        _nonneg("$.latency_ms_p50", self.latency_ms_p50)
        _nonneg("$.latency_ms_p99", self.latency_ms_p99)
        if self.tilt_error_deg is not None:
            _nonneg("$.tilt_error_deg", self.tilt_error_deg)
        if self.position is not None:
            _vec("$.position", self.position, 3, POSITION_LIMIT_M)
        if self.tilt_deg is not None:
            _nonneg("$.tilt_deg", self.tilt_deg)


# --------------------------------------------------------------------------- preflight

#: Most checks in one :class:`Preflight` result.
PREFLIGHT_CHECKS_MAX = 64


class PreflightCheck(WireStruct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """One check of ``archer preflight``: ``name`` (``bus``, ``imu``, ``wheels`` ...), ``passed``,
    the measured ``value`` and the ``expected`` range (text with units), and ``hint``: what to do
    when it failed. ``skipped``: not run (no mocap configured: passed; a prerequisite failed: not passed)."""

    name: NonEmptyStr
    passed: bool
    value: Text = ""
    expected: Text = ""
    hint: Text = ""
    skipped: bool = False


class Preflight(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """The result of ``archer preflight`` (topic ``preflight``): ``passed`` iff every check passed;
    ``checks`` in the order run; ``profile`` the stack profile it ran for; ``duration`` s it took."""

    passed: bool
    checks: Annotated[tuple[PreflightCheck, ...], msgspec.Meta(max_length=PREFLIGHT_CHECKS_MAX)] = ()
    profile: Name = ""
    duration: NonNeg = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        _nonneg("$.duration", self.duration)
        if self.passed and not all(c.passed for c in self.checks):
            raise _fail("$.passed", "passed is true but a check failed")


#: Kinds of :class:`OperatorNote`: a free note, or a marker (a moment worth finding in the session).
OPERATOR_NOTE_KINDS = ("note", "marker")
OperatorNoteKind = Literal["note", "marker"]


class OperatorNote(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """A note or marker an operator put into the session (key ``archer/<robot>/operator/notes``; recorded).

    ``t`` the robot time (s) of the newest state the sender had; ``wall_time_utc`` ISO 8601 UTC time it
    was sent; ``operator`` who (as the dashboard knows them: not authenticated); ``kind`` "note" |
    "marker"; ``text`` free text (at most :data:`TEXT_MAX` characters; a note needs one, a marker may
    be empty). Shown escaped, like every wire string.
    """

    wall_time_utc: Name
    operator: Name = ""
    kind: OperatorNoteKind
    text: Text = ""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.kind not in OPERATOR_NOTE_KINDS:
            raise _fail("$.kind", f"must be one of {list(OPERATOR_NOTE_KINDS)}, got {self.kind!r}")
        if self.kind == "note" and not self.text.strip():
            raise _fail("$.text", "a note must not be empty (a marker may be)")


#: Every top-level message type, by class name.
MESSAGE_TYPES: Mapping[str, type[Message]] = MappingProxyType(
    {
        cls.__name__: cls
        for cls in (
            State,
            Truth,
            Plan,
            Setpoint,
            MpcStats,
            LowlevelStatus,
            Mocap,
            CommandRequest,
            CommandReply,
            RecorderStatus,
            ReplayStatus,
            CanFrames,
            MocapStatus,
            Preflight,
            OperatorNote,
        )
    }
)
#: Nested (envelope-less) wire structs, by class name.
NESTED_TYPES: Mapping[str, type[WireStruct]] = MappingProxyType(
    {cls.__name__: cls for cls in (Trajectory, Fault, AuditEntry, DriveStatus, FaultSpec, PreflightCheck)}
)


def _text_bytes(chars: int) -> int:
    """Bytes of a JSON string of ``chars`` characters at worst, with its quotes and a separator."""
    return 3 + chars * CHAR_JSON_BYTES_MAX


def _map_bytes(entries: int, value_bytes: int, key_chars: int = NAME_MAX) -> int:
    """Bytes of a JSON object of ``entries`` name → value pairs at worst."""
    return 2 + entries * (_text_bytes(key_chars) + value_bytes)


_F, _E = FLOAT_JSON_BYTES_MAX, ENVELOPE_JSON_BYTES_MAX
_TRAJECTORY_BYTES = _E + 8 * _F
_FAULT_BYTES = _E + 4 * _F + _text_bytes(NAME_MAX) + _text_bytes(TEXT_MAX)
_AUDIT_BYTES = _E + 2 * _F + 2 * _text_bytes(NAME_MAX) + _text_bytes(TEXT_MAX)
_DRIVE_BYTES = _E + 4 * _F + _text_bytes(NAME_MAX)
_FAULT_SPEC_BYTES = _E + 4 * _F + _text_bytes(NAME_MAX)
#: One plan knot at worst: 17 floats (time, position, quaternion, velocity, rate, input), a mode, 5 rows' brackets.
_KNOT_BYTES = 17 * _F + _text_bytes(len("flight")) + 5 * 3
_PREFLIGHT_CHECK_BYTES = _E + 2 * _F + _text_bytes(NAME_MAX) + 3 * _text_bytes(TEXT_MAX)
_CAN_RECORDS_BYTES = 4 * ((CAN_FRAMES_MAX * CAN_RECORD_SIZE + 2) // 3)

#: Largest accepted payload per wire type (by class name), bytes, checked before JSON parsing:
#: the encoding of the largest message the struct's own bounds allow (:data:`PLAN_KNOTS_MAX`,
#: :data:`TEXT_MAX`, ...), each float and character at its longest, with room.
PAYLOAD_BYTES_MAX: Mapping[str, int] = MappingProxyType(
    {
        "State": _E + 22 * _F,
        "Truth": _E + 22 * _F,
        "Plan": _E + 3 * _F + _text_bytes(NAME_MAX) + PLAN_KNOTS_MAX * _KNOT_BYTES,
        "Setpoint": _E + 3 * _F + _text_bytes(NAME_MAX) + _TRAJECTORY_BYTES,
        "MpcStats": _E + 12 * _F + _map_bytes(ENTRIES_MAX, _F) + _text_bytes(NAME_MAX) + 2 * _text_bytes(TEXT_MAX),
        "LowlevelStatus": _E
        + 12 * _F
        + _text_bytes(TEXT_MAX)
        + _text_bytes(NAME_MAX)
        + FAULTS_MAX * _FAULT_BYTES
        + DRIVES_MAX * _DRIVE_BYTES
        + AUDIT_MAX * _AUDIT_BYTES,
        "Mocap": _E + 5 * _F,
        "MocapStatus": _E
        + 12 * _F
        + 2 * _text_bytes(NAME_MAX)
        + _text_bytes(TEXT_MAX)
        + 4 * _text_bytes(NAME_MAX)
        + 2 * _map_bytes(ENTRIES_MAX, _F),
        "CommandRequest": _E
        + _text_bytes(NAME_MAX)
        + _text_bytes(PATH_MAX)
        + _text_bytes(TEXT_MAX)
        + _map_bytes(ENTRIES_MAX, _F)
        + _FAULT_SPEC_BYTES
        + _text_bytes(TEXT_MAX),
        "CommandReply": _E
        + _text_bytes(TEXT_MAX)
        + _text_bytes(NAME_MAX)
        + _map_bytes(ENTRIES_MAX, _text_bytes(TEXT_MAX)),
        "RecorderStatus": _E
        + 8 * _F
        + _text_bytes(PATH_MAX)
        + _text_bytes(TEXT_MAX)
        + _text_bytes(NAME_MAX)
        + 2 * _map_bytes(RECORDER_KEYS_MAX, _F, key_chars=KEY_MAX),
        "ReplayStatus": _E + 5 * _F + _text_bytes(PATH_MAX) + _text_bytes(NAME_MAX),
        "CanFrames": _E + 5 * _F + _text_bytes(NAME_MAX) + _CAN_RECORDS_BYTES,
        "OperatorNote": _E + 3 * _text_bytes(NAME_MAX) + _text_bytes(TEXT_MAX),
        "Trajectory": _TRAJECTORY_BYTES,
        "Fault": _FAULT_BYTES,
        "AuditEntry": _AUDIT_BYTES,
        "DriveStatus": _DRIVE_BYTES,
        "FaultSpec": _FAULT_SPEC_BYTES,
        "Preflight": _E + 2 * _F + _text_bytes(NAME_MAX) + PREFLIGHT_CHECKS_MAX * _PREFLIGHT_CHECK_BYTES,
        "PreflightCheck": _PREFLIGHT_CHECK_BYTES,
    }
)
#: Longest text of a decode error taken from the payload (msgspec's reason, a field name), chars.
WIRE_ERROR_DETAIL_MAX = 160


class _Envelope(msgspec.Struct):
    """Reads only the schema version of any message (unknown fields ignored)."""

    schema: int = SCHEMA_VERSION


_ENCODER = msgspec.json.Encoder()
_DECODERS: Mapping[type, msgspec.json.Decoder[Any]] = MappingProxyType(
    {cls: msgspec.json.Decoder(cls) for cls in (*MESSAGE_TYPES.values(), *NESTED_TYPES.values())}
)
_ENVELOPE_DECODER = msgspec.json.Decoder(_Envelope)
_AT_PATH = re.compile(r"^(?P<msg>.*) - at (?P<key>`key` in )?`(?P<path>\$[^`]*)`$", re.DOTALL)
_NAMED_FIELD = re.compile(r"(?:unknown|required) field `(?P<name>[^`]+)`")


def encode(msg: msgspec.Struct) -> bytes:
    """JSON bytes of a wire struct. Raises :class:`WireError` if a field holds an unencodable value (numpy)."""
    try:
        return _ENCODER.encode(msg)
    except TypeError as exc:
        raise WireError(
            f"{type(msg).__name__}: cannot encode: {exc} (convert numpy values with as_vec3 / as_rows / float())"
        ) from None


def _join(prefix: str, rel: str) -> str:
    """``$.trajectory`` + ``$.size`` → ``$.trajectory.size``."""
    return prefix + rel[1:] if rel.startswith("$") else f"{prefix}.{rel}"


def _clip(text: str, limit: int = WIRE_ERROR_DETAIL_MAX) -> str:
    """``text``, cut to ``limit`` characters (an ellipsis marks the cut)."""
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _validation_error(exc: msgspec.ValidationError, where: str, key: str | None) -> WireError:
    text = str(exc)
    m = _AT_PATH.match(text)
    reason, prefix = (m.group("msg"), m.group("path")) if m else (text, "$")
    if m and m.group("key"):
        reason = f"a key: {reason}"
    cause = exc.__cause__
    if isinstance(cause, WireError) and cause.field is not None:
        field = _join(prefix, cause.field)
        reason = str(cause).split(": ", 1)[-1]
    elif (named := _NAMED_FIELD.search(reason)) is not None:
        field = _join(prefix, named.group("name"))
    else:
        field = prefix
    if reason == "Number out of range":
        reason = "Number out of range (overflows a float: non-finite values are rejected)"
    field, reason = _clip(field), _clip(reason)
    return WireError(f"{where}: {field}: {reason}", field=field, key=key)


class ZenohPayload(Protocol):
    """A received payload that knows its size before it is copied out (``zenoh.ZBytes``)."""

    def __len__(self) -> int: ...

    def to_bytes(self) -> bytes: ...


def _payload_bytes(
    data: bytes | bytearray | memoryview | str | ZenohPayload, limit: int
) -> tuple[int, bytes | bytearray | memoryview]:
    """The payload's size in bytes, and the payload as bytes when that size is within ``limit``
    (a :class:`ZenohPayload` beyond it is never copied: copying holds the GIL too)."""
    if isinstance(data, bytes | bytearray):
        return len(data), data
    if isinstance(data, str):
        if len(data) > limit:  # at least one byte per character: too long whatever it encodes to
            return len(data), b""
        raw = data.encode("utf-8", errors="surrogatepass")
        return len(raw), raw
    if isinstance(data, memoryview):
        return data.nbytes, data
    size = len(data)
    return size, (data.to_bytes() if size <= limit else b"")


def decode(data: bytes | bytearray | memoryview | str | ZenohPayload, cls: type[M], *, key: str | None = None) -> M:
    """Decode and validate a JSON payload into ``cls`` (a type of :data:`MESSAGE_TYPES` or :data:`NESTED_TYPES`).

    Raises :class:`WireError` (``.field`` the offending path, ``.key`` = ``key``)
    for a payload larger than :data:`PAYLOAD_BYTES_MAX` of ``cls`` (checked before
    parsing; ``.size`` and ``.limit`` in bytes), malformed JSON (also nested too
    deep, invalid UTF-8), wrong types, unknown or missing fields, non-finite or
    out-of-range values, strings and arrays beyond their bounds, non-unit
    quaternions, inconsistent plans and a schema version other than
    :data:`SCHEMA_VERSION`. No other exception escapes for any input bytes.
    """
    decoder = _DECODERS.get(cls)
    if decoder is None:
        raise TypeError(f"decode: {cls!r} is not a wire type (have {sorted(MESSAGE_TYPES) + sorted(NESTED_TYPES)})")
    where = cls.__name__ if key is None else f"{cls.__name__} on {key!r}"
    limit = PAYLOAD_BYTES_MAX[cls.__name__]
    size, raw = _payload_bytes(data, limit)
    if size > limit:
        raise WireError(
            f"{where}: payload of {size} bytes exceeds the {limit}-byte limit of {cls.__name__}",
            key=key,
            size=size,
            limit=limit,
        )
    try:
        result: M = decoder.decode(raw)
    except msgspec.ValidationError as exc:
        if issubclass(cls, Message):
            try:
                version = _ENVELOPE_DECODER.decode(raw).schema
            except (msgspec.DecodeError, RecursionError, MemoryError):
                version = SCHEMA_VERSION
            if version != SCHEMA_VERSION:
                reason = f"wire schema version {_clip(repr(version))} is not supported (expected {SCHEMA_VERSION})"
                raise WireError(f"{where}: $.schema: {reason}", field="$.schema", key=key) from None
        raise _validation_error(exc, where, key) from None
    except msgspec.DecodeError as exc:
        raise WireError(f"{where}: malformed JSON: {_clip(str(exc))}", field=None, key=key) from None
    except RecursionError:
        raise WireError(f"{where}: malformed JSON: nested too deep", field=None, key=key) from None
    except MemoryError:
        raise WireError(f"{where}: payload of {size} bytes: out of memory while decoding", key=key) from None
    except WireError:
        raise
    except (ValueError, UnicodeDecodeError, OverflowError) as exc:
        # Any other failure of the C decoder on hostile bytes (a WireError from a __post_init__ arrives as a
        # msgspec.ValidationError above); a payload never becomes any other exception.
        reason = _clip(f"{type(exc).__name__}: {exc}")
        raise WireError(f"{where}: undecodable payload: {reason}", field=None, key=key) from None
    return result


def json_schema(cls: type[msgspec.Struct]) -> dict[str, Any]:
    """A JSON Schema (Draft 2020-12) of a wire struct, with the struct itself at the root.

    Nested structs are under ``$defs``; the struct's docstring is its ``description``.
    """
    raw = msgspec.json.schema(cls)
    defs: dict[str, Any] = dict(raw.get("$defs", {}))
    root = defs.pop(cls.__name__, None)
    if root is None:
        raise TypeError(f"json_schema: {cls!r} is not a msgspec Struct")
    schema: dict[str, Any] = {"$schema": "https://json-schema.org/draft/2020-12/schema", **root}
    if defs:
        schema["$defs"] = defs
    return schema
