"""``archer status`` against nothing and against a running stack; losing the service while the robot runs.

All Zenoh traffic is on a private 127.0.0.1 port: the test's session listens there and
carries the in-process nodes; ``archer status`` and ``archer service`` run as real
child processes connecting to it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from support import free_port

from core import messages, topics
from core.params import Robot
from deploy.status import nothing_alive_message, report_from_json
from deploy.zenoh_session import open_session
from lowlevel.backends import open_backend
from lowlevel.config import load_lowlevel_config
from lowlevel.loop import LowlevelLoop
from lowlevel.node import LowlevelNode
from lowlevel.supervisor import SupervisorConfig
from service.config import load_mpc_config
from service.node import ServiceNode
from service.settings import load_service_settings

ROOT = Path(__file__).resolve().parents[1]
ROBOT_ID = "stat"
#: Allowed lateness of SAFE after the last plan's deadline, robot time s.
SAFE_LATENESS_S = 0.050
#: The tests run on two shared cores next to other jobs: plan deadlines (mpc.toml
#: ``deadline_s``, lowlevel.toml ``plan_deadline``, 30 ms) and the service's state
#: timeout (100 ms) are widened so RUNNING is reachable under load. The behaviour
#: checked is relative to whatever deadline the plans carry.
MPC_OVERRIDES = ("deadline_s=0.1",)
LOWLEVEL_OVERRIDES = ("lowlevel.plan_deadline=0.1",)
SERVICE_OVERRIDES = ("state.timeout_s=0.5",)


def _connect_config(tmp_path: Path, endpoint: str) -> Path:
    path = tmp_path / "zenoh.json5"
    table = {
        "mode": "peer",
        "listen": {"endpoints": []},
        "connect": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    path.write_text(json.dumps(table))
    return path


def _archer(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "deploy.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


def _wait(condition: Callable[[], bool], what: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.01)


def _lowlevel(robot: Robot, session: zenoh.Session) -> LowlevelNode:
    config = load_lowlevel_config(overrides=LOWLEVEL_OVERRIDES)
    loop = LowlevelLoop(
        robot,
        config,
        open_backend("twin", robot, realtime=True),
        supervisor_config=SupervisorConfig.from_lowlevel(config, auto_resume=True),
        autostart=True,
    )
    return LowlevelNode(loop, session, robot_id=ROBOT_ID)


def test_status_with_nothing_running_says_so(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = _connect_config(tmp_path, endpoint)
    done = _archer("status", "--zenoh-config", str(config), "--robot", ROBOT_ID, "--discover", "1")
    assert done.returncode == 1
    assert nothing_alive_message(endpoint) in done.stderr
    assert "archer up" in done.stderr


@pytest.fixture
def running_stack(robot: Robot, tmp_path: Path) -> Iterator[tuple[Path, LowlevelNode, ServiceNode]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(endpoint=endpoint) as session:
        lowlevel = _lowlevel(robot, session)
        service = ServiceNode(
            robot,
            load_mpc_config(overrides=MPC_OVERRIDES),
            load_service_settings(overrides=SERVICE_OVERRIDES),
            session,
            robot_id=ROBOT_ID,
        )
        threads = [threading.Thread(target=n.run, daemon=True) for n in (lowlevel, service)]
        for thread in threads:
            thread.start()
        try:
            _wait(lambda: service.counts["plans"] >= 10, "plans from the in-process service", timeout=60.0)
            yield _connect_config(tmp_path, endpoint), lowlevel, service
        finally:
            service.stop()
            lowlevel.stop()
            for thread in threads:
                thread.join(timeout=10.0)
            service.close()
            lowlevel.close()


def test_status_reports_a_running_stack(running_stack: tuple[Path, LowlevelNode, ServiceNode]) -> None:
    config, _, _ = running_stack
    done = _archer("status", "--zenoh-config", str(config), "--robot", ROBOT_ID, "--json", "--window", "5")
    assert done.returncode == 0, done.stderr
    table = json.loads(done.stdout)
    report = report_from_json(table)
    assert table["anything_alive"] is True
    assert report.alive == ["lowlevel", "service"]
    assert report.supervisor is not None
    assert report.supervisor.state in ("ARMED", "RUNNING", "SAFE", "IDLE", "FAULT")
    assert report.supervisor.backend == "twin"
    assert report.supervisor.recording is False  # no recorder in this stack
    for key in ("state", "plan", "mpc/stats", "truth", "lowlevel/status"):
        assert report.counts[key] > 1, key
        rate = report.rates_hz[key]
        assert rate is not None and rate > 0.0, key
    # Every plan names a state this process saw: the latency is measured, and positive.
    assert report.state_to_plan_ms.n > 0
    assert report.state_to_plan_ms.p50 is not None and report.state_to_plan_ms.p50 > 0.0
    assert report.mpc_solve_ms.n > 0 and report.mpc_solve_ms.p50 is not None
    assert report.loop_period_ms["p50"] is not None and report.loop_period_ms["p99"] is not None
    assert report.decode_errors == {"lowlevel": 0}
    assert report.setpoint_status is not None and "hold" in report.setpoint_status

    text = _archer("status", "--zenoh-config", str(config), "--robot", ROBOT_ID, "--window", "1")
    assert text.returncode == 0, text.stderr
    for heading in ("processes:", "supervisor:", "rates (Hz):", "state → plan:", "MPC solve:", "loop period:"):
        assert heading in text.stdout
    # every process of a stack, by its liveliness token (this stack runs two of them)
    processes = "hil not running, service alive, lowlevel alive, dashboard not running, recorder not running"
    assert f"processes:      {processes}, mocap not running\n" in text.stdout
    assert "recording:      no" in text.stdout


def test_service_killed_while_running_goes_safe_then_idle(robot: Robot, tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = _connect_config(tmp_path, endpoint)
    plans: list[messages.Plan] = []
    statuses: list[messages.LowlevelStatus] = []
    with open_session(endpoint=endpoint) as session:
        lowlevel = _lowlevel(robot, session)
        loop = lowlevel.loop
        sub_plan = session.declare_subscriber(
            topics.key(ROBOT_ID, "plan"),
            lambda s: plans.append(messages.decode(s.payload.to_bytes(), messages.Plan)),
        )
        sub_status = session.declare_subscriber(
            topics.key(ROBOT_ID, "lowlevel_status"),
            lambda s: statuses.append(messages.decode(s.payload.to_bytes(), messages.LowlevelStatus)),
        )
        thread = threading.Thread(target=lowlevel.run, daemon=True)
        thread.start()
        log = (tmp_path / "service.log").open("wb")
        service = subprocess.Popen(
            [sys.executable, "-m", "deploy.cli", "service", "--limits", "sim", "--zenoh-config", str(config)]
            + ["--robot", ROBOT_ID]
            + [f"--set={o}" for o in MPC_OVERRIDES]
            + [f"--set=service.{o}" for o in SERVICE_OVERRIDES],
            cwd=ROOT,
            stdout=log,
            stderr=subprocess.STDOUT,
            env={**os.environ, "OPENBLAS_NUM_THREADS": "1"},
            start_new_session=True,
        )
        try:
            _wait(
                lambda: service.poll() is None and loop.supervisor.state == "RUNNING" and len(plans) >= 20,
                "the robot RUNNING on the service's plans",
                timeout=120.0,
            )
            os.killpg(service.pid, signal.SIGKILL)
            service.wait(timeout=10.0)
            _wait(lambda: loop.supervisor.state == "IDLE", "the supervisor to disarm after SAFE", timeout=20.0)
            _wait(lambda: statuses[-1].state == "IDLE", "the IDLE status to be published", timeout=5.0)
        finally:
            if service.poll() is None:
                os.killpg(service.pid, signal.SIGKILL)
                service.wait(timeout=10.0)
            log.close()
            lowlevel.stop()
            thread.join(timeout=10.0)
            sub_plan.undeclare()
            sub_status.undeclare()
            lowlevel.close()

    transitions = loop.supervisor.transitions
    last_safe_index = max(i for i, tr in enumerate(transitions) if tr.to_state == "SAFE")
    safe, after = transitions[last_safe_index], transitions[last_safe_index + 1 :]
    assert safe.from_state == "RUNNING"
    # After that SAFE: only the safe timeout's disarm (and the stop at the end of the test).
    assert [tr.to_state for tr in after][:1] == ["IDLE"]
    idle = after[0]
    assert idle.reason.startswith("safe timeout")
    last_plan = plans[-1]
    deadline = min(last_plan.deadline, last_plan.t + loop.supervisor.config.plan_deadline)
    assert last_plan.t <= safe.t <= deadline + SAFE_LATENESS_S, (safe, last_plan.t, deadline)
    assert "service lost" in safe.reason or "plan stale" in safe.reason
    safe_timeout = loop.supervisor.config.safe_timeout
    assert safe_timeout <= idle.t - safe.t <= safe_timeout + 0.06
    # The published statuses say the same: SAFE, then IDLE with the safe-timeout reason.
    published = [s.state for s in statuses]
    i_safe = len(published) - 1 - published[::-1].index("SAFE")
    assert "IDLE" in published[i_safe:]
    assert any(s.state == "IDLE" and s.reason.startswith("safe timeout") for s in statuses[i_safe:])
