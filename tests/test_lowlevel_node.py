"""The lowlevel process logic over the twin backend and over real Zenoh on loopback."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from support import free_port

from core import messages, topics
from core.params import Robot
from deploy.zenoh_session import open_session
from lowlevel.backends import open_backend
from lowlevel.config import load_lowlevel_config
from lowlevel.errors import LowlevelError
from lowlevel.loop import LowlevelLoop
from lowlevel.node import LowlevelNode

ROBOT_ID = "llnode"


def _loop(robot: Robot, *, autostart: bool = False) -> LowlevelLoop:
    backend = open_backend("twin", robot, realtime=False)
    return LowlevelLoop(robot, load_lowlevel_config(), backend, autostart=autostart)


def _plan_at(loop: LowlevelLoop, t: float, *, flagged: bool = False) -> messages.Plan:
    """A hover plan: hold upright, no feed-forward, for 0.2 s from ``t``."""
    n = 20
    times = tuple(t + 0.01 * k for k in range(n + 1))
    zeros3 = tuple((0.0, 0.0, 0.0) for _ in range(n + 1))
    return messages.Plan(
        t=t,
        times=times,
        modes=tuple("flight" for _ in range(n + 1)),
        positions=tuple((0.0, 0.0, 0.55) for _ in range(n + 1)),
        quats_wxyz=tuple((1.0, 0.0, 0.0, 0.0) for _ in range(n + 1)),
        velocities=zeros3,
        angular_velocities_body=zeros3,
        inputs=tuple((0.0, 0.0, 0.0) for _ in range(n)),
        status="shifted" if flagged else "solved",
        flagged=flagged,
        deadline=t + 0.03,
    )


def test_unknown_backend_is_a_clear_error(robot: Robot) -> None:
    with pytest.raises(LowlevelError, match=r"unknown backend 'can0'.*twin"):
        open_backend("can0", robot)


def test_idle_and_armed_command_no_torque_and_hold_the_robot(robot: Robot) -> None:
    loop = _loop(robot)
    loop.start()
    for _ in range(50):
        result = loop.cycle()
        assert result.state == "IDLE"
        assert np.all(result.wheel_torques_nm == 0.0) and result.foot_force_n == 0.0
    assert loop.command("arm").ok
    z0 = loop.backend.truth().position[2]
    for _ in range(200):
        result = loop.cycle()
        assert result.state == "ARMED"
        assert np.all(result.wheel_torques_nm == 0.0)
    assert loop.backend.truth().position[2] == pytest.approx(z0, abs=1e-9)  # still on its stand


def test_fresh_plan_runs_then_stale_plan_goes_safe_then_idle(robot: Robot) -> None:
    loop = _loop(robot, autostart=True)
    loop.start()
    loop.cycle()
    loop.submit_plan(_plan_at(loop, loop.t))
    result = loop.cycle()
    assert result.state == "RUNNING"
    assert not loop.backend.twin.held  # released when tracking starts
    states = [loop.cycle().state for _ in range(1200)]
    first_safe = states.index("SAFE")
    # The plan's deadline was 30 ms after its time: SAFE comes within a few cycles of it.
    assert 25 <= first_safe <= 32
    assert states[-1] == "IDLE"  # disarmed after the 1 s SAFE timeout
    assert "RUNNING" not in states[first_safe:]


def test_flagged_plan_never_runs(robot: Robot) -> None:
    loop = _loop(robot, autostart=True)
    loop.start()
    loop.cycle()
    loop.submit_plan(_plan_at(loop, loop.t, flagged=True))
    assert loop.cycle().state == "ARMED"


def test_estop_latches_fault_until_reset(robot: Robot) -> None:
    loop = _loop(robot, autostart=True)
    loop.start()
    loop.cycle()
    assert loop.command("estop").ok
    for _ in range(5):
        result = loop.cycle()
        assert result.state == "FAULT" and np.all(result.wheel_torques_nm == 0.0)
    refused = loop.command("arm")
    assert not refused.ok and "reset" in refused.error
    assert loop.command("reset").ok
    assert loop.cycle().state == "IDLE"
    assert not loop.command("set_params").ok


def test_node_over_zenoh_publishes_state_and_answers_commands(robot: Robot) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(endpoint=endpoint) as client, open_session(endpoint=endpoint) as node_session:
        states: list[messages.State] = []
        statuses: list[messages.LowlevelStatus] = []
        client.declare_subscriber(
            topics.key(ROBOT_ID, "state"),
            lambda s: states.append(messages.decode(s.payload.to_bytes(), messages.State)),
        )
        client.declare_subscriber(
            topics.key(ROBOT_ID, "lowlevel_status"),
            lambda s: statuses.append(messages.decode(s.payload.to_bytes(), messages.LowlevelStatus)),
        )
        backend = open_backend("twin", robot, realtime=True)
        loop = LowlevelLoop(robot, load_lowlevel_config(), backend)
        node = LowlevelNode(loop, node_session, robot_id=ROBOT_ID)
        thread = threading.Thread(target=node.run, daemon=True)
        thread.start()
        try:
            deadline = time.monotonic() + 10.0
            while len(states) < 20 and time.monotonic() < deadline:
                time.sleep(0.02)
            assert len(states) >= 20, "no state stream from the lowlevel node"

            def ask(verb: str, payload: bytes = b"{}") -> messages.CommandReply:
                replies = list(client.get(topics.cmd_key(ROBOT_ID, verb), payload=payload, timeout=5.0))
                assert replies and replies[0].ok is not None, f"no reply to cmd/{verb}"
                return messages.decode(replies[0].ok.payload.to_bytes(), messages.CommandReply)

            assert ask("arm", b'{"operator": "test"}').ok
            bad = ask("arm", b'{"operator": 3}')
            assert not bad.ok and "operator" in bad.error
            assert ask("estop").ok
            # A garbage plan is counted, not fatal.
            client.put(topics.key(ROBOT_ID, "plan"), b"not json")
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and not (
                statuses and statuses[-1].state == "FAULT" and statuses[-1].decode_errors >= 1
            ):
                time.sleep(0.02)
            assert statuses[-1].state == "FAULT"
            assert statuses[-1].decode_errors >= 1
            assert any(f.code == "estop" for f in statuses[-1].faults)
            assert thread.is_alive()
        finally:
            node.stop()
            thread.join(timeout=5.0)
            node.close()
        assert not thread.is_alive()
        assert states[-1].t > states[0].t
        assert all(isinstance(s, messages.State) for s in states)
