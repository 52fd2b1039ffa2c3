"""The lowlevel node never waits on the network: a hung subscriber, a giant plan, a shutdown whose publish fails.

Real Zenoh on loopback, the real MuJoCo twin in real time, a real peer process that stops reading.
"""

from __future__ import annotations

import itertools
import subprocess
import sys
import threading
import time
from collections.abc import Callable

import msgspec
import pytest
import zenoh
from support import free_port

from core import messages, topics
from core.params import Robot
from deploy.zenoh_session import open_session
from lowlevel.config import load_lowlevel_config
from lowlevel.errors import LowlevelError
from lowlevel.loop import LowlevelLoop
from lowlevel.node import LowlevelNode
from lowlevel.publisher import Handoff
from sim.twin_backend import TwinBackend

ROBOT_ID = "handoff"
DEADLINE = 30.0  # s: bound on waiting for an asynchronous event (never asserted as a duration)
#: Knots of the giant plan (as measured in the issue: 600 000 knots, ~38 MB, held the loop 0.53 s).
GIANT_KNOTS = 600_000
#: s: no loop period nor ``state`` gap may reach this (the test's docstring says why this value).
STALL_BOUND_S = 0.5

#: A peer that subscribes everything of the robot with a 4 kB socket receive buffer, and whose
#: callback blocks forever at the first sample: it stops reading its link (prints "hung" then).
HUNG_PEER = r"""
import json, sys, threading, time, zenoh
endpoint, key = sys.argv[1], sys.argv[2]
table = {"mode": "peer", "listen": {"endpoints": []}, "connect": {"endpoints": [endpoint + "#so_rcvbuf=4096"]},
         "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
         "transport": {"link": {"rx": {"buffer_size": 4096}}}}
session = zenoh.open(zenoh.Config.from_json5(json.dumps(table)))
hang = threading.Event()
def on_sample(sample):
    print("hung", flush=True)
    hang.wait()
session.declare_subscriber(key, on_sample)
print("ready", flush=True)
time.sleep(3600)
"""


def wait_until(condition: Callable[[], bool], what: str) -> None:
    end = time.monotonic() + DEADLINE
    while not condition():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.01)


def _read_line(proc: subprocess.Popen[str], expected: str) -> None:
    """Wait for the line ``expected`` on the peer's stdout (a reader thread: readline would block for ever)."""
    got: list[str] = []
    reader = threading.Thread(target=lambda: got.append((proc.stdout.readline() if proc.stdout else "").strip()))
    reader.daemon = True
    reader.start()
    reader.join(DEADLINE)
    assert got == [expected], f"hung peer: expected {expected!r}, got {got!r} (exit code {proc.poll()})"


def _giant_plan_payload(knots: int) -> bytes:
    """A valid (and long stale) ``Plan`` of ``knots`` knots, encoded: ~64 bytes a knot."""
    builtins = {
        "t": 0.0,
        "times": [1e-3 * k for k in range(knots)],
        "modes": ["flight"] * knots,
        "positions": [[0.0, 0.0, 0.55]] * knots,
        "quats_wxyz": [[1.0, 0.0, 0.0, 0.0]] * knots,
        "velocities": [[0.0, 0.0, 0.0]] * knots,
        "angular_velocities_body": [[0.0, 0.0, 0.0]] * knots,
        "inputs": [[0.0, 0.0, 0.0]] * (knots - 1),
        "status": "solved",
        "deadline": 0.03,
    }
    payload = msgspec.json.encode(builtins)
    messages.decode(msgspec.json.encode({**builtins, **_short(builtins)}), messages.Plan)  # the fields are a Plan's
    return payload


def _short(builtins: dict[str, object]) -> dict[str, object]:
    """The same plan cut to 3 knots (to check the giant one's fields decode as a ``Plan``)."""
    cut = {k: v[:3] for k, v in builtins.items() if isinstance(v, list)}
    cut["inputs"] = cut["inputs"][:2]  # type: ignore[index]
    return cut


