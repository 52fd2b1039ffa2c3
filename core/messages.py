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

import re
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any, Protocol

import msgspec

from core.errors import WireError
from core.wire_base import (
    AUDIT_MAX,
    CHAR_JSON_BYTES_MAX,
    COUNTER_MAX,
    DRIVES_MAX,
    ENTRIES_MAX,
    ENVELOPE_JSON_BYTES_MAX,
    FAULTS_MAX,
    FLIP_AXES,
    FLIP_PLAN_PHASES,
    FLIP_TRIGGERS,
    FLOAT_JSON_BYTES_MAX,
    FOOT_DEFLECTION_RANGE_M,
    KEY_MAX,
    MODES,
    NAME_MAX,
    PATH_MAX,
    PLAN_HORIZON_MAX,
    PLAN_KNOTS_MAX,
    POSITION_LIMIT_M,
    QUAT_NORM_TOLERANCE,
    RECORDER_KEYS_MAX,
    SCHEMA_VERSION,
    SUPERVISOR_STATES,
    TEXT_MAX,
    TRAJECTORY_HEIGHT_MAX_M,
    TRAJECTORY_KINDS,
    TRAJECTORY_SIZE_MAX_M,
    TRANSITIONS_MAX,
    UINT16_MAX,
    UINT32_MAX,
    Coord,
    FlipAxis,
    FlipPlanPhase,
    FlipTrigger,
    FootDeflection,
    M,
    Message,
    Mode,
    Name,
    NodeId,
    NonEmptyStr,
    NonNeg,
    NonNegInt,
    PathText,
    Position2,
    Position3,
    Probability,
    Quat,
    SupervisorState,
    Text,
    TrajectoryKind,
    Vec2,
    Vec3,
    WireKey,
    WireStruct,
    as_floats,
    as_quat_wxyz,
    as_rows,
    as_vec2,
    as_vec3,
)
from core.wire_can import (
    CAN_FLAG_ERROR,
    CAN_FLAG_EXTENDED,
    CAN_FLAG_REMOTE,
    CAN_FLAG_RX,
    CAN_FLAG_TRUNCATED,
    CAN_FLAGS_MASK,
    CAN_FRAMES_MAX,
    CAN_ID_MAX,
    CAN_RECORD,
    CAN_RECORD_SIZE,
    CanFrame,
    CanFrames,
)
from core.wire_commands import (
    OPERATOR_NOTE_KINDS,
    CommandReply,
    CommandRequest,
    FaultSpec,
    OperatorNote,
    OperatorNoteKind,
)
from core.wire_motion import (
    MOCAP_FLAG_ORIENTATION_UNCHECKED,
    MOCAP_FLAG_REACQUIRED,
    MOCAP_FLAGS_MASK,
    Mocap,
    Plan,
    Setpoint,
    State,
    Trajectory,
    Truth,
)
from core.wire_status import (
    MOCAP_BRIDGE_STATES,
    MOCAP_IMU_CHECKS,
    PREFLIGHT_CHECKS_MAX,
    AuditEntry,
    DriveStatus,
    Fault,
    LowlevelStatus,
    MocapBridgeState,
    MocapImuCheck,
    MocapStatus,
    MpcStats,
    Preflight,
    PreflightCheck,
    RecorderStatus,
    ReplayStatus,
    SupervisorTransition,
)

__all__ = [
    "AUDIT_MAX",
    "CAN_FLAGS_MASK",
    "CAN_FLAG_ERROR",
    "CAN_FLAG_EXTENDED",
    "CAN_FLAG_REMOTE",
    "CAN_FLAG_RX",
    "CAN_FLAG_TRUNCATED",
    "CAN_FRAMES_MAX",
    "CAN_ID_MAX",
    "CAN_RECORD",
    "CAN_RECORD_SIZE",
    "CHAR_JSON_BYTES_MAX",
    "COUNTER_MAX",
    "DRIVES_MAX",
    "ENTRIES_MAX",
    "ENVELOPE_JSON_BYTES_MAX",
    "FAULTS_MAX",
    "FLIP_AXES",
    "FLIP_PLAN_PHASES",
    "FLIP_TRIGGERS",
    "FLOAT_JSON_BYTES_MAX",
    "FOOT_DEFLECTION_RANGE_M",
    "KEY_MAX",
    "MOCAP_BRIDGE_STATES",
    "MOCAP_FLAGS_MASK",
    "MOCAP_FLAG_ORIENTATION_UNCHECKED",
    "MOCAP_FLAG_REACQUIRED",
    "MOCAP_IMU_CHECKS",
    "MODES",
    "NAME_MAX",
    "OPERATOR_NOTE_KINDS",
    "PATH_MAX",
    "PLAN_HORIZON_MAX",
    "PLAN_KNOTS_MAX",
    "POSITION_LIMIT_M",
    "PREFLIGHT_CHECKS_MAX",
    "QUAT_NORM_TOLERANCE",
    "RECORDER_KEYS_MAX",
    "SCHEMA_VERSION",
    "SUPERVISOR_STATES",
    "TEXT_MAX",
    "TRAJECTORY_HEIGHT_MAX_M",
    "TRAJECTORY_KINDS",
    "TRAJECTORY_SIZE_MAX_M",
    "TRANSITIONS_MAX",
    "UINT16_MAX",
    "UINT32_MAX",
    "AuditEntry",
    "CanFrame",
    "CanFrames",
    "CommandReply",
    "CommandRequest",
    "Coord",
    "DriveStatus",
    "Fault",
    "FaultSpec",
    "FlipAxis",
    "FlipPlanPhase",
    "FlipTrigger",
    "FootDeflection",
    "LowlevelStatus",
    "M",
    "Message",
    "Mocap",
    "MocapBridgeState",
    "MocapImuCheck",
    "MocapStatus",
    "Mode",
    "MpcStats",
    "Name",
    "NodeId",
    "NonEmptyStr",
    "NonNeg",
    "NonNegInt",
    "OperatorNote",
    "OperatorNoteKind",
    "PathText",
    "Plan",
    "Position2",
    "Position3",
    "Preflight",
    "PreflightCheck",
    "Probability",
    "Quat",
    "RecorderStatus",
    "ReplayStatus",
    "Setpoint",
    "State",
    "SupervisorState",
    "SupervisorTransition",
    "Text",
    "Trajectory",
    "TrajectoryKind",
    "Truth",
    "Vec2",
    "Vec3",
    "WireKey",
    "WireStruct",
    "as_floats",
    "as_quat_wxyz",
    "as_rows",
    "as_vec2",
    "as_vec3",
]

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
    {
        cls.__name__: cls
        for cls in (Trajectory, Fault, AuditEntry, SupervisorTransition, DriveStatus, FaultSpec, PreflightCheck)
    }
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
_TRANSITION_BYTES = _E + _F + 2 * _text_bytes(len("RUNNING")) + _text_bytes(TEXT_MAX)
_DRIVE_BYTES = _E + 8 * _F + _text_bytes(NAME_MAX)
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
        + AUDIT_MAX * _AUDIT_BYTES
        + TRANSITIONS_MAX * _TRANSITION_BYTES,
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
        "SupervisorTransition": _TRANSITION_BYTES,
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
