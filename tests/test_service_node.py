"""The service process logic: it survives a failing MPC update and keeps planning."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import msgspec
import pytest
import zenoh
from support import free_port, still_state

from core import messages, topics
from core.params import Robot
from deploy.zenoh_session import open_session
from service.config import load_mpc_config
from service.node import ServiceNode, apply_params
from service.settings import load_service_settings, starting_at

ROBOT_ID = "svcnode"


def _state(seq: int, t: float) -> messages.State:
    return still_state(t, seq)


def test_a_trajectory_sent_with_t0_zero_starts_at_its_arrival() -> None:
    traj = messages.Trajectory(kind="square", size=1.0, center=(0.0, 0.0))
    moved = starting_at(messages.Setpoint(position=(0.0, 0.0), trajectory=traj), 12.5)
    assert moved.trajectory is not None and moved.trajectory.t0 == 12.5
    timed = messages.Setpoint(position=(0.0, 0.0), trajectory=msgspec.structs.replace(traj, t0=3.0))
    assert starting_at(timed, 12.5) is timed  # the sender said when
    hold = messages.Setpoint(position=(0.0, 0.0))
    assert starting_at(hold, 12.5) is hold


def test_setpoint_checks_and_param_bounds() -> None:
    settings = load_service_settings()
    assert settings.setpoints.refusal(messages.Setpoint(position=(0.5, 0.0))) is None
    reason = settings.setpoints.refusal(messages.Setpoint(position=(9.0, 0.0)))
    assert reason is not None and "workspace" in reason
    square = messages.Setpoint(
        position=(4.5, 0.0), trajectory=messages.Trajectory(kind="square", size=1.0, center=(4.5, 0.0))
    )
    assert "trajectory x" in (settings.setpoints.refusal(square) or "")
    period = 1.0 / settings.setpoints.max_rate_hz
    ok = messages.Setpoint(position=(0.5, 0.0))
    assert settings.setpoints.refusal(ok, since_last_s=0.5 * period) == (
        f"rate limit: more than {settings.setpoints.max_rate_hz:g} setpoints/s"
    )
    assert settings.setpoints.refusal(ok, since_last_s=1.01 * period) is None
    far = messages.Setpoint(position=(9.0, 0.0))  # the rate limit is checked first, as the service does
    assert "rate limit" in (settings.setpoints.refusal(far, since_last_s=0.0) or "")
    config = load_mpc_config()
    new, changes = apply_params(config, {"weights.position": 12.0}, settings)
    assert new.weights.position == 12.0 and changes == [("weights.position", config.weights.position, 12.0)]
    with pytest.raises(ValueError, match="outside its bounds"):
        apply_params(config, {"weights.position": 1e6}, settings)
    with pytest.raises(ValueError, match="not live-tunable"):
        apply_params(config, {"horizon": 5.0}, settings)


def test_a_failing_update_is_reported_and_the_service_keeps_planning(
    robot: Robot, monkeypatch: pytest.MonkeyPatch
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(endpoint=endpoint) as client, open_session(endpoint=endpoint) as service_session:
        plans: list[messages.Plan] = []
        stats: list[messages.MpcStats] = []
        client.declare_subscriber(
            topics.key(ROBOT_ID, "plan"), lambda s: plans.append(messages.decode(s.payload.to_bytes(), messages.Plan))
        )
        client.declare_subscriber(
            topics.key(ROBOT_ID, "mpc_stats"),
            lambda s: stats.append(messages.decode(s.payload.to_bytes(), messages.MpcStats)),
        )
        node = ServiceNode(robot, load_mpc_config(), load_service_settings(), service_session, robot_id=ROBOT_ID)
        real_update = node.mpc.update
        calls = {"n": 0}

        def failing_once(state: Any, reference: Any) -> Any:
            calls["n"] += 1
            if calls["n"] == 1:
                raise ArithmeticError("injected solver failure")
            return real_update(state, reference)

        monkeypatch.setattr(node.mpc, "update", failing_once)
        thread = threading.Thread(target=node.run, kwargs={"duration": 60.0}, daemon=True)
        thread.start()
        try:
            pub = client.declare_publisher(topics.key(ROBOT_ID, "state"))
            deadline = time.monotonic() + 30.0
            seq = 0
            while time.monotonic() < deadline and not plans:
                seq += 1
                pub.put(messages.encode(_state(seq, 0.005 * seq)))
                time.sleep(0.005)
            assert plans, "no plan after the failed update"
            assert thread.is_alive()
        finally:
            node.stop()
            thread.join(timeout=10.0)
            node.close()
        errors = [s for s in stats if s.status.startswith("error")]
        assert errors and "injected solver failure" in errors[0].status and errors[0].flagged
        assert node.counts["update_errors"] == 1
        assert plans[0].state_seq > errors[0].state_seq


def test_callbacks_never_wait_for_a_running_update_and_set_params_applies_at_the_next(
    robot: Robot, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A state, a set_params request and its reply all go through while an update is stuck in
    its solve; the new weight is in force from the next update on, not mid-solve."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(endpoint=endpoint) as client, open_session(endpoint=endpoint) as service_session:
        node = ServiceNode(robot, load_mpc_config(), load_service_settings(), service_session, robot_id=ROBOT_ID)
        real_update = node.mpc.update
        in_update, release = threading.Event(), threading.Event()
        weights_seen: list[float] = []

        def slow_update(state: Any, reference: Any) -> Any:
            weights_seen.append(node.mpc.config.weights.position)
            in_update.set()
            release.wait(timeout=30.0)
            return real_update(state, reference)

        monkeypatch.setattr(node.mpc, "update", slow_update)
        thread = threading.Thread(target=node.run, kwargs={"duration": 60.0}, daemon=True)
        thread.start()
        pub = client.declare_publisher(topics.key(ROBOT_ID, "state"))
        try:
            seq = 0
            while not in_update.is_set() and seq < 3000:
                seq += 1
                pub.put(messages.encode(_state(seq, 0.005 * seq)))
                time.sleep(0.01)
            assert in_update.is_set(), "the service never started an update"
            pub.put(messages.encode(_state(10_000, 100.0)))  # arrives mid-solve
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline and (node._state is None or node._state.seq != 10_000):
                time.sleep(0.01)
            assert node._state is not None and node._state.seq == 10_000, "the state callback waited"
            old = node.mpc.config.weights.position
            request = messages.CommandRequest(params={"weights.position": old + 1.0}, operator="test")
            replies = list(
                client.get(topics.cmd_key(ROBOT_ID, "set_params"), payload=messages.encode(request), timeout=5.0)
            )
            assert replies and replies[0].ok is not None, "no set_params reply while the update ran"
            reply = messages.decode(replies[0].ok.payload.to_bytes(), messages.CommandReply)
            assert reply.ok, reply.error
            assert node.mpc.config.weights.position == old  # not applied mid-solve
            release.set()
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline and old + 1.0 not in weights_seen:
                seq += 1
                pub.put(messages.encode(_state(20_000 + seq, 100.0 + 0.01 * seq)))
                time.sleep(0.01)
            assert weights_seen[0] == old and old + 1.0 in weights_seen
        finally:
            release.set()
            node.stop()
            thread.join(timeout=10.0)
            node.close()


class _Judged:
    """A running :class:`ServiceNode` fed still states by a client, with its ``mpc/stats`` collected."""

    def __init__(self, node: ServiceNode, client: zenoh.Session) -> None:
        self.node = node
        self.stats: list[messages.MpcStats] = []
        client.declare_subscriber(
            topics.key(ROBOT_ID, "mpc_stats"),
            lambda s: self.stats.append(messages.decode(s.payload.to_bytes(), messages.MpcStats)),
        )
        self._states = client.declare_publisher(topics.key(ROBOT_ID, "state"))
        self._setpoints = client.declare_publisher(topics.key(ROBOT_ID, "setpoint"))
        self._seq = 0

    def tick(self) -> None:
        """One state, 5 ms of robot time after the last."""
        self._seq += 1
        self._states.put(messages.encode(_state(self._seq, 0.005 * self._seq)))
        time.sleep(0.02)

    def until(self, verdict: tuple[str, int], send: messages.Setpoint) -> bool:
        """Send ``send`` (again every 0.2 s: slower than the 20 Hz rate limit, until the declarations have
        propagated) while ticking, until ``mpc/stats`` carries ``verdict`` (setpoint_status, setpoint_seq)."""
        deadline = time.monotonic() + 30.0
        sent_at = -1.0
        while time.monotonic() < deadline:
            if time.monotonic() - sent_at > 0.2:
                self._setpoints.put(messages.encode(send))
                sent_at = time.monotonic()
            self.tick()
            if any((s.setpoint_status, s.setpoint_seq) == verdict for s in self.stats[-5:]):
                return True
        return False


@contextmanager
def _judging_service(robot: Robot) -> Iterator[_Judged]:
    """A service node on a private loopback port, run on a thread for up to 60 s, and its client."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(endpoint=endpoint) as client, open_session(endpoint=endpoint) as service_session:
        node = ServiceNode(robot, load_mpc_config(), load_service_settings(), service_session, robot_id=ROBOT_ID)
        judged = _Judged(node, client)
        thread = threading.Thread(target=node.run, kwargs={"duration": 60.0}, daemon=True)
        thread.start()
        try:
            yield judged
        finally:
            node.stop()
            thread.join(timeout=10.0)
            node.close()