def test_a_hung_subscriber_and_a_giant_plan_never_stall_the_loop(robot: Robot) -> None:
    """The loop keeps its period while a peer stops reading and a 38 MB plan arrives.

    Before the hand-off, ``lowlevel/status`` was a BLOCK put on the loop thread: once the hung
    peer's queue is full it waits Zenoh's ``block.wait_before_close`` (5 s) and the loop stops for
    that long; decoding the giant plan on the Zenoh thread held the GIL ~0.5 s. Asserted
    structurally: the status *lane* (not the loop thread) is the one inside Zenoh's ``put`` while
    the loop keeps cycling, the hand-off's drop counter rises and reaches ``LowlevelStatus``, the
    plan is refused unread, a healthy subscriber keeps receiving ``state``, nothing FAULTs. The
    time bounds, :data:`STALL_BOUND_S` on the loop's own period max over the whole run (robot time of
    a twin that catches up every missed step) and on the ``state`` gaps at the healthy subscriber, sit
    between this VM's stalls (30–70 ms, 108 ms seen with this test among others at load 4.4) and the
    failures: 5000 ms for the hung peer, 530 ms (issue) to 2700 ms (here) for the plan's decode.
    """
    # The node's listener sends through a 4 kB socket buffer: the hung peer's queue fills in ~1 s.
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = load_lowlevel_config(overrides=["lowlevel.stats_window=100000"])  # the whole run's periods
    payload = _giant_plan_payload(GIANT_KNOTS)  # built before the loop runs: it holds the GIL ~0.1 s
    assert len(payload) > 100 * messages.PAYLOAD_BYTES_MAX["Plan"]
    node_endpoint = f"{endpoint}#so_sndbuf=4096"
    with open_session(endpoint=node_endpoint) as node_session, open_session(endpoint=endpoint) as healthy:
        arrivals: list[float] = []
        statuses: list[messages.LowlevelStatus] = []
        healthy.declare_subscriber(topics.key(ROBOT_ID, "state"), lambda s: arrivals.append(time.monotonic()))
        healthy.declare_subscriber(
            topics.key(ROBOT_ID, "lowlevel_status"),
            lambda s: statuses.append(messages.decode(s.payload.to_bytes(), messages.LowlevelStatus)),
        )
        block = zenoh.CongestionControl.BLOCK
        plans = healthy.declare_publisher(topics.key(ROBOT_ID, "plan"), congestion_control=block)
        prefix = topics.key(ROBOT_ID, "state").rsplit("/", 1)[0]
        hung = subprocess.Popen(
            [sys.executable, "-c", HUNG_PEER, endpoint, f"{prefix}/**"], stdout=subprocess.PIPE, text=True
        )
        try:
            _read_line(hung, "ready")
            backend = TwinBackend(robot, realtime=True, max_catchup=10**9)  # a stall shows whole in robot time
            loop = LowlevelLoop(robot, config, backend, autostart=True)
            node = LowlevelNode(loop, node_session, robot_id=ROBOT_ID)
            thread = threading.Thread(target=node.run, daemon=True)
            thread.start()
            _read_line(hung, "hung")
            # The status queue (8 deep, 20 Hz) overflows only behind a put that waited ≥ 0.4 s in Zenoh.
            wait_until(lambda: node.handoff.dropped["lowlevel_status"] > 0, "the status queue to drop its oldest")
            assert "lowlevel_status" in node.handoff.busy()
            cycles = loop.controller.cycles
            wait_until(lambda: loop.controller.cycles > cycles + 200, "the loop to cycle while the status put waits")
            assert "lowlevel_status" in node.handoff.busy()  # the same put: Zenoh waits 5 s before closing the link

            plans.put(payload)
            wait_until(lambda: node.decode_errors >= 1, "the giant plan to be refused")
            assert loop.plan_errors == 1

            wait_until(lambda: any(s.publish_dropped > 0 for s in statuses), "a status reporting the drops")
            n = len(arrivals)
            wait_until(lambda: len(arrivals) > n + 100, "state to keep flowing")
            node.stop()
            thread.join(DEADLINE)
            assert not thread.is_alive()
            node.close(flush_timeout=0.1)
        finally:
            hung.kill()
            hung.wait()
    stats = loop.controller.loop_stats()
    assert stats.cycles > 2000
    assert stats.period_ms_max < 1e3 * STALL_BOUND_S, stats
    gaps = [b - a for a, b in itertools.pairwise(arrivals)]
    assert max(gaps) < STALL_BOUND_S, f"state stream stalled {max(gaps):.3f} s"
    assert all(s.state == "ARMED" for s in statuses[:-1]), sorted({s.state for s in statuses})
    assert "FAULT" not in {s.state for s in statuses}


