"""Bad payloads on every key the service and the lowlevel listen to are rejected, counted and reported.

One stack, in-process, on a private loopback endpoint: a :class:`ServiceNode` and a
:class:`LowlevelNode` (twin backend, real time, armed at start) share the listening
session; the test injects from a second session connected to it, as any peer would.
For each key and each kind of bad message (garbage bytes, wrong schema, a hand-written
``NaN``, ``1e999``, out-of-range and out-of-workspace values) it checks the rejection is
counted and reported where the wire contract says:

- service ``state``: ``ServiceNode.counts["decode_errors"]``;
- service ``setpoint``: ``counts["setpoints_refused"]`` and ``MpcStats.setpoint_status``
  ``"refused: …"`` naming the problem (the lowlevel never subscribes ``setpoint``);
- service ``cmd/set_params``: a ``CommandReply`` with ``ok`` false and the error;
- lowlevel ``plan``: ``LowlevelStatus.decode_errors``;
- lowlevel ``cmd/arm|disarm|estop|reset``: a ``CommandReply`` error and ``decode_errors``.

Then both nodes must still be publishing. (``cmd/inject_fault`` is answered by the HIL
bus, not by these nodes.)
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest
import zenoh
from support import free_port

from core import messages, topics
from core.params import Robot
from deploy.zenoh_session import open_session
from lowlevel.backends import open_backend
from lowlevel.config import load_lowlevel_config
from lowlevel.loop import LOOP_VERBS, LowlevelLoop
from lowlevel.node import LowlevelNode
from lowlevel.supervisor import SupervisorConfig
from service.config import load_mpc_config
from service.node import ServiceNode
from service.settings import load_service_settings

ROBOT_ID = "wire"
WAIT_S = 10.0


def _wait(condition: Callable[[], bool], what: str, timeout: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.01)


@dataclass
class Stack:
    client: zenoh.Session
    service: ServiceNode
    lowlevel: LowlevelNode
    threads: list[threading.Thread]
    statuses: list[messages.LowlevelStatus] = field(default_factory=list)
    stats: list[messages.MpcStats] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=lambda: {"state": 0, "plan": 0})

    def key(self, name: str) -> str:
        return topics.key(ROBOT_ID, name)

    def ask(self, verb: str, payload: bytes) -> messages.CommandReply:
        replies = list(self.client.get(topics.cmd_key(ROBOT_ID, verb), payload=payload, timeout=5.0))
        assert replies and replies[0].ok is not None, f"no reply to cmd/{verb}"
        return messages.decode(replies[0].ok.payload.to_bytes(), messages.CommandReply)

    def lowlevel_errors(self) -> int:
        return self.statuses[-1].decode_errors if self.statuses else -1


@pytest.fixture(scope="module")
def stack(robot: Robot) -> Iterator[Stack]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(endpoint=endpoint) as nodes_session, open_session(endpoint=endpoint) as client:
        config = load_lowlevel_config()
        loop = LowlevelLoop(
            robot,
            config,
            open_backend("twin", robot, realtime=True),
            supervisor_config=SupervisorConfig.from_lowlevel(config, auto_resume=True),
            autostart=True,
        )
        lowlevel = LowlevelNode(loop, nodes_session, robot_id=ROBOT_ID)
        service = ServiceNode(robot, load_mpc_config(), load_service_settings(), nodes_session, robot_id=ROBOT_ID)
        s = Stack(client=client, service=service, lowlevel=lowlevel, threads=[])

        def on_status(sample: zenoh.Sample) -> None:
            s.statuses.append(messages.decode(sample.payload.to_bytes(), messages.LowlevelStatus))

        def on_stats(sample: zenoh.Sample) -> None:
            s.stats.append(messages.decode(sample.payload.to_bytes(), messages.MpcStats))

        def counter(name: str) -> Callable[[zenoh.Sample], None]:
            def on_sample(sample: zenoh.Sample) -> None:
                s.counts[name] += 1

            return on_sample

        subs = [
            client.declare_subscriber(s.key("lowlevel_status"), on_status),
            client.declare_subscriber(s.key("mpc_stats"), on_stats),
            client.declare_subscriber(s.key("state"), counter("state")),
            client.declare_subscriber(s.key("plan"), counter("plan")),
        ]
        s.threads = [
            threading.Thread(target=lowlevel.run, name="lowlevel", daemon=True),
            threading.Thread(target=service.run, name="service", daemon=True),
        ]
        for thread in s.threads:
            thread.start()
        try:
            _wait(lambda: s.counts["plan"] >= 5 and len(s.statuses) >= 2, "plans and statuses", timeout=60.0)
            yield s
        finally:
            service.stop()
            lowlevel.stop()
            for thread in s.threads:
                thread.join(timeout=10.0)
            for sub in subs:
                sub.undeclare()
            service.close()
            lowlevel.close()


def _state_table(**changes: Any) -> dict[str, Any]:
    table: dict[str, Any] = {
        "seq": 1,
        "t": 0.1,
        "position": [0.0, 0.0, 0.5],
        "quat_wxyz": [1.0, 0.0, 0.0, 0.0],
        "velocity": [0.0, 0.0, 0.0],
        "angular_velocity_body": [0.0, 0.0, 0.0],
        "contact": False,
        "wheel_angles": [0.0, 0.0, 0.0],
        "wheel_speeds": [0.0, 0.0, 0.0],
        "foot_deflection": 0.0,
        "foot_velocity": 0.0,
    }
    table.update(changes)
    return table


def _plan_table(**changes: Any) -> dict[str, Any]:
    n = 4
    table: dict[str, Any] = {
        "seq": 1,
        "t": 0.1,
        "times": [0.1 + 0.01 * k for k in range(n + 1)],
        "modes": ["flight"] * (n + 1),
        "positions": [[0.0, 0.0, 0.5]] * (n + 1),
        "quats_wxyz": [[1.0, 0.0, 0.0, 0.0]] * (n + 1),
        "velocities": [[0.0, 0.0, 0.0]] * (n + 1),
        "angular_velocities_body": [[0.0, 0.0, 0.0]] * (n + 1),
        "inputs": [[0.0, 0.0, 0.0]] * n,
        "status": "solved",
        "deadline": 0.13,
    }
    table.update(changes)
    return table


def _json(table: dict[str, Any]) -> bytes:
    return json.dumps(table).encode()


def _nan_json(table: dict[str, Any], field_name: str, literal: str) -> bytes:
    """``table`` as JSON with the first number of ``field_name`` replaced by a hand-written literal."""
    text, n = re.subn(rf'("{field_name}": \[?)-?[0-9][0-9.eE+-]*', rf"\g<1>{literal}", json.dumps(table), count=1)
    assert n == 1, field_name
    return text.encode()


GARBAGE = {
    "binary": b"\x00\xff\xfe garbage \x80",
    "truncated": b'{"position": [0.0,',
    "array": b"[1, 2, 3]",
    "empty_object_text": b"not json at all",
}

STATE_CASES = {
    **GARBAGE,
    "wrong_schema_fields": _json({"pos": [0, 0, 0], "hello": "world"}),
    "wrong_schema_version": _json(_state_table(schema=2)),
    "nan_literal": _nan_json(_state_table(), "position", "NaN"),
    "overflow_1e999": _nan_json(_state_table(), "velocity", "1e999"),
    "infinity_literal": _nan_json(_state_table(), "foot_deflection", "Infinity"),
    "position_out_of_range": _json(_state_table(position=[2000.0, 0.0, 0.5])),
    "foot_out_of_range": _json(_state_table(foot_deflection=0.5)),
    "quat_not_unit": _json(_state_table(quat_wxyz=[2.0, 0.0, 0.0, 0.0])),
    "negative_seq": _json(_state_table(seq=-3)),
    "wrong_type": _json(_state_table(contact="yes")),
}


@pytest.mark.parametrize("case", sorted(STATE_CASES))
def test_bad_state_is_counted_by_the_service(stack: Stack, case: str) -> None:
    before = stack.service.counts["decode_errors"]
    stack.client.put(stack.key("state"), STATE_CASES[case])
    _wait(lambda: stack.service.counts["decode_errors"] == before + 1, f"the service to count bad state {case}")


#: (payload, a word the refusal must contain)
SETPOINT_CASES: dict[str, tuple[bytes, str]] = {
    **{name: (payload, "invalid setpoint") for name, payload in GARBAGE.items()},
    "wrong_schema_fields": (_json({"target": [1.0, 2.0]}), "target"),
    "wrong_schema_version": (_json({"schema": 7, "position": [0.0, 0.0]}), "schema"),
    "nan_literal": (b'{"position": [NaN, 0.0]}', "invalid setpoint"),
    "overflow_1e999": (b'{"position": [1e999, 0.0]}', "out of range"),
    "position_out_of_range": (_json({"position": [5000.0, 0.0]}), "position"),
    "outside_workspace_x": (_json({"position": [50.0, 0.0]}), "outside the workspace"),
    "outside_workspace_y": (_json({"position": [0.0, -6.0]}), "outside the workspace"),
    "trajectory_outside_workspace": (
        _json({"position": [0.0, 0.0], "trajectory": {"kind": "square", "size": 9.0}}),
        "outside the workspace",
    ),
    "trajectory_size_out_of_range": (
        _json({"position": [0.0, 0.0], "trajectory": {"kind": "square", "size": 0.0}}),
        "size",
    ),
    "trajectory_unknown_kind": (_json({"position": [0.0, 0.0], "trajectory": {"kind": "moonwalk"}}), "kind"),
    "trajectory_period_subnormal": (
        b'{"position": [0.0, 0.0], "trajectory": {"kind": "lissajous", "size": 0.5, "period": 1e-320}}',
        "period = 1e-320 s: must be >= 1.64 s",
    ),
    "flip_at_absurd": (
        _json({"position": [0.0, 0.0], "trajectory": {"kind": "flip", "at": 1e300}}),
        "at = 1e+300 s: must be within [0, 3600] s",
    ),
}


@pytest.mark.parametrize("case", sorted(SETPOINT_CASES))
def test_bad_setpoint_is_refused_and_reported_in_mpc_stats(stack: Stack, case: str) -> None:
    payload, word = SETPOINT_CASES[case]
    # A good setpoint first (after the rate limit's interval), so the refusal is a change.
    time.sleep(0.1)
    stack.client.put(stack.key("setpoint"), _json({"position": [0.1, 0.0], "source": "test"}))
    _wait(
        lambda: bool(stack.stats) and stack.stats[-1].setpoint_status.startswith("accepted"),
        "the good setpoint to be accepted",
    )
    time.sleep(0.1)  # past the rate limit, so the refusal is for the payload itself
    refused = stack.service.counts["setpoints_refused"]
    stack.client.put(stack.key("setpoint"), payload)
    _wait(lambda: stack.service.counts["setpoints_refused"] == refused + 1, f"the refusal of {case}")
    # The lowlevel never sees setpoints (the service owns them and the flip): its status counts only what it
    # could not decode of its own inputs (waited for, so the next test's count starts from a settled status).
    node = stack.lowlevel
    _wait(lambda: stack.lowlevel_errors() == node.loop.plan_errors + node.command_errors, "the lowlevel status")
    _wait(
        lambda: stack.stats[-1].setpoint_status.startswith("refused:"),
        f"mpc/stats to report the refusal of {case}",
    )
    status = stack.stats[-1].setpoint_status
    assert word.lower() in status.lower(), status


SET_PARAMS_CASES: dict[str, tuple[bytes, str]] = {
    "binary": (GARBAGE["binary"], "bad request"),
    "wrong_schema": (_json({"parameters": {"weights.position": 1.0}}), "bad request"),
    "nan_literal": (b'{"params": {"weights.position": NaN}}', "bad request"),
    "overflow_1e999": (b'{"params": {"weights.position": 1e999}}', "bad request"),
    "out_of_bounds": (_json({"params": {"weights.position": 1e6}}), "outside its bounds"),
    "not_tunable": (_json({"params": {"horizon": 5.0}}), "not live-tunable"),
}


@pytest.mark.parametrize("case", sorted(SET_PARAMS_CASES))
def test_bad_set_params_is_refused(stack: Stack, case: str) -> None:
    payload, word = SET_PARAMS_CASES[case]
    before = stack.service.mpc.config.weights
    reply = stack.ask("set_params", payload)
    assert not reply.ok
    assert word in reply.error
    assert stack.service.mpc.config.weights == before


PLAN_CASES = {
    **GARBAGE,
    "wrong_schema_fields": _json({"trajectory": [], "hello": 1}),
    "wrong_schema_version": _json(_plan_table(schema=3)),
    "nan_literal": _nan_json(_plan_table(), "t", "NaN"),
    "overflow_1e999": _nan_json(_plan_table(), "deadline", "1e999"),
    "position_out_of_range": _json(_plan_table(positions=[[0.0, 0.0, 5000.0]] * 5)),
    "quat_not_unit": _json(_plan_table(quats_wxyz=[[0.5, 0.0, 0.0, 0.0]] * 5)),
    "times_not_increasing": _json(_plan_table(times=[0.1, 0.1, 0.12, 0.13, 0.14])),
    "inconsistent_lengths": _json(_plan_table(inputs=[[0.0, 0.0, 0.0]] * 2)),
    "unknown_mode": _json(_plan_table(modes=["flight", "swimming", "flight", "flight", "flight"])),
    "one_knot": _json(_plan_table(times=[0.1], modes=["flight"], inputs=[])),
}


@pytest.mark.parametrize("case", sorted(PLAN_CASES))
def test_bad_plan_is_counted_in_lowlevel_status(stack: Stack, case: str) -> None:
    _wait(lambda: stack.lowlevel_errors() >= 0, "a lowlevel status")
    before = stack.lowlevel_errors()
    stack.client.put(stack.key("plan"), PLAN_CASES[case])
    _wait(lambda: stack.lowlevel_errors() == before + 1, f"LowlevelStatus.decode_errors to count {case}")


COMMAND_CASES = {
    "binary": GARBAGE["binary"],
    "truncated": GARBAGE["truncated"],
    "wrong_schema_fields": _json({"operator": "x", "launch": True}),
    "wrong_type": _json({"operator": 42}),
    "nan_literal": b'{"params": {"x": NaN}}',
    "overflow_1e999": b'{"params": {"x": 1e999}}',
    "fault_out_of_range": _json({"fault": {"kind": "drive", "node": 500}}),
}


@pytest.mark.parametrize("verb", LOOP_VERBS)
@pytest.mark.parametrize("case", sorted(COMMAND_CASES))
def test_bad_command_is_refused_and_counted(stack: Stack, verb: str, case: str) -> None:
    _wait(lambda: stack.lowlevel_errors() >= 0, "a lowlevel status")
    before = stack.lowlevel_errors()
    reply = stack.ask(verb, COMMAND_CASES[case])
    assert not reply.ok
    assert reply.error.startswith("bad request"), reply.error
    _wait(lambda: stack.lowlevel_errors() >= before + 1, f"decode_errors to count cmd/{verb} {case}")
    # The refused command did nothing: no e-stop was recorded, whatever the verb.
    assert not any(f.code == "estop" for f in stack.lowlevel.loop.supervisor.faults)


def test_nodes_keep_publishing_after_all_of_it(stack: Stack) -> None:
    assert all(thread.is_alive() for thread in stack.threads)
    counts = dict(stack.counts)
    statuses, stats = len(stack.statuses), len(stack.stats)
    _wait(
        lambda: (
            stack.counts["state"] > counts["state"] + 20
            and stack.counts["plan"] > counts["plan"] + 5
            and len(stack.statuses) > statuses + 2
            and len(stack.stats) > stats + 5
        ),
        "state, plan, lowlevel/status and mpc/stats to keep flowing",
    )
    assert stack.service.counts["decode_errors"] >= len(STATE_CASES) + len(SET_PARAMS_CASES) - 2
    assert stack.lowlevel_errors() >= len(PLAN_CASES) + len(COMMAND_CASES) * len(LOOP_VERBS)
