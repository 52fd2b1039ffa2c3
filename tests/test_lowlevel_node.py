"""The lowlevel process logic over the twin backend and over real Zenoh on loopback."""

from __future__ import annotations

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
from core.feasibility import FLIP_HEIGHT_DEFAULT_M
from core.params import Robot
from core.trajectory import FlipTimer
from deploy.recorder import Recorder, RecorderOptions, status_key
from deploy.zenoh_session import open_session
from lowlevel.backends import open_backend
from lowlevel.config import load_lowlevel_config
from lowlevel.errors import LowlevelError
from lowlevel.loop import LowlevelLoop
from lowlevel.node import FlipFollower, LowlevelNode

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
    """SetpointSettings.refusal, the test both the service and the lowlevel apply: a setpoint is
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


def test_node_takes_setpoints_as_the_service_does_and_gives_the_controller_their_trajectory(robot: Robot) -> None:
    """Over Zenoh: garbage is a decode error; the rate limit (on the node's clock) and the workspace box refuse;
    an accepted flip with ``t0 = 0`` starts at the newest published state's time; a plain hold drops it."""
    robot_id = "llsetpoint"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    now = [100.0]  # the node's wall clock, s: moved by the test, so the rate limit is not a race
    with open_session(endpoint=endpoint) as client, open_session(endpoint=endpoint) as node_session:
        states: list[messages.State] = []
        statuses: list[messages.LowlevelStatus] = []
        client.declare_subscriber(
            topics.key(robot_id, "state"),
            lambda s: states.append(messages.decode(s.payload.to_bytes(), messages.State)),
        )
        client.declare_subscriber(
            topics.key(robot_id, "lowlevel_status"),
            lambda s: statuses.append(messages.decode(s.payload.to_bytes(), messages.LowlevelStatus)),
        )
        loop = LowlevelLoop(robot, load_lowlevel_config(), open_backend("twin", robot, realtime=True))
        node = LowlevelNode(loop, node_session, robot_id=robot_id, clock=lambda: now[0])
        controller = loop.controller
        thread = threading.Thread(target=node.run, daemon=True)
        thread.start()
        publisher = client.declare_publisher(
            topics.key(robot_id, "setpoint"), congestion_control=zenoh.CongestionControl.BLOCK
        )
        try:
            wait_until(lambda: len(states) >= 10 and len(statuses) >= 2, "the state stream")
            publisher.put(b'{"position": [0.0, "a"]}')
            wait_until(lambda: statuses[-1].decode_errors >= 1, "the bad setpoint counted as a decode error")
            assert node.setpoints_refused == 1 and controller.trajectory is None

            flip = b'{"position": [0, 0], "trajectory": {"kind": "flip", "axis": "pitch", "at": 1.0, "height": 0.3}}'
            publisher.put(flip)
            wait_until(lambda: controller.flip is not None, "the flip handed to the controller")
            traj = controller.trajectory
            assert traj is not None and traj.kind == "flip" and traj.height == 0.3 and traj.at == 1.0
            # t0 = 0 means "when it arrives": the robot time of a state the node had published by then.
            assert traj.t0 > 0.0
            wait_until(lambda: traj.t0 in {s.t for s in states}, "t0 to be the time of a published state")
            assert node.flip_follower.mirror is not None and node.flip_follower.mirror.traj is traj

            publisher.put(b'{"position": [0.2, 0.0]}')  # same instant on the node's clock: over the rate limit
            wait_until(lambda: node.setpoints_refused == 2, "the rate limit")
            assert "rate limit" in node.setpoint_status and controller.trajectory is traj
            now[0] += 1.0
            publisher.put(b'{"position": [0.0, 0.0], "trajectory": {"kind": "square", "center": [4.8, 0.0]}}')
            wait_until(lambda: node.setpoints_refused == 3, "the workspace box")
            assert "outside the workspace" in node.setpoint_status and controller.trajectory is traj

            explicit = messages.Trajectory(kind="flip", axis="roll", at=0.5, t0=1.25)
            publisher.put(messages.encode(messages.Setpoint(position=(0.0, 0.0), trajectory=explicit)))
            # its own t0 kept as sent; without height, the boost the turn needs (core.feasibility)
            flown = msgspec.structs.replace(explicit, height=FLIP_HEIGHT_DEFAULT_M)
            wait_until(lambda: controller.trajectory == flown, "a flip with its own t0, the default height filled in")
            now[0] += 1.0
            publisher.put(b'{"position": [0.3, -0.2]}')
            wait_until(lambda: controller.trajectory is None, "a plain hold dropping the trajectory")
            assert controller.flip is None and node.flip_follower.mirror is None
            assert node.setpoints_accepted == 3 and node.active_setpoint is not None
            assert node.active_setpoint.position == (0.3, -0.2)
            assert thread.is_alive()
        finally:
            publisher.undeclare()
            node.stop()
            thread.join(timeout=10.0)
            node.close()
    assert not thread.is_alive()


def _flip_traj(*, height: float) -> messages.Trajectory:
    return messages.Trajectory(kind="flip", axis="pitch", at=0.5, t0=1.0, height=height)  # armed at 1.5 s


def _run(ctrl: FlipTimer, follower: FlipFollower, contact: Callable[[int], bool], ms: range, every: int = 2) -> None:
    """The loop at 1 kHz over ``ms`` (robot time in ms): the controller's timer observes every cycle, the
    follower gets the edges and a published state every 5 ms, the service plans from every ``every``-th."""
    previous = contact(ms.start - 1)
    for k in ms:
        t, c = k / 1000.0, contact(k)
        ctrl.observe(t, c)
        if c != previous:
            follower.edge(t, c)
        previous = c
        if k % 5 == 0:
            seq = k // 5
            follower.published(seq, t, c)
            if seq % every == 0:
                follower.planned(seq)


@pytest.mark.parametrize("height", [0.3, 0.0])
def test_follower_moves_the_controllers_timer_to_the_lift_off_the_service_counted(height: float) -> None:
    """A lift-off just before t0 + at: the controller (1 kHz) sees it at 1.499 s and ignores it; the service plans
    from the 5 ms states and sees it at 1.500 s, counting it. Replaying the states its plans name, the follower
    finds that out and moves the controller's timer to 1.499 s; after that both go through the same hops."""
    traj = _flip_traj(height=height)
    ctrl = FlipTimer(traj)
    follower = FlipFollower()
    follower.start(traj, from_seq=0)
    # Stance until 1.499 s, flight until 1.800 s, stance until 1.900 s, then flight.
    contact = lambda k: k < 1499 or 1800 <= k < 1900  # noqa: E731
    _run(ctrl, follower, contact, range(1480, 1520))
    assert ctrl.t_prepare is None and ctrl.t_start is None  # before t0 + at: ignored
    assert follower.pending
    change = follower.follow(ctrl)
    assert change is not None and change.kind == "followed" and change.service_t == 1.5
    assert change.events == (("t_prepare",) if height > 0.0 else ("t_start",))
    assert not follower.pending
    mirror = follower.mirror
    assert mirror is not None
    if height > 0.0:
        assert (mirror.t_prepare, ctrl.t_prepare) == (1.5, 1.499)
        _run(ctrl, follower, contact, range(1520, 2200))
        assert follower.follow(ctrl) is None  # the same touchdown and lift-off for both: nothing to move
        assert (ctrl.t_boost, ctrl.t_start) == (1.8, 1.9) and (mirror.t_boost, mirror.t_start) == (1.8, 1.9)
        assert ctrl.phase(1.85) == "boost" and ctrl.phase(2.0) == "turn"
    else:
        assert (mirror.t_start, ctrl.t_start) == (1.5, 1.499)
    assert follower.follow(ctrl) is None


def test_a_contact_flicker_in_flight_moves_neither_timer() -> None:
    """In the prepare flight the estimated contact flickers: a false touchdown at 1.641 s and lift-off at 1.648 s,
    between two of the service's samples (every 10 ms). The controller's timer does not take it (a 41 ms flight
    and a 7 ms stance are no hop's: :class:`core.trajectory.FlipTimer` debounces), so the follower has nothing to
    correct, and the next real touchdown and lift-off are the boost and the turn for both."""
    traj = _flip_traj(height=0.3)
    ctrl = FlipTimer(traj)
    follower = FlipFollower()
    follower.start(traj, from_seq=0)
    contact = lambda k: k < 1600 or 1641 <= k < 1648 or 1900 <= k < 1990  # noqa: E731
    _run(ctrl, follower, contact, range(1590, 1661))
    assert (ctrl.t_prepare, ctrl.t_boost, ctrl.t_start) == (1.6, None, None) and ctrl.phase(1.7) == "prepare"
    assert follower.follow(ctrl) is None
    _run(ctrl, follower, contact, range(1661, 2100))
    assert follower.follow(ctrl) is None
    mirror = follower.mirror
    assert mirror is not None
    assert (ctrl.t_boost, ctrl.t_start) == (1.9, 1.99) and (mirror.t_boost, mirror.t_start) == (1.9, 1.99)


def test_follower_leaves_agreeing_timers_alone() -> None:
    """A lift-off after t0 + at is the controller's first (at 1 kHz) and the service's a few ms later:
    nothing to move; a trajectory the controller does not run is left alone too."""
    traj = _flip_traj(height=0.3)
    ctrl = FlipTimer(traj)
    follower = FlipFollower()
    follower.start(traj, from_seq=0)
    contact = lambda k: k < 1523  # noqa: E731
    _run(ctrl, follower, contact, range(1500, 1560), every=1)
    assert follower.follow(ctrl) is None
    mirror = follower.mirror
    assert mirror is not None and (ctrl.t_prepare, mirror.t_prepare) == (1.523, 1.525)
    other = FlipTimer(_flip_traj(height=0.3))  # equal values, another setpoint's timer
    follower.start(traj, from_seq=0)
    _run(other, FlipFollower(), contact, range(1500, 1560))
    for seq in range(300, 312):
        follower.planned(seq)
    assert follower.follow(other) is None and other.t_prepare == 1.523