class _ClosingBackend(TwinBackend):
    """The twin, recording the shutdown calls the node makes on it."""

    def __init__(self, robot: Robot) -> None:
        super().__init__(robot, realtime=False)
        self.calls: list[str] = []

    def set_enabled(self, enabled: bool) -> None:
        self.calls.append(f"set_enabled({enabled})")
        super().set_enabled(enabled)

    def close(self) -> None:
        super().close()
        self.calls.append("close")


def test_a_publish_failing_at_shutdown_still_disables_the_drives_and_closes_the_backend(robot: Robot) -> None:
    """The session closes under a running node: its last status cannot go out, yet torque goes off first
    and the backend is closed (before, the failing put skipped ``backend.close()``)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(endpoint=endpoint)
    backend = _ClosingBackend(robot)
    loop = LowlevelLoop(robot, load_lowlevel_config(), backend, autostart=True)
    node = LowlevelNode(loop, session, robot_id=ROBOT_ID)
    failures: list[BaseException] = []

    def run() -> None:
        try:
            node.run(duration=1e9)
        except BaseException as exc:  # what run raised, asserted below
            failures.append(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    wait_until(lambda: node.counts["lowlevel_status"] > 0, "the first status")
    session.close()
    time.sleep(0.2)  # some statuses are put on the closed session
    loop.status = _raises  # type: ignore[method-assign]  # the last status cannot even be built
    node.stop()
    thread.join(DEADLINE)
    assert not thread.is_alive()
    assert "close" in backend.calls, backend.calls
    assert backend.calls[-1] == "close" and backend.calls.index("set_enabled(False)") < backend.calls.index("close")
    assert loop.supervisor.state == "IDLE"
    assert len(failures) == 1 and isinstance(failures[0], LowlevelError), failures
    assert "1 step(s) failed" in str(failures[0])
    assert node.handoff.errors["lowlevel_status"] > 0  # the puts on the closed session failed on their lane
    node.close(flush_timeout=0.1)  # entities of a closed session: logged, not raised


def _raises() -> messages.LowlevelStatus:
    raise zenoh.ZError("session closed")


def test_handoff_drops_the_oldest_and_counts_it() -> None:
    gate = threading.Event()
    sent: list[bytes] = []

    class Slow:
        def put(self, payload: bytes) -> None:
            gate.wait()
            sent.append(payload)

    handoff = Handoff({"state": Slow()}, depth=2)
    assert handoff.put("state", b"0")
    wait_until(lambda: handoff.busy() == ["state"], "the lane to take the first payload")
    assert handoff.put("state", b"1") and handoff.put("state", b"2")
    assert not handoff.put("state", b"3")  # full: b"1" goes
    assert handoff.dropped == {"state": 1}
    gate.set()
    assert handoff.close(timeout=DEADLINE)
    assert sent == [b"0", b"2", b"3"]
    assert handoff.published == {"state": 3}
    with pytest.raises(LowlevelError, match=r"no publisher for key 'plan'"):
        handoff.put("plan", b"")
    with pytest.raises(LowlevelError, match="depth must be"):
        Handoff({}, depth=0)
