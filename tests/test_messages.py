"""The wire contract: messages round-trip, invalid payloads become WireErrors naming the field, schemas are valid."""

from __future__ import annotations

import json
import math
import re

import jsonschema
import msgspec
import numpy as np
import pytest

from core import messages as m
from core import topics
from core.errors import ConfigError, WireError


def _state(cls: type[m.State] | type[m.Truth] = m.State) -> m.State | m.Truth:
    return cls(
        seq=7,
        t=12.5,
        position=(0.1, -0.2, 0.55),
        quat_wxyz=(math.cos(0.1), 0.0, math.sin(0.1), 0.0),
        velocity=(0.3, 0.0, -1.2),
        angular_velocity_body=(0.0, 0.5, -0.1),
        contact=True,
        wheel_angles=(1.0, -2.0, 30.0),
        wheel_speeds=(100.0, -50.5, 0.0),
        foot_deflection=0.04,
        foot_velocity=-0.7,
    )


def _plan(n: int = 3) -> m.Plan:
    times = tuple(1.0 + 0.05 * k for k in range(n + 1))
    flight: tuple[m.Mode, ...] = ("flight",)
    modes = flight * n + ("ground",)
    return m.Plan(
        seq=3,
        t=1.0,
        state_seq=41,
        times=times,
        modes=modes,
        positions=tuple((0.0, 0.0, 0.5 - 0.01 * k) for k in range(n + 1)),
        quats_wxyz=((1.0, 0.0, 0.0, 0.0),) * (n + 1),
        velocities=((0.0, 0.0, -0.2),) * (n + 1),
        angular_velocities_body=((0.0, 0.0, 0.0),) * (n + 1),
        inputs=((0.1, -0.2, 0.3),) * n,
        status="solved",
        deadline=1.2,
    )


def _samples() -> list[m.Message]:
    return [
        _state(m.State),
        _state(m.Truth),
        _plan(),
        m.Setpoint(position=(0.5, 0.0)),
        m.Setpoint(
            seq=2,
            position=(1.0, -1.0),
            trajectory=m.Trajectory(kind="flip", axis="roll", at=2.0, center=(0.5, 0.5), height=0.2, t0=4.0),
            source="dashboard",
        ),
        m.MpcStats(
            solve_ms=4.2,
            stages_ms={"linearize": 1.5, "qp": 2.0},
            status="solved",
            qp_status="solved",
            iterations=120,
            sqp_iterations=2,
            primal_residual=1e-5,
            dual_residual=2e-5,
            qp_failures=1,
            state_seq=41,
            state_age_ms=0.8,
        ),
        m.LowlevelStatus(
            state="RUNNING",
            reason="plan received",
            backend="canopen",
            loop_period_ms_p50=1.0,
            loop_period_ms_p99=1.3,
            loop_period_ms_max=31.0,
            overruns=4,
            plan_age_ms=3.5,
            wheel_torques=(0.1, 0.2, -0.3),
            foot_force=12.0,
            faults=(m.Fault(t=3.0, code="drive_emcy", message="node 2 over-current"),),
            decode_errors=2,
            drives=(m.DriveStatus(node=2, state="OPERATION ENABLED", statusword=0x0627, last_emcy=0x8311),),
            recording=True,
        ),
        m.Mocap(position=(0.1, 0.2, 0.6), latency=0.004),
        m.Mocap(position=(0.1, 0.2, 0.6), latency=0.004, flags=m.MOCAP_FLAG_ORIENTATION_UNCHECKED),
        m.MocapStatus(
            state="streaming",
            system="optitrack",
            rigid_body="archer",
            frames=120,
            published=118,
            dropped={"jump": 2},
            flagged={"orientation_unchecked": 118},
            rate_hz=120.0,
            latency_ms_p50=4.1,
            latency_ms_p99=6.0,
            tilt_error_deg=1.5,
            position=(0.0, 0.0, 0.5),
            tilt_deg=2.0,
        ),
        m.CommandRequest(
            operator="ana",
            params={"kp": 3.0},
            fault=m.FaultSpec(kind="emcy", node=2, code=0x8311, probability=0.5, duration=0.1),
        ),
        m.CommandReply(ok=False, error="not armed", state="IDLE", detail={"a": 1, "b": 1.5, "c": True, "d": "x"}),
        m.RecorderStatus(recording=True, path="sessions/a.mcap", received=10, written=12, counts={"state": 10}),
        m.ReplayStatus(source="a.mcap", robot_id="archer", position=1.5, duration=10.0, playing=True, speed=2.0),
        m.CanFrames.pack(m.CAN_RECORD.pack(0.25, 0x181, m.CAN_FLAG_RX, 6, bytes(6)), seq=1, t=0.3, total=1),
        m.Preflight(
            passed=False,
            checks=(
                m.PreflightCheck(name="bus", passed=True, value="4 nodes", expected="nodes [1, 2, 3, 4]"),
                m.PreflightCheck(name="supply", passed=False, value="30.0 V", expected="40..56 V", hint="charge"),
            ),
            profile="hil",
            duration=12.5,
        ),
        m.OperatorNote(t=12.5, wall_time_utc="2026-12-24T03:30:00.000+00:00", operator="ana", kind="note", text="ok"),
    ]


