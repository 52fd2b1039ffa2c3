"""The dashboard without a browser: a real Viser server, real Zenoh on a private loopback port.

Frames are rendered by the test (``start(render_thread=False)`` + ``render_frame()``)
so what is checked does not depend on timing; waits for Zenoh delivery are
bounded polls on the expected outcome, never assertions on durations.
"""

from __future__ import annotations

import argparse
import math
import re
import socket
import ssl
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pinocchio as pin
import pytest
import zenoh
from support import free_port

from core import topics
from core.messages import (
    CommandReply,
    CommandRequest,
    DriveStatus,
    Fault,
    MpcStats,
    Preflight,
    PreflightCheck,
    Setpoint,
    State,
    Trajectory,
    Truth,
    decode,
    encode,
)
from core.params import Robot
from core.so3 import quat_from_rpy_wxyz, quat_to_matrix_wxyz
from core.trajectory import FlipTimer
from dashboard.app import DashboardApp, setpoint_from_click
from dashboard.config import (
    OPERATOR_TOKEN_ENV,
    DashboardConfig,
    TuningBound,
    load_dashboard_config,
    resolve_operator_token,
    tuning_defaults,
)
from dashboard.errors import DashboardError
from dashboard.gate import OperatorGate, Unlock
from dashboard.history import Window
from dashboard.kinematics import RobotGeometry, link_poses, ray_ground_point, touchdown_indices
from dashboard.panels import PREFLIGHT_RULE, preflight_text
from dashboard.server import check_port_free, start_viser
from dashboard.synthetic import Hopper
from deploy import certs
from deploy.cli import COMMAND_MODULES
from deploy.commands import dashboard as dashboard_command
from deploy.errors import DeployError
from deploy.zenoh_session import open_session
from service.config import load_mpc_config

TOKEN = "test-operator-token"
ROBOT_ID = "dashtest"


def wait_until(predicate: Callable[[], Any], timeout: float = 10.0, step: Callable[[], None] | None = None) -> Any:
    """Poll ``predicate`` (calling ``step`` between polls) until truthy or ``timeout``; return its last value."""
    deadline = time.monotonic() + timeout
    while True:
        if step is not None:
            step()
        value = predicate()
        if value or time.monotonic() > deadline:
            return value
        time.sleep(0.01)


