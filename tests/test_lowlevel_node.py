"""The lowlevel process logic over the twin backend and over real Zenoh on loopback."""

from __future__ import annotations

import ast
import re
import threading
import time
from collections.abc import Callable
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh
from support import free_port

from core import messages, topics
from core.params import Robot
from deploy.recorder import Recorder, RecorderOptions
from deploy.recorder_channels import status_key
from deploy.zenoh_session import open_session
from lowlevel.backends import open_backend
from lowlevel.config import load_lowlevel_config
from lowlevel.errors import LowlevelError
from lowlevel.loop import LowlevelLoop
from lowlevel.node import LowlevelNode

ROBOT_ID = "llnode"
DEADLINE = 20.0  # s: bound on waiting for an asynchronous event (never asserted as a duration)


def wait_until(condition: Callable[[], bool], what: str) -> None:
    end = time.monotonic() + DEADLINE
    while not condition():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.01)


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


def _until_positioned(loop: LowlevelLoop) -> None:
    """Cycle until the estimator has a position (the twin's first mocap sample, 120 Hz): before it
    the supervisor lets no plan start RUNNING."""
    while not loop.controller.estimator.position_valid(loop.t):
        assert loop.t < 0.1, "no mocap sample in 0.1 s of robot time"
        loop.cycle()


def test_fresh_plan_runs_then_stale_plan_goes_safe_then_idle(robot: Robot) -> None:
    loop = _loop(robot, autostart=True)
    loop.start()
    _until_positioned(loop)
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
    _until_positioned(loop)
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


# --------------------------------------------------------------------------- recorder status, CAN topic


def test_recording_follows_the_recorder_status_and_goes_false_when_it_falls_silent(
    robot: Robot, tmp_path: Path
) -> None:
    """``LowlevelStatus.recording`` from ``recorder/status``: a real recorder starting and finishing,
    then statuses from a publisher that stops (the ``recorder_timeout`` passes); the twin has no
    CAN tap, so nothing is published on ``lowlevel/can``."""
    robot_id = "llrec"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # the first session listens and the other connects to it (peers do not forward between peers):
    # the recorder shares the client's session
    with open_session(endpoint=endpoint) as client, open_session(endpoint=endpoint) as node_session:
        statuses: list[messages.LowlevelStatus] = []
        can_batches: list[bytes] = []
        client.declare_subscriber(
            topics.key(robot_id, "lowlevel_status"),
            lambda s: statuses.append(messages.decode(s.payload.to_bytes(), messages.LowlevelStatus)),
        )
        client.declare_subscriber(topics.key(robot_id, "lowlevel_can"), lambda s: can_batches.append(b""))
        backend = open_backend("twin", robot, realtime=True)
        loop = LowlevelLoop(robot, load_lowlevel_config(), backend)
        node = LowlevelNode(loop, node_session, robot_id=robot_id, recorder_timeout=0.5)
        assert node.can_tap is None
        thread = threading.Thread(target=node.run, daemon=True)
        thread.start()
        recorder = Recorder(client, RecorderOptions(robot_id=robot_id, sessions_dir=tmp_path, status_period=0.1))
        try:
            wait_until(lambda: len(statuses) >= 5, "lowlevel statuses")
            assert not any(s.recording for s in statuses)
            recorder.start()
            wait_until(lambda: statuses[-1].recording, "recording=true in the lowlevel status")
            recorder.finish()  # its last status says recording=false
            wait_until(lambda: not statuses[-1].recording, "recording=false after the recorder finished")

            publisher = client.declare_publisher(status_key(robot_id), congestion_control=zenoh.CongestionControl.BLOCK)
            publisher.put(messages.encode(messages.RecorderStatus(recording=True, path="x.mcap")))
            wait_until(lambda: statuses[-1].recording, "recording=true from a published status")
            # no further status: after recorder_timeout the lowlevel no longer claims a recording
            wait_until(lambda: not statuses[-1].recording, "recording=false once the recorder fell silent")
            before = statuses[-1].decode_errors
            publisher.put(b'{"recording": "yes"}')
            wait_until(lambda: statuses[-1].decode_errors == before + 1, "the bad recorder status counted")
            assert not statuses[-1].recording and thread.is_alive()
            publisher.undeclare()
        finally:
            node.stop()
            thread.join(timeout=10.0)
            node.close()
    assert not thread.is_alive()
    assert can_batches == [] and node.counts["lowlevel_can"] == 0


def test_node_options_are_validated(robot: Robot) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(endpoint=endpoint) as session:
        loop = _loop(robot)
        with pytest.raises(LowlevelError, match=r"recorder_timeout must be a finite number > 0, got 0"):
            LowlevelNode(loop, session, robot_id=ROBOT_ID, recorder_timeout=0)
        with pytest.raises(LowlevelError, match=r"can_rate_hz must be a finite number > 0, got nan"):
            LowlevelNode(loop, session, robot_id=ROBOT_ID, can_rate_hz=float("nan"))


# --------------------------------------------------------------------------- setpoints and the flip