@pytest.mark.parametrize("msg", _samples(), ids=lambda msg: type(msg).__name__)
def test_every_message_round_trips(msg: m.Message) -> None:
    assert m.decode(m.encode(msg), type(msg)) == msg
    assert m.decode(m.encode(msg).decode(), type(msg)) == msg


def test_every_message_type_has_a_sample() -> None:
    assert {type(s).__name__ for s in _samples()} == set(m.MESSAGE_TYPES)


def test_minimal_setpoint_from_outside_tools() -> None:
    sp = m.decode(b'{"position": [0.5, 0.0]}', m.Setpoint)
    assert sp.position == (0.5, 0.0)
    assert (sp.schema, sp.seq, sp.t, sp.trajectory, sp.source) == (m.SCHEMA_VERSION, 0, 0.0, None, "")


def test_minimal_command_request_and_scenario_trajectory_table() -> None:
    assert m.decode(b"{}", m.CommandRequest) == m.CommandRequest()
    sp = m.decode(b'{"position": [0, 0], "trajectory": {"kind": "square", "size": 1.0, "period": 20.0}}', m.Setpoint)
    assert sp.trajectory == m.Trajectory(kind="square")
    assert msgspec.convert({"kind": "flip", "axis": "pitch", "at": 3.0}, m.Trajectory).at == 3.0


def _wire_error(data: bytes | str, cls: type[msgspec.Struct], key: str | None = None) -> WireError:
    with pytest.raises(WireError) as info:
        m.decode(data, cls, key=key)
    return info.value


def _state_json(**changes: object) -> bytes:
    table = json.loads(m.encode(_state()))
    table.update(changes)
    return json.dumps(table).encode()


@pytest.mark.parametrize(
    ("payload", "field"),
    [
        (b'{"position": [0.5, "a"]}', "$.position[1]"),
        (b'{"position": 0.5}', "$.position"),
        (b'{"position": [0.5]}', "$.position"),
        (b'{"position": [0.5, 0.0], "colour": "red"}', "$.colour"),
        (b"{}", "$.position"),
        (b'{"position": [0.5, 1e999]}', "$.position[1]"),
        (b'{"position": [-1e999, 0.0]}', "$.position[0]"),
        (b'{"position": [1000.5, 0.0]}', "$.position[0]"),
        (b'{"position": [0, 0], "seq": -1}', "$.seq"),
        (b'{"position": [0, 0], "t": 1e999}', "$.t"),
        (b'{"position": [0, 0], "trajectory": {"kind": "circle"}}', "$.trajectory.kind"),
        (b'{"position": [0, 0], "trajectory": {"kind": "square", "size": 0}}', "$.trajectory.size"),
        (b'{"position": [0, 0], "trajectory": {"kind": "flip", "axis": "yaw"}}', "$.trajectory.axis"),
        (b'{"position": [0, 0], "trajectory": {"kind": "square", "centre": [0, 0]}}', "$.trajectory.centre"),
        (b"[0.5, 0.0]", "$"),
    ],
)
def test_invalid_setpoints_name_the_field(payload: bytes, field: str) -> None:
    err = _wire_error(payload, m.Setpoint, key="archer/archer/setpoint")
    assert err.field == field
    assert field in str(err)
    assert err.key == "archer/archer/setpoint"


@pytest.mark.parametrize("payload", [b'{"position": [0.5, 0.0]', b"not json", b'{"position": [NaN, 0.0]}', b""])
def test_malformed_json_is_a_wire_error(payload: bytes) -> None:
    err = _wire_error(payload, m.Setpoint)
    assert "malformed JSON" in str(err) or "truncated" in str(err)


def test_python_nan_encoded_by_hand_is_rejected() -> None:
    payload = json.dumps({"position": [float("nan"), 0.0]})
    assert "NaN" in payload
    _wire_error(payload, m.Setpoint)
    encoded = _state_json(foot_velocity=float("inf"))
    assert b"Infinity" in encoded
    _wire_error(encoded, m.State)


