"""``archer bench loop``: the lowlevel loop's real period at 1 kHz over the twin, with its Zenoh node.

The loop runs exactly as ``archer lowlevel --backend twin --autostart`` does
(:class:`lowlevel.node.LowlevelNode` publishing ``state``, ``truth`` and
``lowlevel/status`` on a private loopback Zenoh endpoint), ARMED with the robot on
its stand (no MPC: this measures the loop, not the plan). Each cycle's wall-clock
start is recorded; an overrun is a period longer than 1.5 nominal periods. ``handoff_dropped``:
payloads the node's publishing hand-off dropped, per key (:class:`lowlevel.publisher.Handoff`).
"""

from __future__ import annotations

import argparse
import threading
import time
from typing import Any

import numpy as np

from core.params import load_robot
from deploy.zenoh_session import free_loopback_port, open_session
from lowlevel.config import load_lowlevel_config
from lowlevel.loop import LowlevelLoop
from lowlevel.node import LowlevelNode
from sim.twin_backend import TwinBackend

#: A period above this many nominal periods is an overrun.
OVERRUN_FACTOR = 1.5


def run_loop(args: argparse.Namespace) -> dict[str, Any]:
    """Run the loop for ``args.seconds`` s of robot time; period percentiles (ms) and overrun fraction."""
    robot = load_robot(args.limits)
    config = load_lowlevel_config()
    backend = TwinBackend(robot, realtime=True)
    loop = LowlevelLoop(robot, config, backend, autostart=True)
    starts: list[float] = []
    cycle = loop.cycle

    def timed_cycle() -> Any:
        starts.append(time.monotonic())
        return cycle()

    loop.cycle = timed_cycle  # type: ignore[method-assign]
    with open_session(endpoint=f"tcp/127.0.0.1:{free_loopback_port()}") as session:
        node = LowlevelNode(loop, session, robot_id="bench")
        thread = threading.Thread(target=node.run, kwargs={"duration": float(args.seconds)})
        thread.start()
        thread.join()
        node.close()
    periods_ms = 1e3 * np.diff(np.asarray(starts))
    nominal_ms = 1e3 * config.dt
    return {
        "period_ms": {
            "p50": round(float(np.percentile(periods_ms, 50)), 4),
            "p99": round(float(np.percentile(periods_ms, 99)), 4),
            "max": round(float(np.max(periods_ms)), 4),
        },
        "overrun_fraction": round(float(np.mean(periods_ms > OVERRUN_FACTOR * nominal_ms)), 5),
        "nominal_ms": nominal_ms,
        "cycles": int(periods_ms.size + 1),
        "late_physics_steps": backend.late_steps,
        "handoff_dropped": node.handoff.dropped,
    }
