"""The service plans from the state that arrives at its tick, not from one that waited in the slot,
and reports its own stages (decode, wait, publish) in ``mpc/stats``."""

from __future__ import annotations

import statistics
import threading
import time

import msgspec
from support import free_port, still_state

from core import messages, topics
from core.params import Robot
from deploy.zenoh_session import open_session
from service.config import load_mpc_config
from service.node import SERVICE_STAGES, ServiceNode
from service.settings import load_service_settings

ROBOT_ID = "svcwait"
#: The MPC's period here (1 Hz) and the states' interval: a state waits in the slot between
#: 0 and 0.45 s before a tick that takes the newest one.
STATE_INTERVAL_S = 0.45


def _state(seq: int, t: float) -> messages.State:
    return still_state(t, seq)


def _run_service(
    robot: Robot, rate_hz: float, state_interval_s: float, states: int
) -> tuple[dict[int, float], list[tuple[float, messages.Plan]], dict[int, messages.MpcStats]]:
    """A service at ``rate_hz`` fed ``states`` states ``state_interval_s`` apart over real Zenoh
    sessions: the states' publication times by seq, the plans with their receive times, the
    stats by state seq."""
    settings = load_service_settings()
    settings = msgspec.structs.replace(settings, state=msgspec.structs.replace(settings.state, timeout_s=5.0))
    config = msgspec.structs.replace(load_mpc_config(), rate_hz=rate_hz)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    published: dict[int, float] = {}
    received: list[tuple[float, messages.Plan]] = []
    stats: dict[int, messages.MpcStats] = {}
    with open_session(endpoint=endpoint) as client, open_session(endpoint=endpoint) as service_session:
        client.declare_subscriber(
            topics.key(ROBOT_ID, "plan"),
            lambda s: received.append((time.monotonic(), messages.decode(s.payload.to_bytes(), messages.Plan))),
        )

        def on_stats(sample: object) -> None:
            msg = messages.decode(sample.payload.to_bytes(), messages.MpcStats)  # type: ignore[attr-defined]
            stats[msg.state_seq] = msg

        client.declare_subscriber(topics.key(ROBOT_ID, "mpc_stats"), on_stats)
        node = ServiceNode(robot, config, settings, service_session, robot_id=ROBOT_ID)
        thread = threading.Thread(target=node.run, kwargs={"duration": 60.0}, daemon=True)
        thread.start()
        try:
            pub = client.declare_publisher(topics.key(ROBOT_ID, "state"))
            start = time.monotonic()
            for seq in range(1, states + 1):
                time.sleep(max(start + state_interval_s * (seq - 1) - time.monotonic(), 0.0))
                published[seq] = time.monotonic()
                pub.put(messages.encode(_state(seq, state_interval_s * seq)))
            time.sleep(state_interval_s)
        finally:
            node.stop()
            thread.join(timeout=10.0)
            node.close()
    return published, received, stats


def test_the_service_plans_each_state_as_it_arrives_not_at_a_later_tick(robot: Robot) -> None:
    """At 1 Hz with a state every 0.45 s, a plan leaves within its own solve (plus the hops) of its
    state's publication: the loop waits for the state due at its tick and locks to the stream.
    Planning from the newest state at free-running ticks instead adds that state's age (uniform
    over 0–0.45 s) to most plans. The bound (50 ms beyond the solve) is ≥ 10× the hops here and
    under a tenth of that age's mean."""
    published, received, stats = _run_service(robot, 1.0, STATE_INTERVAL_S, 29)
    lags_s = [
        rx - published[plan.state_seq] - stats[plan.state_seq].solve_ms * 1e-3
        for rx, plan in received[1:]  # the first plan may come from a state that arrived before the loop
        if plan.state_seq in stats
    ]
    assert len(lags_s) >= 8, f"only {len(lags_s)} plans"
    assert statistics.median(lags_s) < 0.05, f"plan lags beyond the solve (s): {sorted(lags_s)}"
    for s in stats.values():
        assert set(SERVICE_STAGES) <= set(s.stages_ms), s.stages_ms


def test_locking_to_the_stream_keeps_the_rate(robot: Robot) -> None:
    """At 2 Hz with a state every 0.335 s (two thirds of a period, as a starved lowlevel's stream
    can be), the service still plans twice a second: ticking a period after each planned state's
    arrival instead would plan every second state, 1.5 Hz (12 plans in these 8 s instead of 16)."""
    interval_s, states = 0.335, 25
    _, received, _ = _run_service(robot, 2.0, interval_s, states)
    window_s = received[-1][0] - received[0][0]
    assert window_s > 0.8 * interval_s * states - 1.0, f"plans stopped early: {window_s:.2f} s"
    plans = len(received) - 1
    assert plans >= 0.9 * 2.0 * window_s, f"{plans} plans in {window_s:.2f} s at 2 Hz"