def test_state_field_checks() -> None:
    assert _wire_error(_state_json(quat_wxyz=[1.0, 0.1, 0.0, 0.0]), m.State).field == "$.quat_wxyz"
    assert _wire_error(_state_json(quat_wxyz=[1.0, 0.0, 0.0]), m.State).field == "$.quat_wxyz"
    assert _wire_error(_state_json(foot_deflection=0.2), m.State).field == "$.foot_deflection"
    assert _wire_error(_state_json(contact=1), m.State).field == "$.contact"
    huge = _state_json(velocity=[0.0, 12345.0, 0.0]).replace(b"12345.0", b"1e999")
    assert _wire_error(huge, m.State).field == "$.velocity[1]"
    table = json.loads(m.encode(_state()))
    del table["wheel_speeds"]
    assert _wire_error(json.dumps(table), m.State).field == "$.wheel_speeds"
    # A quaternion within the tolerance is accepted as is (consumers normalize).
    assert m.decode(_state_json(quat_wxyz=[1.0005, 0.0, 0.0, 0.0]), m.State).quat_wxyz[0] == 1.0005


def test_construction_validates_too() -> None:
    with pytest.raises(WireError) as info:
        m.Setpoint(position=(float("nan"), 0.0))
    assert info.value.field == "$.position[0]"
    with pytest.raises(WireError) as info:
        m.Mocap(position=(0.0, 0.0, 2000.0))
    assert info.value.field == "$.position[2]"
    with pytest.raises(WireError) as info:
        m.Trajectory(kind="square", period=0.0)
    assert info.value.field == "$.period"
    with pytest.raises(WireError) as info:
        m.CommandRequest(params={"kp": math.inf})
    assert info.value.field == "$.params['kp']"


def _plan_json(**changes: object) -> bytes:
    table = json.loads(m.encode(_plan()))
    table.update(changes)
    return json.dumps(table).encode()


def test_plan_consistency() -> None:
    plan = _plan(3)
    assert plan.horizon == 3
    assert _wire_error(_plan_json(inputs=[[0.0, 0.0, 0.0]] * 4), m.Plan).field == "$.inputs"
    assert _wire_error(_plan_json(positions=[[0.0, 0.0, 0.5]] * 3), m.Plan).field == "$.positions"
    assert _wire_error(_plan_json(modes=["flight"] * 5), m.Plan).field == "$.modes"
    assert _wire_error(_plan_json(modes=["flight", "air", "ground", "ground"]), m.Plan).field == "$.modes[1]"
    assert _wire_error(_plan_json(times=[1.0, 1.1, 1.1, 1.2]), m.Plan).field == "$.times[2]"
    assert _wire_error(_plan_json(times=[1.0]), m.Plan).field == "$.times"
    bad_quats = [[1.0, 0.0, 0.0, 0.0]] * 4
    bad_quats[2] = [0.5, 0.0, 0.0, 0.0]
    err = _wire_error(_plan_json(quats_wxyz=bad_quats), m.Plan)
    assert err.field == "$.quats_wxyz[2]"
    assert "unit quaternion" in str(err)
    assert _wire_error(_plan_json(velocities=[[0.0, 0.0]] * 4), m.Plan).field == "$.velocities[0]"


def test_nested_struct_errors_carry_the_full_path() -> None:
    status = json.loads(m.encode(_samples()[6]))
    status["drives"][0]["node"] = 0
    assert _wire_error(json.dumps(status), m.LowlevelStatus).field == "$.drives[0].node"
    status = json.loads(m.encode(_samples()[6]))
    status["state"] = "RUNNIN"
    assert _wire_error(json.dumps(status), m.LowlevelStatus).field == "$.state"
    request = {"fault": {"kind": "emcy", "probability": 1.5}}
    assert _wire_error(json.dumps(request), m.CommandRequest).field == "$.fault.probability"


def test_schema_version_mismatch_is_reported_first() -> None:
    err = _wire_error(b'{"schema": 2, "position": [0, 0]}', m.Setpoint)
    assert err.field == "$.schema"
    assert "version 2" in str(err)
    # Even when the other fields of a future version would not validate.
    err = _wire_error(b'{"schema": 2, "target": {"x": 1}}', m.Setpoint)
    assert err.field == "$.schema"
    with pytest.raises(WireError) as info:
        m.Setpoint(schema=0, position=(0.0, 0.0))
    assert info.value.field == "$.schema"


def test_encode_rejects_numpy_with_a_hint_and_helpers_convert() -> None:
    arr = np.array([0.1, 0.2, 0.3])
    with pytest.raises(WireError, match="as_vec3"):
        m.encode(m.Mocap(position=tuple(arr)))
    mocap = m.Mocap(position=m.as_vec3(arr))
    assert m.decode(m.encode(mocap), m.Mocap) == mocap
    rows = m.as_rows(np.eye(3))
    assert rows == ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    assert all(type(x) is float for row in rows for x in row)
    assert m.as_quat_wxyz(np.array([1, 0, 0, 0])) == (1.0, 0.0, 0.0, 0.0)
    assert m.as_vec2([1, 2]) == (1.0, 2.0)


