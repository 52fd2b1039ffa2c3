"""End to end: `archer up` (service + lowlevel on the twin + recorder as processes over Zenoh).

The test sends a setpoint over Zenoh like any outside tool would and watches the
twin's ground truth move there; the robot must never fall on the way. Then it
stops the stack with Ctrl-C (SIGINT) and checks every process ended cleanly.
"""

from __future__ import annotations

import itertools
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from support import free_port, zenoh_config_on_port

from core import messages, topics
from core.so3 import tilt_angle_wxyz
from deploy.zenoh_session import open_session

ROOT = Path(__file__).resolve().parent.parent
TARGET_XY = (0.25, 0.0)


class Watch:
    """Ground truth and supervisor status as they arrive."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.truth: list[messages.Truth] = []
        self.states: list[str] = []

    def on_truth(self, sample: object) -> None:
        msg = messages.decode(sample.payload.to_bytes(), messages.Truth)  # type: ignore[attr-defined]
        with self.lock:
            self.truth.append(msg)

    def on_status(self, sample: object) -> None:
        msg = messages.decode(sample.payload.to_bytes(), messages.LowlevelStatus)  # type: ignore[attr-defined]
        with self.lock:
            self.states.append(msg.state)

    def wait(self, predicate: object, timeout: float, what: str, proc: subprocess.Popen[str]) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if predicate():  # type: ignore[operator]
                    return
            if proc.poll() is not None:
                pytest.fail(f"archer up exited ({proc.returncode}) while waiting for {what}")
            time.sleep(0.05)
        pytest.fail(f"timed out after {timeout} s waiting for {what}")


@pytest.mark.slow
def test_archer_up_hops_and_goes_to_a_setpoint(tmp_path: Path) -> None:
    config = zenoh_config_on_port(tmp_path, free_port())
    log_path = tmp_path / "up.log"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with log_path.open("w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "deploy.cli", "up", "--profile", "sim", "--duration", "120", "--no-dashboard",
             "--zenoh-config", str(config), "--sessions-dir", str(tmp_path / "sessions")],
            cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
    watch = Watch()
    try:
        with open_session(config) as session:
            session.declare_subscriber(topics.key("archer", "truth"), watch.on_truth)
            session.declare_subscriber(topics.key("archer", "lowlevel_status"), watch.on_status)
            watch.wait(lambda: "RUNNING" in watch.states, 60.0, "the lowlevel to reach RUNNING", proc)
            watch.wait(lambda: len(watch.truth) > 400, 30.0, "2 s of hopping", proc)
            session.put(
                topics.key("archer", "setpoint"), messages.encode(messages.Setpoint(position=TARGET_XY, source="e2e"))
            )

            def arrived() -> bool:
                recent = watch.truth[-200:]
                return len(recent) == 200 and all(
                    math.hypot(m.position[0] - TARGET_XY[0], m.position[1] - TARGET_XY[1]) < 0.08 for m in recent
                )

            watch.wait(arrived, 60.0, f"the twin to hop over to {TARGET_XY}", proc)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    output = log_path.read_text()
    assert proc.returncode == 0, output[-3000:]
    with watch.lock:
        truth = list(watch.truth)
        states = list(watch.states)
    assert "FAULT" not in states, output[-3000:]
    max_tilt = max(tilt_angle_wxyz(list(m.quat_wxyz)) for m in truth)
    min_z = min(m.position[2] for m in truth)
    assert math.degrees(max_tilt) < 60.0 and min_z > 0.15, (max_tilt, min_z)
    hops = sum(1 for a, b in itertools.pairwise(truth) if b.contact and not a.contact)
    assert hops >= 5
    assert list((tmp_path / "sessions").glob("*.mcap")), "the recorder wrote no session"
