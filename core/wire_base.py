"""The wire contract's building blocks: bounds, field types, the checks run on construction, the
conversion helpers and the base structs (the contract itself: :mod:`core.messages`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Annotated, Any, Literal, TypeVar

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
#: Most supervisor transitions a :class:`LowlevelStatus` carries (the newest).
TRANSITIONS_MAX = 16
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