def test_decode_rejects_non_wire_types() -> None:
    with pytest.raises(TypeError):
        m.decode(b"{}", dict)  # type: ignore[type-var]


@pytest.mark.parametrize("msg", _samples(), ids=lambda msg: type(msg).__name__)
def test_json_schemas_are_valid_and_accept_encoded_messages(msg: m.Message) -> None:
    schema = m.json_schema(type(msg))
    jsonschema.Draft202012Validator.check_schema(schema)
    validator = jsonschema.Draft202012Validator(schema)
    validator.validate(json.loads(m.encode(msg)))
    assert schema["title"] == type(msg).__name__
    assert schema["type"] == "object"


def test_json_schema_rejects_what_decode_rejects() -> None:
    validator = jsonschema.Draft202012Validator(m.json_schema(m.Setpoint))
    validator.validate({"position": [0.5, 0.0]})
    for bad in ({"position": [2000.0, 0.0]}, {"position": [0.0]}, {"position": [0, 0], "x": 1}, {}):
        assert not validator.is_valid(bad)


def test_every_nested_type_has_a_valid_schema() -> None:
    for cls in m.NESTED_TYPES.values():
        jsonschema.Draft202012Validator.check_schema(m.json_schema(cls))


# --------------------------------------------------------------------------- topics

_KEY = re.compile(r"^archer/[a-z0-9_-]+(/[a-z0-9_]+)+$")


def test_topics_table_is_consistent() -> None:
    message_types = set(m.MESSAGE_TYPES.values())
    suffixes = [t.suffix for t in topics.TOPICS.values()]
    assert len(set(suffixes)) == len(suffixes)
    for name, topic in topics.TOPICS.items():
        assert topic.name == name
        assert topic.message_type in message_types
        assert topic.congestion in ("drop", "block")
        assert topic.rate_hz is None or topic.rate_hz > 0
        key = topics.key("lab-2", name)
        assert _KEY.match(key)
        assert key == topic.key("lab-2") == f"archer/lab-2/{topic.suffix}"
        assert topics.topic_for_key(key) == ("lab-2", topic)
    assert topics.key(topics.DEFAULT_ROBOT_ID, "mpc_stats") == "archer/archer/mpc/stats"
    assert topics.TOPICS["state"].congestion == "drop"
    assert topics.TOPICS["plan"].congestion == "block"
    assert topics.TOPICS["state"].message_type is m.State


def test_command_and_alive_keys() -> None:
    for verb in topics.COMMAND_VERBS:
        assert topics.cmd_key("archer", verb) == f"archer/archer/cmd/{verb}"
        assert topics.topic_for_key(topics.cmd_key("archer", verb)) is None
    assert topics.COMMAND_REQUEST_TYPE is m.CommandRequest
    assert topics.COMMAND_REPLY_TYPE is m.CommandReply
    assert topics.alive_key("archer", "lowlevel") == "archer/archer/alive/lowlevel"
    assert topics.robot_keyexpr("r1") == "archer/r1/**"
    assert topics.cmd_keyexpr("r1") == "archer/r1/cmd/*"
    assert topics.alive_keyexpr("r1") == "archer/r1/alive/*"
    with pytest.raises(ValueError, match="verb"):
        topics.cmd_key("archer", "launch")
    with pytest.raises(ValueError, match="topic"):
        topics.key("archer", "pose")
    with pytest.raises(ConfigError, match="process"):
        topics.alive_key("archer", "Low Level")


@pytest.mark.parametrize("bad", ["", "Archer", "robot/1", "a b", "*", "r" * 65])
def test_bad_robot_ids_are_rejected(bad: str) -> None:
    with pytest.raises(ConfigError, match="robot_id"):
        topics.key(bad, "state")
    with pytest.raises(ConfigError, match="robot_id"):
        topics.validate_robot_id(bad)


def test_documented_defaults() -> None:
    assert topics.DEFAULT_ROBOT_ID == "archer"
    assert topics.DEFAULT_ZENOH_ENDPOINT == "tcp/127.0.0.1:7447"
    assert topics.DEFAULT_DASHBOARD_URL == "http://127.0.0.1:8080"
    assert (topics.DEFAULT_SOCKETCAND_HOST, topics.DEFAULT_SOCKETCAND_PORT) == ("127.0.0.1", 29536)
    assert topics.topic_for_key("archer/archer/unknown") is None
    assert topics.topic_for_key("other/archer/state") is None