def test_the_verdict_in_mpc_stats_names_the_setpoint_it_is_about(robot: Robot) -> None:
    """``MpcStats.setpoint_seq`` is the ``seq`` of the setpoint ``setpoint_status`` judges: accepted or refused."""
    with _judging_service(robot) as service:
        near = messages.Setpoint(seq=41, position=(0.5, 0.2))
        assert service.until(("accepted hold at (0.50, 0.20)", 41), near), service.stats[-1:]
        far = messages.Setpoint(seq=42, position=(50.0, -30.0))
        reason = load_service_settings().setpoints.refusal(far)
        assert service.until((f"refused: {reason}", 42), far), service.stats[-1:]


def test_a_flip_during_a_square_is_refused_with_a_reason_and_the_square_keeps_flying(robot: Robot) -> None:
    """Issue 23 item 6: a flip sent while a square runs is refused (the verdict in ``MpcStats``) and the
    square stays the reference; after a hold the same flip is accepted."""
    with _judging_service(robot) as service:
        node, stats = service.node, service.stats
        square = messages.Setpoint(
            seq=1, position=(0.0, 0.0), trajectory=messages.Trajectory(kind="square", size=0.5, period=8.0)
        )
        assert service.until(("accepted square at (0.00, 0.00)", 1), square), stats[-1:]
        flip = messages.Setpoint(seq=2, position=(0.0, 0.0), trajectory=messages.Trajectory(kind="flip"))
        reason = (
            "a flip during a square trajectory is refused: send a hold (the square repeats until a setpoint "
            "replaces it), then the flip"
        )
        assert service.until((f"refused: {reason}", 2), flip), stats[-1:]
        assert node._setpoint.seq == 1 and node._setpoint.trajectory is not None
        assert node._setpoint.trajectory.kind == "square"
        n_stats, deadline = len(stats), time.monotonic() + 30.0
        while len(stats) < n_stats + 3 and time.monotonic() < deadline:  # the square is what the MPC plans for
            service.tick()
        assert node._reference is not None and node._reference.setpoint.seq == 1
        assert service.until(("accepted hold at (0.00, 0.00)", 3), messages.Setpoint(seq=3, position=(0.0, 0.0)))
        flip = msgspec.structs.replace(flip, seq=4)
        assert service.until(("accepted flip at (0.00, 0.00)", 4), flip), stats[-1:]
        assert node.counts["setpoints_refused"] >= 1