def test_setpoint_refusal_is_the_workspace_box_of_position_and_trajectory() -> None:
    """SetpointSettings.refusal, the service's test (the lowlevel never sees setpoints): a setpoint is
    accepted iff its position, and for a square or Lissajous the box of half-size ``size`` about
    the trajectory's centre, lie inside the workspace; a refusal names the offending axis."""
    from service.settings import load_service_settings

    box = load_service_settings().setpoints
    (x_lo, x_hi), (y_lo, y_hi) = box.workspace_x, box.workspace_y
    cases = [messages.Setpoint(position=(x, y)) for x in (-6.0, -5.0, 0.0, 4.9, 5.01) for y in (-5.5, 0.0, 5.0)]
    for kind in ("hold", "square", "lissajous", "flip"):
        for cx in (-4.5, 0.0, 4.2, 4.6):
            for size in (0.2, 0.5, 1.0):
                traj = messages.Trajectory(kind=kind, size=size, center=(cx, -cx / 2.0))  # type: ignore[arg-type]
                cases.append(messages.Setpoint(position=(0.0, 0.0), trajectory=traj))
    accepted = refused = 0
    for sp in cases:
        x, y = sp.position
        inside = x_lo <= x <= x_hi and y_lo <= y <= y_hi
        traj = sp.trajectory
        if traj is not None and traj.kind in ("square", "lissajous"):
            (cx, cy), r = traj.center, traj.size
            inside = inside and x_lo <= cx - r and cx + r <= x_hi and y_lo <= cy - r and cy + r <= y_hi
        elif traj is not None:
            cx, cy = traj.center
            inside = inside and x_lo <= cx <= x_hi and y_lo <= cy <= y_hi
        reason = box.refusal(sp)
        assert (reason is None) == inside, (sp, reason)
        if reason is not None:
            assert re.match(r"(trajectory )?[xy] = -?\d+\.\d{3} m outside the workspace", reason), reason
        accepted += reason is None
        refused += reason is not None
    assert accepted > 10 and refused > 10


class SessionSpy:
    """A real Zenoh session that records the key of every subscriber declared on it (plain and liveliness)."""

    def __init__(self, session: zenoh.Session) -> None:
        self._session = session
        self.subscribed: list[str] = []

    def declare_subscriber(self, key: str, *args: object, **kwargs: object) -> zenoh.Subscriber:
        self.subscribed.append(str(key))
        return self._session.declare_subscriber(key, *args, **kwargs)  # type: ignore[arg-type]

    def liveliness(self) -> SessionSpy:
        return LivelinessSpy(self._session.liveliness(), self.subscribed)  # type: ignore[return-value]

    def __getattr__(self, name: str) -> object:
        return getattr(self._session, name)


class LivelinessSpy:
    def __init__(self, liveliness: zenoh.Liveliness, subscribed: list[str]) -> None:
        self._liveliness = liveliness
        self._subscribed = subscribed

    def declare_subscriber(self, key: str, *args: object, **kwargs: object) -> object:
        self._subscribed.append(str(key))
        return self._liveliness.declare_subscriber(key, *args, **kwargs)  # type: ignore[arg-type]

    def __getattr__(self, name: str) -> object:
        return getattr(self._liveliness, name)


def test_node_has_no_setpoint_subscription_and_learns_of_a_flip_only_from_the_plan(robot: Robot) -> None:
    """The flip has one owner, the service: the node declares no ``setpoint`` subscriber, a flip setpoint put on
    the wire changes nothing in the lowlevel, and the flip order the controller follows is the plan's."""
    robot_id = "llplanonly"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(endpoint=endpoint) as client, open_session(endpoint=endpoint) as node_session:
        states: list[messages.State] = []
        client.declare_subscriber(
            topics.key(robot_id, "state"),
            lambda s: states.append(messages.decode(s.payload.to_bytes(), messages.State)),
        )
        spy = SessionSpy(node_session)
        loop = LowlevelLoop(robot, load_lowlevel_config(), open_backend("twin", robot, realtime=True))
        node = LowlevelNode(loop, spy, robot_id=robot_id)  # type: ignore[arg-type]
        assert topics.key(robot_id, "plan") in spy.subscribed  # the spy sees what the node declares
        assert topics.key(robot_id, "setpoint") not in spy.subscribed, spy.subscribed
        assert not any("setpoint" in key for key in spy.subscribed), spy.subscribed
        controller = loop.controller
        thread = threading.Thread(target=node.run, daemon=True)
        thread.start()
        try:
            wait_until(lambda: len(states) >= 10, "the state stream")
            flip = b'{"position": [0, 0], "trajectory": {"kind": "flip", "axis": "pitch", "at": 0.1, "height": 0.3}}'
            client.put(topics.key(robot_id, "setpoint"), flip)
            t = states[-1].t
            wait_until(lambda: states[-1].t > t + 0.3, "0.3 s of robot time after the setpoint")
            assert controller.flip.order is None and node.decode_errors == 0
            plan = msgspec.structs.replace(
                _plan_at(loop, states[-1].t),
                flip_phase="waiting",
                flip_trigger="prepare_at_liftoff",
                flip_armed_at=t,
                flip_boost_height_m=0.3,
                flip_axis="pitch",
            )
            client.put(topics.key(robot_id, "plan"), messages.encode(plan))
            wait_until(lambda: controller.flip.order is not None, "the plan's flip order in the controller")
            order = controller.flip.order
            assert order is not None
            assert (order.phase, order.trigger, order.armed_at, order.boost_height_m) == (
                "waiting",
                "prepare_at_liftoff",
                t,
                0.3,
            )
            assert thread.is_alive()
        finally:
            node.stop()
            thread.join(timeout=10.0)
            node.close()
    assert not thread.is_alive()


def test_the_lowlevel_imports_nothing_from_the_service() -> None:
    """No module of ``lowlevel/`` imports ``service`` (the setpoint acceptance was its only use: gone)."""
    root = Path(__file__).resolve().parents[1] / "lowlevel"
    offenders = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            names = []
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module is not None:
                names = [node.module]
            offenders += [f"{path.name}:{node.lineno} {n}" for n in names if n == "service" or n.startswith("service.")]
    assert len(list(root.rglob("*.py"))) > 10
    assert not offenders, offenders
