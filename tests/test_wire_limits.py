"""The wire's size limits and decoding robustness: hostile bytes only ever become a WireError.

Every wire type has a payload limit in bytes (:data:`core.messages.PAYLOAD_BYTES_MAX`), checked
before JSON parsing, and bounds after it (plan knots, strings, arrays). The largest message the
bounds allow fits its limit; a payload one byte over is refused naming the key, the size and the
limit; deeply nested, malformed, NaN/Inf and random payloads raise nothing but ``WireError``.
"""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_messages import _samples

from core import messages as m
from core.errors import WireError

ALL_TYPES: list[type[m.WireStruct]] = [*m.MESSAGE_TYPES.values(), *m.NESTED_TYPES.values()]
#: One valid encoded sample per top-level type.
SAMPLES: dict[type[m.WireStruct], bytes] = {type(msg): m.encode(msg) for msg in _samples()}
#: The longest JSON a float takes (17 significant digits and a 3-digit exponent).
WIDE_FLOAT = -1.2345678901234567e-300


def _ids(cls: type[m.WireStruct]) -> str:
    return cls.__name__


def test_every_wire_type_has_a_payload_limit() -> None:
    assert set(m.PAYLOAD_BYTES_MAX) == {cls.__name__ for cls in ALL_TYPES}
    assert all(limit > 0 for limit in m.PAYLOAD_BYTES_MAX.values())


@pytest.mark.parametrize("cls", list(SAMPLES), ids=_ids)
def test_a_payload_over_the_limit_is_refused_before_parsing(cls: type[m.Message]) -> None:
    limit = m.PAYLOAD_BYTES_MAX[cls.__name__]
    valid = SAMPLES[cls]
    at_limit = valid + b" " * (limit - len(valid))  # JSON allows trailing whitespace: still valid
    assert isinstance(m.decode(at_limit, cls), cls)
    key = f"archer/archer/{cls.__name__.lower()}"
    for over in (at_limit + b" ", bytearray(at_limit + b" "), memoryview(at_limit + b" "), (at_limit + b" ").decode()):
        with pytest.raises(WireError) as info:
            m.decode(over, cls, key=key)
        err = info.value
        assert (err.key, err.size, err.limit) == (key, limit + 1, limit)
        assert f"{limit + 1} bytes" in str(err) and f"{limit}-byte limit" in str(err) and key in str(err)


