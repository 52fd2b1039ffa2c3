"""End to end: `archer up` (service + lowlevel on the twin + recorder as processes over Zenoh).

The test sends a setpoint over Zenoh like any outside tool would and watches the
twin's ground truth move there; the robot must never fall on the way. Then it
stops the stack with Ctrl-C (SIGINT) and checks every process ended cleanly.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import pytest
from support import ArcherUp, Inbox

from core import messages, topics
from core.so3 import tilt_angle_wxyz
from deploy.zenoh_session import open_session

TARGET_XY = (0.25, 0.0)


class Watch(Inbox):
    """Ground truth and supervisor status as they arrive."""

    def __init__(self) -> None:
        super().__init__()
        self.truth: list[messages.Truth] = []
        self.status: list[messages.LowlevelStatus] = []


@pytest.mark.slow
def test_archer_up_hops_and_goes_to_a_setpoint(tmp_path: Path) -> None:
    up = ArcherUp(tmp_path, "--no-dashboard")
    watch = Watch()
    try:
        with open_session(up.zenoh_config) as session:
            watch.subscribe(
                session, truth=("truth", messages.Truth), status=("lowlevel_status", messages.LowlevelStatus)
            )
            up.wait(
                lambda: any(s.state == "RUNNING" for s in watch.status),
                60.0,
                "the lowlevel to reach RUNNING",
                watch.lock,
            )
            up.wait(lambda: len(watch.truth) > 400, 30.0, "2 s of hopping", watch.lock)
            session.put(
                topics.key("archer", "setpoint"), messages.encode(messages.Setpoint(position=TARGET_XY, source="e2e"))
            )

            def arrived() -> bool:
                recent = watch.truth[-200:]
                return len(recent) == 200 and all(
                    math.hypot(m.position[0] - TARGET_XY[0], m.position[1] - TARGET_XY[1]) < 0.08 for m in recent
                )

            up.wait(arrived, 60.0, f"the twin to hop over to {TARGET_XY}", watch.lock)
    finally:
        up.stop()
    output = up.output()
    assert up.proc.returncode == 0, output[-3000:]
    with watch.lock:
        truth = list(watch.truth)
        states = [s.state for s in watch.status]
    assert "FAULT" not in states, output[-3000:]
    max_tilt = max(tilt_angle_wxyz(list(m.quat_wxyz)) for m in truth)
    min_z = min(m.position[2] for m in truth)
    assert math.degrees(max_tilt) < 60.0 and min_z > 0.15, (max_tilt, min_z)
    hops = sum(1 for a, b in itertools.pairwise(truth) if b.contact and not a.contact)
    assert hops >= 5
    assert list(up.sessions_dir.glob("*.mcap")), "the recorder wrote no session"
