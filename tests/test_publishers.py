"""Wire publishers take congestion control and priority from the topic table (core/publishers.py).

The behaviour test makes the stall the module's docstring describes, deterministically: a real
peer process stops reading; a BLOCK ``lowlevel/status`` put fills its link's queue and waits in it
(``block.wait_before_close`` raised to :data:`WAIT_BEFORE_CLOSE_S` here); then a ``state`` put. At
the same priority as the status (what every publisher had before) the ``state`` put is still
inside Zenoh long after; at the table's priority it returns at once.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from support import free_port
from test_lowlevel_handoff import HUNG_PEER, _read_line

from core import topics
from core.publishers import CONGESTION, PRIORITY, declare_publisher
from deploy.zenoh_session import loopback_config

ROBOT_ID = "lanes"
#: s a BLOCK put waits in a full queue before Zenoh gives up (default 5 s; longer here for the margin).
WAIT_BEFORE_CLOSE_S = 8.0
#: s a put that does not wait behind the BLOCK one is given to return (it takes about a millisecond).
RETURN_BOUND_S = 2.0
DEADLINE_S = 30.0  # bound on waiting for the status lane to get stuck (never asserted as a duration)


def test_every_topic_is_declared_with_its_tables_congestion_and_priority() -> None:
    assert PRIORITY["drop"] != PRIORITY["block"]
    session = zenoh.open(loopback_config([], []))
    try:
        for name, topic in topics.TOPICS.items():
            publisher = declare_publisher(session, ROBOT_ID, name)
            assert str(publisher.key_expr) == topic.key(ROBOT_ID)
            assert publisher.congestion_control == CONGESTION[topic.congestion], name
            assert publisher.priority == PRIORITY[topic.congestion], name
            publisher.undeclare()
        with pytest.raises(KeyError, match="unknown; topics: state"):
            declare_publisher(session, ROBOT_ID, "sate")
    finally:
        session.close()


def _timed_put(publisher: zenoh.Publisher, payload: bytes, done: list[float]) -> threading.Thread:
    def put() -> None:
        start = time.monotonic()
        publisher.put(payload)
        done.append(time.monotonic() - start)

    thread = threading.Thread(target=put, daemon=True)
    thread.start()
    return thread


def test_a_state_put_never_waits_behind_a_status_put_stuck_at_a_hung_peer() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = loopback_config([f"{endpoint}#so_sndbuf=4096"], [])
    wait_us = int(WAIT_BEFORE_CLOSE_S * 1e6)
    config.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close", str(wait_us))
    session = zenoh.open(config)
    prefix = topics.robot_prefix(ROBOT_ID)
    hung = subprocess.Popen(
        [sys.executable, "-c", HUNG_PEER, endpoint, f"{prefix}/**"], stdout=subprocess.PIPE, text=True
    )
    try:
        _read_line(hung, "ready")
        status = declare_publisher(session, ROBOT_ID, "lowlevel_status")
        state = declare_publisher(session, ROBOT_ID, "state")
        same_lane = session.declare_publisher(
            topics.key(ROBOT_ID, "state"),
            congestion_control=zenoh.CongestionControl.DROP,
            priority=PRIORITY["block"],
        )
        end = time.monotonic() + DEADLINE_S
        while not status.matching_status.matching:  # the peer's subscriber has reached this session
            assert time.monotonic() < end, "the hung peer's subscriber never reached the session"
            time.sleep(0.01)
        status.put(b"first")  # the peer's callback hangs on it and stops reading the link
        _read_line(hung, "hung")
        # Fill the link with status puts until one waits in the full queue.
        big = b"s" * 65_000
        end = time.monotonic() + DEADLINE_S
        while True:
            assert time.monotonic() < end, "no status put ever waited: the hung peer's link never filled"
            stuck: list[float] = []
            lane = _timed_put(status, big, stuck)
            lane.join(0.5)
            if lane.is_alive():
                break
        # The status lane is inside Zenoh, holding its queue: a state put at that priority waits behind it ...
        blocked: list[float] = []
        behind = _timed_put(same_lane, b"state at the status's priority", blocked)
        behind.join(RETURN_BOUND_S)
        assert behind.is_alive() and lane.is_alive(), "the same-priority put did not wait: the test shows nothing"
        # ... and a state put at the table's priority returns at once (dropped or sent: never waiting).
        returned: list[float] = []
        _timed_put(state, b"state at its own priority", returned).join(RETURN_BOUND_S)
        assert returned, f"the state put waited ≥ {RETURN_BOUND_S:g} s behind the stuck status put"
        assert lane.is_alive(), "the status put gave up before the state put was tried"
        behind.join(WAIT_BEFORE_CLOSE_S + DEADLINE_S)
        lane.join(WAIT_BEFORE_CLOSE_S + DEADLINE_S)
    finally:
        hung.kill()
        hung.wait()
        session.close()


def test_no_module_declares_a_publisher_outside_the_table() -> None:
    """Every publisher comes from :func:`declare_publisher` (``archer replay``'s channels take their topic's
    congestion and priority by hand: it may replay a "drop" topic lossless)."""
    root = Path(__file__).resolve().parent.parent
    allowed = {root / "core" / "publishers.py", root / "deploy" / "replay.py"}
    found = [
        f"{path.relative_to(root)}:{number}"
        for package in ("core", "lowlevel", "service", "sim", "hil", "dashboard", "deploy")
        for path in sorted((root / package).rglob("*.py"))
        if path not in allowed
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
        if ".declare_publisher(" in line
    ]
    assert not found, f"declare wire publishers with core.publishers.declare_publisher: {found}"