def test_a_str_payload_counts_utf8_bytes() -> None:
    limit = m.PAYLOAD_BYTES_MAX["Setpoint"]
    source = "€" * ((limit - 64) // 2)  # fewer characters than the limit, more bytes (3 each)
    payload = '{"position": [0, 0], "source": "' + source + '"}'
    assert len(payload) <= limit < len(payload.encode())
    with pytest.raises(WireError) as info:
        m.decode(payload, m.Setpoint)
    assert info.value.size == len(payload.encode())


def _widest_plan(knots: int) -> m.Plan:
    """A valid plan of ``knots`` knots whose every float takes the longest JSON."""
    eps = 1e-3 + 1.2345678901234567e-17
    flight: tuple[m.Mode, ...] = ("flight",)
    return m.Plan(
        seq=2**63 - 1,
        t=WIDE_FLOAT,
        state_seq=2**63 - 1,
        times=tuple(WIDE_FLOAT + eps * k for k in range(knots)),
        modes=flight * knots,
        positions=((WIDE_FLOAT, WIDE_FLOAT, WIDE_FLOAT),) * knots,
        quats_wxyz=((1.0 - 1.2345678901234567e-7, WIDE_FLOAT, WIDE_FLOAT, WIDE_FLOAT),) * knots,
        velocities=((WIDE_FLOAT, WIDE_FLOAT, WIDE_FLOAT),) * knots,
        angular_velocities_body=((WIDE_FLOAT, WIDE_FLOAT, WIDE_FLOAT),) * knots,
        inputs=((WIDE_FLOAT, WIDE_FLOAT, WIDE_FLOAT),) * (knots - 1),
        status="\x01" * m.NAME_MAX,
        deadline=WIDE_FLOAT,
    )


def test_the_largest_plan_fits_its_limit_and_one_more_knot_is_refused() -> None:
    widest = m.encode(_widest_plan(m.PLAN_KNOTS_MAX))
    assert len(widest) <= m.PAYLOAD_BYTES_MAX["Plan"]
    assert len(m.decode(widest, m.Plan).times) == m.PLAN_KNOTS_MAX
    with pytest.raises(WireError, match=r"\$\.times"):
        _widest_plan(m.PLAN_KNOTS_MAX + 1)
    knots = m.PLAN_KNOTS_MAX + 1  # compact floats: well within the byte limit, one knot too many
    doc = {
        "times": [1.0 + 0.01 * k for k in range(knots)],
        "modes": ["flight"] * knots,
        "positions": [[0.0, 0.0, 0.5]] * knots,
        "quats_wxyz": [[1.0, 0.0, 0.0, 0.0]] * knots,
        "velocities": [[0.0, 0.0, 0.0]] * knots,
        "angular_velocities_body": [[0.0, 0.0, 0.0]] * knots,
        "inputs": [[0.0, 0.0, 0.0]] * (knots - 1),
        "status": "solved",
        "deadline": 5.0,
    }
    payload = json.dumps(doc).encode()
    assert len(payload) <= m.PAYLOAD_BYTES_MAX["Plan"]
    with pytest.raises(WireError) as info:
        m.decode(payload, m.Plan)
    assert info.value.field is not None and info.value.field.startswith("$.")
    assert f"length <= {m.PLAN_HORIZON_MAX}" in str(info.value) or f"length <= {m.PLAN_KNOTS_MAX}" in str(info.value)


def test_the_measured_giant_plan_is_refused_by_its_size() -> None:
    """The 600 000-knot plan of issue 16 (38 MB) is refused on its length alone."""
    knot = b"[0.0,0.0,0.5],"
    giant = b'{"times":[' + b"0.001," * 600_000 + b'1.0],"positions":[' + knot * 600_000 + b"[0,0,0.5]]}"
    with pytest.raises(WireError) as info:
        m.decode(giant, m.Plan, key="archer/archer/plan")
    assert info.value.size == len(giant) and info.value.limit == m.PAYLOAD_BYTES_MAX["Plan"]


def _deep(depth: int, opening: bytes = b"[", closing: bytes = b"]") -> bytes:
    return opening * depth + closing * depth


def _nested_payloads(cls: type[m.WireStruct]) -> list[bytes]:
    """Payloads nested as deep as the type's size limit allows (100 000 levels at most)."""
    depth = min(100_000, (m.PAYLOAD_BYTES_MAX[cls.__name__] - 64) // 2)
    field = next(iter(cls.__struct_fields__))
    return [
        _deep(depth),
        b'{"schema": 1, "x": ' + _deep(depth - 16) + b"}",
        b'{"' + field.encode() + b'": ' + _deep(depth - 16) + b"}",
        b'{"' + field.encode() + b'": ' + _deep(depth // 5 - 16, b'{"a":', b"}") + b"}",
    ]


@pytest.mark.parametrize("cls", ALL_TYPES, ids=_ids)
def test_deeply_nested_payloads_are_wire_errors(cls: type[m.WireStruct]) -> None:
    """Measured (issue 17): a 100 000-deep array raised RecursionError inside decode and killed the recorder."""
    for payload in _nested_payloads(cls):
        with pytest.raises(WireError):
            m.decode(payload, cls, key="archer/archer/x")


HOSTILE = [
    b"",
    b"\xff\xfe\x00",
    b'{"t": NaN}',
    b'{"t": Infinity}',
    b'{"t": -Infinity}',
    b'{"t": 1e999}',
    b'{"seq": 1' + b"0" * 400 + b"}",
    b'{"t": 1' + b"0" * 400 + b".0}",
    b'{"schema": ' + b"9" * 400 + b"}",
    b'{"\xed\xa0\x80": 1}',
    b'{"schema": 1, "schema": 1}',
    b"null",
    b"[]",
    b'"' + b"\\u0000" * 100 + b'"',
    b'{"a": "\\ud800"}',
]


def _decode_or_wire_error(payload: bytes, cls: type[m.WireStruct]) -> m.WireStruct | WireError:
    """The decoded struct (then every float in it finite) or the WireError; any other exception fails."""
    try:
        decoded = m.decode(payload, cls, key="archer/archer/fuzz")
    except WireError as err:
        assert err.key == "archer/archer/fuzz"
        assert len(str(err)) <= 4 * m.WIRE_ERROR_DETAIL_MAX  # foreign text in errors is bounded
        return err
    assert isinstance(decoded, cls)
    for value in m.msgspec.structs.astuple(decoded):
        if isinstance(value, float):
            assert math.isfinite(value)
    return decoded


@pytest.mark.parametrize("cls", ALL_TYPES, ids=_ids)
def test_hostile_payloads_are_wire_errors(cls: type[m.WireStruct]) -> None:
    outcomes = [_decode_or_wire_error(payload, cls) for payload in HOSTILE]
    assert all(isinstance(o, WireError) for o in outcomes[:10])  # none of these is a valid message


def _mutations(valid: bytes) -> st.SearchStrategy[bytes]:
    """Bytes near a valid payload: cut, spliced with junk, numbers swapped for NaN/Inf/huge ones."""
    cut = st.integers(0, len(valid)).map(lambda i: valid[:i])
    junk = st.sampled_from([b"NaN", b"Infinity", b"-1e999", b"1" * 40, b"[" * 2000, b'"\xff"', b"{", b"null", b"\x00"])
    splice = st.tuples(st.integers(0, len(valid)), st.integers(0, 16), junk).map(
        lambda x: valid[: x[0]] + x[2] + valid[x[0] + x[1] :]
    )
    flip = st.tuples(st.integers(0, max(0, len(valid) - 1)), st.integers(0, 255)).map(
        lambda x: valid[: x[0]] + bytes([x[1]]) + valid[x[0] + 1 :]
    )
    return st.one_of(cut, splice, flip)


def _json_values() -> st.SearchStrategy[object]:
    leaves = st.one_of(
        st.none(), st.booleans(), st.integers(), st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=50)
    )
    return st.recursive(
        leaves, lambda children: st.lists(children) | st.dictionaries(st.text(), children), max_leaves=30
    )


def _field_documents(cls: type[m.WireStruct]) -> st.SearchStrategy[bytes]:
    """JSON objects with the type's own field names and arbitrary values (NaN/Inf written as Python does)."""
    fields = list(cls.__struct_fields__)
    return st.dictionaries(st.sampled_from(fields), _json_values(), max_size=len(fields)).map(
        lambda d: json.dumps(d, allow_nan=True).encode()
    )


@pytest.mark.parametrize("cls", ALL_TYPES, ids=_ids)
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_fuzzed_payloads_only_ever_raise_wire_errors(cls: type[m.WireStruct], data: st.DataObject) -> None:
    valid = SAMPLES.get(cls, b"{}")
    _decode_or_wire_error(data.draw(st.one_of(st.binary(max_size=512), _mutations(valid), _field_documents(cls))), cls)


OVERLONG = [
    (m.Setpoint, {"position": [0, 0], "source": "s" * (m.NAME_MAX + 1)}, "$.source"),
    (m.Plan, {"status": "s" * (m.NAME_MAX + 1)}, "$.status"),
    (m.MpcStats, {"solve_ms": 1.0, "status": "s" * (m.TEXT_MAX + 1)}, "$.status"),
    (
        m.MpcStats,
        {"solve_ms": 1.0, "status": "", "stages_ms": {str(k): 1.0 for k in range(m.ENTRIES_MAX + 1)}},
        "$.stages_ms",
    ),
    (m.CommandRequest, {"reason": "r" * (m.TEXT_MAX + 1)}, "$.reason"),
    (m.CommandRequest, {"operator": "o" * (m.NAME_MAX + 1)}, "$.operator"),
    (m.CommandRequest, {"params": {"p" * (m.NAME_MAX + 1): 1.0}}, "$.params"),
    (m.CommandReply, {"ok": True, "detail": {"d": "x" * (m.TEXT_MAX + 1)}}, "$.detail"),
    (m.RecorderStatus, {"recording": True, "counts": {str(k): 1 for k in range(m.RECORDER_KEYS_MAX + 1)}}, "$.counts"),
    (
        m.ReplayStatus,
        {"source": "a" * (m.PATH_MAX + 1), "robot_id": "r", "position": 0, "duration": 0, "playing": True},
        "$.source",
    ),
    (m.Fault, {"t": 0.0, "code": "c" * (m.NAME_MAX + 1)}, "$.code"),
    (m.DriveStatus, {"node": 1, "state": "s" * (m.NAME_MAX + 1), "statusword": 0}, "$.state"),
]


@pytest.mark.parametrize(("cls", "doc", "field"), OVERLONG, ids=[f"{c.__name__}{f}" for c, _, f in OVERLONG])
def test_strings_maps_and_arrays_beyond_their_bounds_are_refused(
    cls: type[m.WireStruct], doc: dict[str, object], field: str
) -> None:
    payload = json.dumps(doc).encode()
    assert len(payload) <= m.PAYLOAD_BYTES_MAX[cls.__name__]  # refused for its content, not its size
    with pytest.raises(WireError) as info:
        m.decode(payload, cls)
    assert info.value.field is not None and info.value.field.startswith(field)
    assert "length <=" in str(info.value)


def test_lowlevel_status_bounds_its_faults_and_drives_on_decode_and_construction() -> None:
    fault = {"t": 0.0, "code": "drive", "message": "m"}
    doc = {
        "state": "FAULT",
        "backend": "canopen",
        "loop_period_ms_p50": 1.0,
        "loop_period_ms_p99": 1.0,
        "loop_period_ms_max": 1.0,
        "wheel_torques": [0, 0, 0],
        "foot_force": 0.0,
        "faults": [fault] * (m.FAULTS_MAX + 1),
    }
    with pytest.raises(WireError, match=r"\$\.faults"):
        m.decode(json.dumps(doc).encode(), m.LowlevelStatus)
    doc["faults"] = [fault] * m.FAULTS_MAX
    status = m.decode(json.dumps(doc).encode(), m.LowlevelStatus)
    with pytest.raises(WireError, match=r"\$\.faults"):
        m.msgspec.structs.replace(status, faults=status.faults + status.faults[:1])
    with pytest.raises(WireError, match=r"\$\.reason"):
        m.msgspec.structs.replace(status, reason="r" * (m.TEXT_MAX + 1))


@pytest.mark.parametrize("cls", ALL_TYPES, ids=_ids)
def test_json_schemas_carry_the_bounds(cls: type[m.WireStruct]) -> None:
    """Every string, array and map of a wire type has a maximum length in its JSON Schema."""
    schema = m.json_schema(cls)

    def unbounded(node: object, path: str) -> list[str]:
        if isinstance(node, dict):
            kind = node.get("type")
            missing = []
            if kind == "string" and "maxLength" not in node and "enum" not in node:
                missing.append(path)
            if kind == "array" and "maxItems" not in node:
                missing.append(path)
            if kind == "object" and isinstance(node.get("additionalProperties"), dict) and "maxProperties" not in node:
                missing.append(path)
            return missing + [p for k, v in node.items() for p in unbounded(v, f"{path}.{k}")]
        if isinstance(node, list):
            return [p for i, v in enumerate(node) for p in unbounded(v, f"{path}[{i}]")]
        return []

    assert unbounded(schema, "$") == []