@pytest.fixture(scope="module")
def sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """(dashboard side, test side): the first listens on a private loopback port, the second connects."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    a = open_session(endpoint=endpoint)
    b = open_session(endpoint=endpoint)
    try:
        yield a, b
    finally:
        b.close()
        a.close()


@pytest.fixture(scope="module")
def app(sessions: tuple[zenoh.Session, zenoh.Session], robot: Robot) -> Iterator[DashboardApp]:
    cfg = load_dashboard_config(port=free_port(), robot_id=ROBOT_ID, overrides=("rates.command_timeout_s=1.0",))
    dash = DashboardApp(sessions[0], cfg, robot, operator_token=TOKEN, tuning_values=tuning_defaults(cfg.tuning))
    dash.start(render_thread=False)
    try:
        yield dash
    finally:
        dash.stop()


def routed(app: DashboardApp, key: str) -> None:
    """Wait until the dashboard's session sees a queryable on ``key`` (declarations propagate asynchronously:
    a get sent before that reaches nobody)."""
    probe = app.session.declare_querier(key)
    try:
        assert wait_until(lambda: probe.matching_status.matching), f"{key}: never routed to the dashboard"
    finally:
        probe.undeclare()


def subscribed(app: DashboardApp, session: zenoh.Session) -> None:
    """Wait until subscribers ``session`` declared so far are known to the dashboard's session.

    (A publisher's matching status is no use here: the dashboard itself subscribes to ``setpoint``.)
    Declarations travel in order over the one link, so once a probe subscriber declared last receives
    a put from the dashboard's session, the earlier declarations have arrived too.
    """
    got = threading.Event()
    key = f"{topics.robot_prefix(ROBOT_ID)}/test_probe"
    sub = session.declare_subscriber(key, lambda _: got.set())
    try:
        assert wait_until(lambda: got.is_set(), step=lambda: app.session.put(key, b"probe"))
    finally:
        sub.undeclare()


class Queryable:
    """A real Zenoh queryable on ``cmd/<verb>`` that records requests and answers ``reply``."""

    def __init__(self, app: DashboardApp, session: zenoh.Session, verb: str, reply: CommandReply) -> None:
        self.requests: list[CommandRequest] = []
        self._reply = reply
        key = topics.cmd_key(ROBOT_ID, verb)
        self._q = session.declare_queryable(key, self._on_query)
        routed(app, key)

    def _on_query(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b"{}"
        self.requests.append(decode(payload, CommandRequest))
        query.reply(query.key_expr, encode(self._reply))

    def close(self) -> None:
        self._q.undeclare()


class Setpoints:
    """A Zenoh subscriber collecting the setpoints on the wire."""

    def __init__(self, app: DashboardApp, session: zenoh.Session) -> None:
        self.received: list[Setpoint] = []
        self._lock = threading.Lock()
        key = topics.key(ROBOT_ID, "setpoint")
        self._sub = session.declare_subscriber(key, self._on)
        subscribed(app, session)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.received.append(decode(sample.payload.to_bytes(), Setpoint))

    def seqs(self) -> list[int]:
        with self._lock:
            return [s.seq for s in self.received]

    def close(self) -> None:
        self._sub.undeclare()


@pytest.fixture
def operator(app: DashboardApp) -> Iterator[int]:
    """A client id holding operator control for the test."""
    cid = 4242
    assert app.unlock(cid, TOKEN, "tester") is Unlock.GRANTED
    try:
        yield cid
    finally:
        app.release(cid)


# --------------------------------------------------------------------------- serving


def test_serves_on_the_requested_loopback_port(app: DashboardApp) -> None:
    assert app.server.get_host() == "127.0.0.1"
    assert app.port == app.cfg.port
    with urllib.request.urlopen(f"http://127.0.0.1:{app.port}/", timeout=10) as resp:
        assert resp.status == 200
        assert b"<html" in resp.read().lower()


def test_second_dashboard_on_the_same_port_is_refused(
    app: DashboardApp, sessions: tuple[zenoh.Session, zenoh.Session], robot: Robot
) -> None:
    other = DashboardApp(sessions[1], app.cfg, robot, operator_token=None)
    with pytest.raises(DashboardError, match=rf"port {app.port} on 127.0.0.1 is already in use"):
        other.start()
    with pytest.raises(DashboardError, match="already in use"):
        start_viser("127.0.0.1", app.port)


def test_port_check_sees_any_listener() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(DashboardError, match="already in use"):
            check_port_free("127.0.0.1", s.getsockname()[1])
    check_port_free("127.0.0.1", 0)


def test_share_tunnel_is_refused(app: DashboardApp) -> None:
    assert app.server.request_share_url() is None
    assert app.server._share_tunnel is None


# --------------------------------------------------------------------------- model


def test_model_follows_state_plan_and_status(
    app: DashboardApp, sessions: tuple[zenoh.Session, zenoh.Session], robot: Robot
) -> None:
    feed = sessions[1]
    hopper = Hopper(robot)
    state = hopper.state(1.234, seq=7)
    assert isinstance(state, State)
    plan = hopper.plan(1.234, seq=7)
    status = hopper.status(1.234, seq=7)
    feed.put(topics.key(ROBOT_ID, "state"), encode(state))
    feed.put(topics.key(ROBOT_ID, "plan"), encode(plan))
    feed.put(topics.key(ROBOT_ID, "lowlevel_status"), encode(status))

    def rendered() -> bool:
        return app.telemetry.message("state") == state and app.telemetry.message("lowlevel_status") == status

    assert wait_until(rendered, step=app.render_frame)
    app.render_frame()
    np.testing.assert_allclose(app.robot_visual.frame.position, state.position, atol=1e-6)
    np.testing.assert_allclose(np.abs(app.robot_visual.frame.wxyz @ np.asarray(state.quat_wxyz)), 1.0, atol=1e-6)
    np.testing.assert_allclose(app.robot_visual.foot.position, (0, 0, app.geometry.foot_rest_z + state.foot_deflection))
    # The plan line runs through the knots; touchdowns are marked where flight turns to ground.
    points = app.plan_visual.line.points
    assert points.shape == (len(plan.positions) - 1, 2, 3)
    np.testing.assert_allclose(points[:, 0, :], np.asarray(plan.positions[:-1]), atol=1e-5)
    n_td = len(touchdown_indices(plan.modes))
    assert n_td >= 1
    assert sum(m.visible for m in app.plan_visual.touchdowns) == n_td
    np.testing.assert_allclose(app.plan_visual.end.position, plan.positions[-1], atol=1e-6)
    # Panels (updated at the plot rate) show the supervisor state and its reason.
    for _ in range(4):
        app.render_frame()
    assert "<code>RUNNING</code>" in app.status_md.content and status.reason in app.status_md.content
    assert len(app.windows["position"]) >= 1 and len(app.windows["wheel_torques"]) >= 1


def test_ghost_liveliness_drives_and_faults(
    app: DashboardApp, sessions: tuple[zenoh.Session, zenoh.Session], robot: Robot
) -> None:
    feed = sessions[1]
    truth = Hopper(robot).state(2.0, seq=9, cls=Truth)
    status = msgspec.structs.replace(
        Hopper(robot).status(2.0, seq=9),
        state="FAULT",
        reason="drive 3 over-current",
        faults=(Fault(t=1.9, code="EMCY", message="node 3: 0x8311"),),
        drives=tuple(
            DriveStatus(node=n, state="FAULT" if n == 3 else "OPERATION_ENABLED", statusword=0x0627)
            for n in (1, 2, 3, 4)
        ),
    )
    token = feed.liveliness().declare_token(topics.alive_key(ROBOT_ID, "service"))
    try:
        feed.put(topics.key(ROBOT_ID, "truth"), encode(truth))
        feed.put(topics.key(ROBOT_ID, "lowlevel_status"), encode(status))

        def shown() -> bool:
            return (
                app.telemetry.message("truth") == truth
                and app.telemetry.message("lowlevel_status") == status
                and "service" in app.telemetry.liveliness
            )

        assert wait_until(shown, step=app.render_frame)
        for _ in range(4):
            app.render_frame()
        assert app.ghost_visual.frame.visible
        np.testing.assert_allclose(app.ghost_visual.frame.position, truth.position, atol=1e-6)
        assert "| service | alive |" in app.alive_md.content
        assert "drive 3 over-current" in app.supervisor_md.content
        assert "EMCY" in app.faults_md.content and "0x8311" in app.faults_md.content
        assert "| 3 | FAULT | 0x0627 |" in app.drives_md.content
    finally:
        token.undeclare()
    assert wait_until(lambda: not app.telemetry.liveliness["service"].alive)
    for _ in range(4):
        app.render_frame()
    assert "| service | **gone** |" in app.alive_md.content


def test_invalid_payloads_are_counted_not_raised(
    app: DashboardApp, sessions: tuple[zenoh.Session, zenoh.Session]
) -> None:
    before = app.telemetry.decode_errors["lowlevel_status"]
    sessions[1].put(topics.key(ROBOT_ID, "lowlevel_status"), b'{"state": "DANCING"}')
    assert wait_until(lambda: app.telemetry.decode_errors["lowlevel_status"] == before + 1)
    assert "LowlevelStatus on 'archer/dashtest/lowlevel/status'" in app.telemetry.last_decode_error
    for _ in range(4):
        app.render_frame()
    assert "Decode errors" in app.errors_md.content and "lowlevel_status" in app.errors_md.content


def test_link_poses_match_pinocchio_forward_kinematics(robot: Robot, pin_model: Any) -> None:
    model = pin_model.model
    data = model.createData()
    geometry = RobotGeometry.from_robot(robot)
    rng = np.random.default_rng(3)
    for _ in range(5):
        position = rng.uniform(-1.0, 1.0, 3)
        quat = quat_from_rpy_wxyz(*rng.uniform(-math.pi, math.pi, 3))
        angles = rng.uniform(-10.0, 10.0, 3)
        ell = float(rng.uniform(0.0, 0.1))
        q = np.zeros(model.nq)
        q[:3] = position
        q[3:7] = [quat[1], quat[2], quat[3], quat[0]]
        for i, name in enumerate(("wheel_1", "wheel_2", "wheel_3")):
            j = model.getJointId(name)
            idx = model.idx_qs[j]
            if model.nqs[j] == 2:  # URDF "continuous": (cos θ, sin θ)
                q[idx : idx + 2] = [math.cos(angles[i]), math.sin(angles[i])]
            else:
                q[idx] = angles[i]
        q[model.idx_qs[model.getJointId("foot")]] = ell
        pin.forwardKinematics(model, data, q)
        pin.updateFramePlacements(model, data)
        poses = link_poses(geometry, position, quat, angles, ell)
        r_torso = quat_to_matrix_wxyz(np.asarray(poses.torso_quat_wxyz))
        for i, placement in enumerate(geometry.wheels):
            world = data.oMf[model.getFrameId(f"wheel_{i + 1}_link")]
            r_wheel = r_torso @ quat_to_matrix_wxyz(np.asarray(poses.wheel_quats_wxyz[i]))
            np.testing.assert_allclose(r_wheel, world.rotation, atol=1e-9)
            np.testing.assert_allclose(
                position + r_torso @ np.asarray(placement.position), world.translation, atol=1e-9
            )
        foot = data.oMf[model.getFrameId("foot_link")]
        np.testing.assert_allclose(position + r_torso @ np.asarray(poses.foot_position), foot.translation, atol=1e-9)


# --------------------------------------------------------------------------- picking and setpoints


def verdict(session: zenoh.Session, status: str, seq: int) -> None:
    """The service's verdict on setpoint ``seq`` as it publishes it: an ``mpc/stats`` carrying it."""
    stats = MpcStats(t=0.0, solve_ms=1.0, status="solved", setpoint_status=status, setpoint_seq=seq)
    session.put(topics.key(ROBOT_ID, "mpc_stats"), encode(stats))


def test_ray_meets_the_floor() -> None:
    assert ray_ground_point((0.0, 0.0, 2.0), (0.5, 0.25, -1.0)) == pytest.approx((1.0, 0.5))
    assert ray_ground_point((1.0, -1.0, 3.0), (0.0, 0.0, -1.0)) == pytest.approx((1.0, -1.0))
    assert ray_ground_point((0.0, 0.0, 2.0), (1.0, 0.0, 0.0)) is None  # parallel
    assert ray_ground_point((0.0, 0.0, 2.0), (0.0, 0.0, 1.0)) is None  # looking up
    sp = setpoint_from_click((0.0, 0.0, 2.0), (0.5, 0.25, -1.0), seq=3, t=1.5, source="x")
    assert sp is not None and sp.position == pytest.approx((1.0, 0.5)) and sp.seq == 3 and sp.t == 1.5
    assert setpoint_from_click((0.0, 0.0, 2.0), (1e-3, 0.0, -1e-12)) is None  # beyond the wire's limits


def test_operator_click_publishes_a_setpoint(
    app: DashboardApp, sessions: tuple[zenoh.Session, zenoh.Session], operator: int
) -> None:
    sub = Setpoints(app, sessions[1])
    try:
        result = app.click_setpoint(operator, (0.2, -0.4, 1.5), (0.1, 0.2, -1.0))
        assert result.ok and result.setpoint is not None
        assert wait_until(lambda: result.setpoint.seq in sub.seqs())
        got = next(s for s in sub.received if s.seq == result.setpoint.seq)
        assert got.position == pytest.approx((0.35, -0.1))
        assert got.source == "dashboard:tester"
        traj = Trajectory(kind="lissajous", size=0.5, period=8.0, center=(0.1, 0.0))
        result2 = app.send_setpoint(operator, traj.center, traj)
        assert result2.ok and result2.setpoint is not None
        assert wait_until(lambda: result2.setpoint.seq in sub.seqs())
        assert next(s for s in sub.received if s.seq == result2.setpoint.seq).trajectory == traj
        # The reference drawn is the setpoint the service accepted: none until its verdict on this seq.
        assert wait_until(lambda: app.telemetry.message("setpoint") == result2.setpoint)
        for _ in range(4):
            app.render_frame()
        assert app.decisions.outcome(result2.setpoint.seq)[0] == "waiting"
        assert not app.reference_visual.line.visible
        verdict(sessions[1], "accepted lissajous at (0.10, 0.00)", result2.setpoint.seq)
        assert wait_until(lambda: app.decisions.accepted == result2.setpoint, step=app.render_frame)
        for _ in range(4):
            app.render_frame()
        assert app.reference_visual.line.visible
        np.testing.assert_allclose(app.reference_visual.target.position[:2], traj.center, atol=1e-6)
    finally:
        sub.close()


def test_a_setpoint_outside_the_workspace_is_refused_before_sending(
    app: DashboardApp, sessions: tuple[zenoh.Session, zenoh.Session], operator: int
) -> None:
    """A click or target outside configs/service.toml's box, or a trajectory the service would refuse, is not
    published; the reason names the value and the box."""
    sub = Setpoints(app, sessions[1])
    try:
        far_click = app.click_setpoint(operator, (0.0, 0.0, 1.0), (50.0, -30.0, -1.0))  # meets the floor at (50, −30)
        assert not far_click.ok and far_click.setpoint is None
        assert far_click.message == "not sent: x = 50.00 m is outside the workspace [-5, 5] m (configs/service.toml)"
        far = app.send_setpoint(operator, (0.0, -30.0))
        assert not far.ok and "y = -30.00 m is outside the workspace" in far.message
        wide = Trajectory(kind="square", size=1.0, period=20.0, center=(4.5, 0.0))
        assert "x = 4.50 m ± 1 m is outside" in app.send_setpoint(operator, wide.center, wide).message
        fast = Trajectory(kind="square", size=0.5, period=0.5, center=(0.0, 0.0))
        assert "trajectory period = 0.5 s" in app.send_setpoint(operator, fast.center, fast).message
        near = app.send_setpoint(operator, (0.25, 0.0))  # the wire carries only what was sent
        assert near.ok and near.setpoint is not None
        assert wait_until(lambda: near.setpoint.seq in sub.seqs())
        assert [s.position for s in sub.received] == [(0.25, 0.0)]
    finally:
        sub.close()


def test_a_refused_setpoint_shows_the_reason_and_the_reference_stays(
    app: DashboardApp, sessions: tuple[zenoh.Session, zenoh.Session], operator: int
) -> None:
    accepted = app.send_setpoint(operator, (1.0, -0.5))
    assert accepted.setpoint is not None
    verdict(sessions[1], "accepted hold at (1.00, -0.50)", accepted.setpoint.seq)
    assert wait_until(lambda: app.decisions.accepted == accepted.setpoint, step=app.render_frame)
    for _ in range(4):
        app.render_frame()
    np.testing.assert_allclose(app.reference_visual.target.position[:2], (1.0, -0.5))
    refused = app.send_setpoint(operator, (2.0, 2.0))
    assert refused.setpoint is not None and "sent, waiting for the service" in refused.message
    for _ in range(4):
        app.render_frame()
    assert "sent, waiting for the service" in app.status_md.content
    verdict(sessions[1], "refused: <b>x</b> = 2.000 m outside the workspace", refused.setpoint.seq)
    assert wait_until(lambda: app.decisions.outcome()[0] == "refused", step=app.render_frame)
    for _ in range(4):
        app.render_frame()
    assert "refused: &lt;b&gt;x&lt;/b&gt; = 2.000 m outside the workspace" in app.status_md.content  # escaped
    assert app.decisions.accepted == accepted.setpoint
    np.testing.assert_allclose(app.reference_visual.target.position[:2], (1.0, -0.5))  # it did not move


def test_viewer_cannot_publish_setpoints_or_arm(
    app: DashboardApp, sessions: tuple[zenoh.Session, zenoh.Session], operator: int
) -> None:
    viewer = 777
    sub = Setpoints(app, sessions[1])
    arm = Queryable(app, sessions[1], "arm", CommandReply(ok=True, state="ARMED"))
    try:
        refused = [
            app.send_setpoint(viewer, (0.5, 0.5)),
            app.click_setpoint(viewer, (0.0, 0.0, 1.0), (0.0, 0.0, -1.0)),
            app.send_command(viewer, "arm"),
            app.send_command(None, "reset"),
            app.send_tuning(viewer, {"position": 5.0}),
        ]
        assert all(not r.ok and "viewer" in r.message for r in refused)
        assert "tester holds control" in refused[0].message
        assert app.unlock(viewer, TOKEN) is Unlock.HELD_BY_OTHER
        # Ordering barrier: the operator's setpoint and arm arrive; nothing the viewer tried came before them.
        ok = app.send_setpoint(operator, (0.1, 0.1))
        assert ok.setpoint is not None
        assert wait_until(lambda: ok.setpoint.seq in sub.seqs())
        assert sub.seqs() == [ok.setpoint.seq]
        armed = app.send_command(operator, "arm")
        assert armed.ok and armed.reply is not None and armed.reply.state == "ARMED"
        assert len(arm.requests) == 1
        assert arm.requests[0].operator == "tester" and arm.requests[0].token == ""  # never on the wire
    finally:
        arm.close()
        sub.close()


def test_flip_button_sends_a_flip_and_the_preview_turns_at_the_lift_off(
    app: DashboardApp, sessions: tuple[zenoh.Session, zenoh.Session], operator: int, robot: Robot
) -> None:
    """``send_flip`` (the Flip button) puts a flip at the target with ``t0`` = the newest state's time (viewers
    are refused); the phase shown is the newest plan's (the service owns it: here a real FlipTimer fed the states,
    as the service's), and the attitude plot's reference turns at the plan's turn start, not at t0 + at."""
    feed = sessions[1]
    hopper = Hopper(robot)
    t0 = 50.0

    def show(t: float, contact: bool) -> None:
        state = msgspec.structs.replace(hopper.state(t), quat_wxyz=(1.0, 0.0, 0.0, 0.0), contact=contact)
        feed.put(topics.key(ROBOT_ID, "state"), encode(state))
        assert wait_until(lambda: app._seen.get("state") == state, step=app.render_frame), f"state at {t} s"

    sub = Setpoints(app, feed)
    try:
        show(t0, True)
        assert not app.send_flip(777, (0.0, 0.0)).ok  # a viewer
        result = app.send_flip(operator, (0.1, -0.2), axis="pitch", at=0.2, height=0.3)
        assert result.ok and result.setpoint is not None
        assert "flip at (0.10, -0.20): sent, waiting for the service" in result.message
        sp = result.setpoint
        assert wait_until(lambda: sp.seq in sub.seqs())
        traj = next(s for s in sub.received if s.seq == sp.seq).trajectory
        assert traj == Trajectory(kind="flip", axis="pitch", at=0.2, height=0.3, center=(0.1, -0.2), t0=t0)
        assert wait_until(lambda: app.telemetry.message("setpoint") == sp)
        verdict(feed, "accepted flip at (0.10, -0.20)", sp.seq)  # the plotted reference is the accepted one
        assert wait_until(lambda: app.decisions.accepted == sp, step=app.render_frame)
        # Stance until 50.3 s (armed at 50.2), the prepare flight, the boosted stance from 50.6 s, the lift-off
        # ending it at 50.8 s starts the turn (0.45 s); in the clock-time preview it would have run 50.2–50.65 s.
        phases = {}
        service = FlipTimer(traj)  # the service's timer; its plans carry the phase
        for seq, (t, contact) in enumerate(
            [(50.1, True), (50.25, True), (50.3, False), (50.45, False), (50.6, True), (50.7, True),
             (50.8, False), (50.9, False), (51.0, False), (51.3, False)], start=1
        ):  # fmt: skip
            service.observe(t, contact)
            plan = msgspec.structs.replace(hopper.plan(t, seq=seq), **service.plan_fields(t))
            feed.put(topics.key(ROBOT_ID, "plan"), encode(plan))
            assert wait_until(lambda p=plan: app.telemetry.message("plan") == p, step=app.render_frame), f"plan {t}"
            show(t, contact)
            phases[t] = app.flip_phase()
        assert phases == {
            50.1: "idle", 50.25: "waiting", 50.3: "prepare", 50.45: "prepare", 50.6: "boost", 50.7: "boost",
            50.8: "turn", 50.9: "turn", 51.0: "turn", 51.3: "done",
        }  # fmt: skip
        times, *series = app.windows["attitude"].columns()  # tilt, tilt ref, heading, heading ref (deg)
        tilt_ref = dict(zip(times.round(3).tolist(), series[1].tolist(), strict=True))
        assert all(tilt_ref[t] == pytest.approx(0.0, abs=1e-6) for t in (50.25, 50.3, 50.45, 50.6, 50.7, 50.8))
        assert tilt_ref[50.9] > 5.0 and tilt_ref[51.0] > tilt_ref[50.9]
        for _ in range(4):
            app.render_frame()
        assert "**Flip**: done" in app.status_md.content
    finally:
        sub.close()


def test_gate_hands_control_to_one_operator_at_a_time() -> None:
    gate = OperatorGate("right-token")
    assert gate.unlock(1, "wrong-token") is Unlock.BAD_TOKEN
    assert not gate.is_operator(1)
    assert gate.unlock(1, "right-token", "ann") is Unlock.GRANTED
    assert gate.unlock(1, "right-token") is Unlock.ALREADY_HELD
    assert gate.unlock(2, "right-token", "bob") is Unlock.HELD_BY_OTHER
    assert gate.holder is not None and gate.holder.name == "ann"
    assert not gate.release(2)
    assert gate.release(1)  # what a disconnect does
    assert gate.unlock(2, "right-token", "bob") is Unlock.GRANTED
    assert gate.is_operator(2) and not gate.is_operator(1) and not gate.is_operator(None)
    nobody = OperatorGate(None)
    assert nobody.unlock(1, "") is Unlock.NO_TOKEN_CONFIGURED and not nobody.configured


# --------------------------------------------------------------------------- commands


def test_estop_works_for_a_viewer_and_shows_the_reply(
    app: DashboardApp, sessions: tuple[zenoh.Session, zenoh.Session]
) -> None:
    estop = Queryable(app, sessions[1], "estop", CommandReply(ok=True, state="FAULT"))
    try:
        result = app.send_command(999, "estop")
        assert result.ok and result.reply is not None and result.reply.state == "FAULT"
        assert len(estop.requests) == 1 and estop.requests[0].token == ""
        assert "estop: ok (state FAULT)" in app.last_command
        assert "estop: ok (state FAULT)" in app.commands_md.content
    finally:
        estop.close()


def test_command_errors_and_silence_are_reported(
    app: DashboardApp, sessions: tuple[zenoh.Session, zenoh.Session], operator: int
) -> None:
    silent = app.send_command(operator, "disarm")
    assert not silent.ok and "nobody answered" in silent.message and "cmd/disarm" in silent.message
    reset = Queryable(app, sessions[1], "reset", CommandReply(ok=False, error="drive 2 still in fault"))
    try:
        answer = app.send_command(operator, "reset")
        assert not answer.ok and "drive 2 still in fault" in answer.message
        assert "drive 2 still in fault" in app.commands_md.content
    finally:
        reset.close()


def test_tuning_sends_bounded_weights(
    app: DashboardApp, sessions: tuple[zenoh.Session, zenoh.Session], operator: int
) -> None:
    q = Queryable(app, sessions[1], "set_params", CommandReply(ok=True))
    try:
        bound = app.cfg.tuning["position"]
        result = app.send_tuning(operator, {"position": bound.max * 10, "orientation": -5.0, "unknown": 1.0})
        assert result.ok
        assert q.requests[0].params == {"weights.position": bound.max, "weights.orientation": 0.0}
    finally:
        q.close()


def test_preflight_panel_shows_the_newest_result_escaped(
    app: DashboardApp, sessions: tuple[zenoh.Session, zenoh.Session]
) -> None:
    assert "no preflight this session" in app.preflight_md.content
    failed = Preflight(
        passed=False,
        profile="hardware",
        duration=2.5,
        checks=(
            PreflightCheck(name="bus", passed=True, value="4 drives", expected="4 drives"),
            PreflightCheck(
                name="imu<b>",
                passed=False,
                value="0 Hz | none",
                expected=">= 200 Hz",
                hint="<script>x</script> check the VN-100 cable",
            ),
            PreflightCheck(name="mocap", passed=True, skipped=True),
        ),
    )
    publisher = sessions[1].declare_publisher(topics.key(ROBOT_ID, "preflight"))
    try:
        subscribed_key = topics.key(ROBOT_ID, "preflight")

        def publish_and_render() -> None:
            publisher.put(encode(failed))
            app.render_frame()

        assert wait_until(
            lambda: "FAILED" in app.preflight_md.content,
            step=publish_and_render,
        ), f"{subscribed_key}: the panel never showed the preflight: {app.preflight_md.content}"
        text = app.preflight_md.content
        assert "| ✓ | bus | 4 drives | 4 drives |" in text
        assert "| ✗ | imu&lt;b&gt; | 0 Hz &#124; none | &gt;= 200 Hz |" in text
        assert "(skipped)" in text and "profile hardware, 2.5 s" in text
        assert "- ✗ **imu&lt;b&gt;**: &lt;script&gt;x&lt;/script&gt; check the VN-100 cable" in text
        assert "<script>" not in text and "<b>" not in text
        assert "bus**:" not in text  # a passed check has no hint line
        assert PREFLIGHT_RULE not in text  # the default limits profile is not the hardware one
    finally:
        publisher.undeclare()


def test_preflight_panel_on_hardware_states_the_arming_rule() -> None:
    assert preflight_text(None, hardware=True).endswith(f"*{PREFLIGHT_RULE}*")
    assert preflight_text(None, hardware=False) == "**Preflight**: no preflight this session"
    passed = preflight_text(Preflight(passed=True, checks=(PreflightCheck(name="bus", passed=True),)), hardware=True)
    assert passed.startswith("**Preflight**: passed ✓") and PREFLIGHT_RULE in passed
    assert "| ✓ | bus | — | — |" in passed


def test_arm_carries_the_preflight_override(
    app: DashboardApp, sessions: tuple[zenoh.Session, zenoh.Session], operator: int
) -> None:
    arm = Queryable(app, sessions[1], "arm", CommandReply(ok=True, state="ARMED"))
    try:
        assert app.send_command(operator, "arm", override_preflight="bus checked by hand, IMU replaced").ok
        assert app.send_command(operator, "arm").ok
        assert [r.override_preflight for r in arm.requests] == ["bus checked by hand, IMU replaced", ""]
        too_long = app.send_command(operator, "arm", override_preflight="x" * 2000)
        assert not too_long.ok and "at most 1024" in too_long.message and len(arm.requests) == 2
    finally:
        arm.close()


# --------------------------------------------------------------------------- config, windows, CLI


def test_config_defaults_token_and_tuning(monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = load_dashboard_config()
    assert cfg.host == "127.0.0.1" and cfg.port == 8080 and cfg.robot_id == "archer"
    assert cfg.rates.scene_hz >= 30.0
    assert load_dashboard_config(port=9001, robot_id="r2").port == 9001
    monkeypatch.delenv(OPERATOR_TOKEN_ENV, raising=False)
    assert resolve_operator_token(cfg) is None
    assert resolve_operator_token(cfg, {OPERATOR_TOKEN_ENV: "long-enough"}) == "long-enough"
    with pytest.raises(DashboardError, match="at least"):
        resolve_operator_token(cfg, {OPERATOR_TOKEN_ENV: "short"})
    defaults = tuning_defaults(cfg.tuning)
    mpc_position = load_mpc_config().weights.position
    assert defaults["position"] == cfg.tuning["position"].clamp(mpc_position) and set(defaults) == set(cfg.tuning)
    assert TuningBound(min=0.0, max=1.0, step=0.1).clamp(math.nan) == 0.0
    with pytest.raises(ValueError):
        DashboardConfig(limits="moon")


def test_window_slides_and_resets() -> None:
    w = Window(1, capacity=50, span_s=1.0)
    for i in range(40):
        w.append(i * 0.1, (float(i),))
    t, v = w.columns()
    assert t[0] == pytest.approx(2.9) and t[-1] == pytest.approx(3.9) and v[-1] == 39.0
    w.append(0.0, (1.0,))  # the robot clock restarted
    assert len(w) == 1


def test_cli_registers_dashboard_and_refuses_a_taken_port() -> None:
    assert "dashboard" in COMMAND_MODULES
    parser = argparse.ArgumentParser(prog="archer")
    dashboard_command.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["dashboard", "--port", "9999", "--robot", "r1", "--zenoh-config", "x.json5"])
    assert args.port == 9999 and args.robot == "r1" and args.zenoh_config == "x.json5" and args.host is None
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        args = parser.parse_args(["dashboard", "--port", str(port), "--endpoint", f"tcp/127.0.0.1:{free_port()}"])
        with pytest.raises(DashboardError, match=f"port {port} on 127.0.0.1 is already in use"):
            args.func(args)


def test_cli_tls_flags_allow_beyond_loopback_only_with_both(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    parser = argparse.ArgumentParser(prog="archer")
    dashboard_command.register(parser.add_subparsers(dest="command"))
    cert, key = tmp_path / "d.crt", tmp_path / "d.key"
    endpoint = ["--endpoint", f"tcp/127.0.0.1:{free_port()}", "--port", str(free_port())]
    args = parser.parse_args(["dashboard", "--host", "192.0.2.7", *endpoint])
    with pytest.raises(DeployError, match=r"host 192\.0\.2\.7: refusing to serve beyond loopback without TLS"):
        args.func(args)
    args = parser.parse_args(["dashboard", "--host", "192.0.2.7", "--tls-cert", str(cert), *endpoint])
    with pytest.raises(DeployError, match="--tls-cert without --tls-key"):
        args.func(args)
    args = parser.parse_args(["dashboard", "--tls-key", str(key), *endpoint])
    with pytest.raises(DeployError, match="--tls-key without --tls-cert"):
        args.func(args)
    args = parser.parse_args(["dashboard", "--tls-cert", str(cert), "--tls-key", str(key), *endpoint])
    assert (args.tls_cert, args.tls_key) == (cert, key)
    # files that do not exist: refused before Zenoh, naming them
    with pytest.raises(DashboardError, match=re.escape(f"TLS certificate {cert}")):
        args.func(args)
    with caplog.at_level("WARNING", logger="deploy.commands.dashboard"):
        assert dashboard_command.serving_tls("192.0.2.7", cert, key) == (cert, key)
    assert "beyond loopback, over TLS" in caplog.text
    assert dashboard_command.serving_tls("127.0.0.1", None, None) is None
    assert dashboard_command.serving_tls("localhost", cert, key) == (cert, key)


def test_dashboard_serves_https_with_a_certificate(
    tmp_path: Path, sessions: tuple[zenoh.Session, zenoh.Session], robot: Robot
) -> None:
    ca = certs.make_ca(tmp_path / "ca", days=2)
    served = certs.issue(ca, tmp_path, "dashboard", "archer-dashboard", ip_addresses=["127.0.0.1"], days=2)
    cfg = load_dashboard_config(port=free_port(), robot_id="tlstest")
    dash = DashboardApp(sessions[0], cfg, robot, operator_token=None, tls=(served.cert, served.key))
    dash.start(render_thread=False)
    try:
        assert dash.url == f"https://127.0.0.1:{cfg.port}"
        context = ssl.create_default_context(cafile=str(ca.cert))
        with urllib.request.urlopen(f"{dash.url}/", timeout=10, context=context) as page:
            assert page.status == 200
    finally:
        dash.stop()
