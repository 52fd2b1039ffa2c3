"""`archer preflight` against the real HIL plant (`archer hil` as a process on private ports): wired right
every check passes; each miswiring of ``[hil.wiring]`` fails exactly its check with a hint saying what
to fix; on the ``hardware`` profile ``cmd/arm`` before a passing preflight is refused, saying to run it.

Everything is real: the plant's socketcand server, CiA 402 drives and VN-100 over TCP, its ``mocap``
topic on a private Zenoh port, and `archer preflight` / `archer up` as subprocesses (``python -m
deploy.cli``). A check "fails" when its ``passed`` is false and it ran (``skipped`` false): a check
that could not run because another failed first (the wheel test needs the IMU) is reported
``skipped`` and is not the fault's.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from core import messages, topics
from deploy.zenoh_session import open_session
from lowlevel.preflight.marker import preflight_refusal
from tests.support import free_port, zenoh_config_on_port

REPO = Path(__file__).resolve().parent.parent
DEADLINE = 60.0  # s: bound on waiting for a process (never asserted as a timing)
#: The hil profile's looser sensor / bus deadlines (configs/profiles/hil.toml) and more: the plant shares 2 cores
#: with other jobs; the detectors and rates no miswiring touches, relaxed (a loaded machine stretches them, the
#: faults do not).
HIL_DEADLINES = [
    "canopen.imu.timeout=0.5",
    "canopen.missed_cycles_fault=50",
    "canopen.tpdo_timeout_ms=1.8",
    "canopen.consumer_timeout_ms=500",
    "canopen.drive_heartbeat_timeout_ms=1000",
    "canopen.enable_timeout=5.0",
    "canopen.sdo_timeout=2.0",
]
RELAXED = [
    "preflight.imu_rate_hz=[50.0, 10000.0]",
    "preflight.mocap_rate_hz=5.0",
    "preflight.heartbeat_tolerance=0.9",
    "preflight.estop_bound_s=0.5",
]


class Hil:
    """`archer hil` on free ports with ``--set`` ``wiring``; the env a preflight / stack against it needs."""

    def __init__(self, tmp_path: Path, *wiring: str) -> None:
        self.bus_port, self.imu_port = free_port(), free_port()
        self.zenoh = zenoh_config_on_port(tmp_path, free_port())
        self.run_dir = tmp_path / "run"
        self.env = {**os.environ, "ARCHER_RUN_DIR": str(self.run_dir), "OPENBLAS_NUM_THREADS": "1"}
        argv = [sys.executable, "-m", "deploy.cli", "hil", "--port", str(self.bus_port), "--zenoh-config"]
        argv += [str(self.zenoh), "--set", 'hil.imu.transport="tcp"', "--set", f"hil.imu.port={self.imu_port}"]
        argv += ["--set", "hil.mocap.enabled=false", "--set", 'hil.plant.stand="gimbal"']  # the robot on its stand
        for item in wiring:
            argv += ["--set", item]
        self.proc = subprocess.Popen(argv, cwd=REPO, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()
        end = time.monotonic() + DEADLINE
        while not any(line.startswith("hil: socketcand on") for line in self.lines):
            assert self.proc.poll() is None and time.monotonic() < end, self.output
            time.sleep(0.05)

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            self.lines.append(raw.decode(errors="replace"))

    @property
    def output(self) -> str:
        return "".join(self.lines)

    @property
    def canopen_sets(self) -> list[str]:
        sets = [f"canopen.bus.port={self.bus_port}", f'canopen.imu.path="socket://127.0.0.1:{self.imu_port}"']
        sets += HIL_DEADLINES
        return [arg for item in sets for arg in ("--set", item)]

    def preflight(self, *extra: str) -> subprocess.CompletedProcess[str]:
        argv = [sys.executable, "-m", "deploy.cli", "preflight", "--json", "--profile", "hil", "--zenoh-config"]
        argv += [str(self.zenoh), *self.canopen_sets, *(arg for item in RELAXED for arg in ("--set", item)), *extra]
        return subprocess.run(argv, cwd=REPO, env=self.env, capture_output=True, text=True, timeout=180)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture
def hil_factory(tmp_path: Path) -> Iterator[Any]:
    started: list[Hil] = []

    def start(*wiring: str) -> Hil:
        hil = Hil(tmp_path, *wiring)
        started.append(hil)
        return hil

    yield start
    for hil in started:
        hil.stop()


def _result(run: subprocess.CompletedProcess[str]) -> dict[str, Any]:
    assert run.stdout.strip(), run.stderr
    result: dict[str, Any] = json.loads(run.stdout)
    return result


def _failed(result: dict[str, Any]) -> set[str]:
    return {c["name"] for c in result["checks"] if not c["passed"] and not c["skipped"]}


def test_wired_right_every_check_passes_and_is_published_and_marked(hil_factory: Any) -> None:
    hil = hil_factory()
    received: list[messages.Preflight] = []
    with open_session(hil.zenoh) as session:
        sub = session.declare_subscriber(
            topics.TOPICS["preflight"].key("archer"),
            lambda s: received.append(messages.decode(s.payload.to_bytes(), messages.Preflight)),
        )
        run = hil.preflight()
        end = time.monotonic() + DEADLINE
        while not received and time.monotonic() < end:
            time.sleep(0.05)
        sub.undeclare()
    result = _result(run)
    assert run.returncode == 0, run.stdout + run.stderr
    assert result["passed"] is True
    names = [c["name"] for c in result["checks"]]
    for name in ("bus.nodes", "bus.identity", "bus.pdo", "bus.heartbeat", "bus.emcy", "supply", "mocap"):
        assert name in names
    for name in ("imu.rate", "imu.gravity", "imu.gyro_bias", "wheels", "foot", "estop"):
        assert name in names
    for check in result["checks"]:
        assert set(check) >= {"name", "passed", "value", "expected", "hint"}
        assert check["passed"] and not check["skipped"], check
    assert received and received[0].passed and [c.name for c in received[0].checks] == names
    bus = f"socketcand 127.0.0.1:{hil.bus_port} can0"
    assert preflight_refusal("archer", bus, 3600.0, hil.run_dir / "preflight-archer.json") is None
    assert (hil.run_dir / "preflight-archer.json").stat().st_mode & 0o777 == 0o600


FAULTS = [
    ("hil.wiring.swapped_wheel_nodes=[1, 2]", "wheels", "swapped"),
    ("hil.wiring.reversed_wheel_nodes=[3]", "wheels", "reversed"),
    ("hil.wiring.imu_upside_down=true", "imu.gravity", "upside down"),
    ("hil.wiring.wrong_identity_node=2", "bus.identity", "node 2 product code"),
    ("hil.wiring.supply_mv=30000", "supply", "battery"),
    ("hil.wiring.mocap_up_axis_flipped=true", "mocap", "up axis"),
]


@pytest.mark.parametrize(("wiring", "check", "hint"), FAULTS, ids=[f[0].split(".")[-1].split("=")[0] for f in FAULTS])
def test_each_miswiring_fails_exactly_its_check_with_a_hint(
    hil_factory: Any, wiring: str, check: str, hint: str
) -> None:
    run = hil_factory(wiring).preflight()
    result = _result(run)
    assert run.returncode == 1 and result["passed"] is False
    assert _failed(result) == {check}, json.dumps(result, indent=1)
    failing = next(c for c in result["checks"] if c["name"] == check)
    assert hint in failing["hint"] + failing["value"], failing


def test_hardware_profile_refuses_to_arm_before_a_preflight_and_records_an_override(
    hil_factory: Any, tmp_path: Path
) -> None:
    """`archer up --profile hardware` on the HIL bus: cmd/arm is refused saying to run `archer preflight`;
    a preflight refuses to run next to the live lowlevel; an arm with override_preflight is accepted and its
    reason recorded in the supervisor's transition (LowlevelStatus.reason)."""
    hil = hil_factory()
    text = (REPO / "configs" / "canopen.toml").read_text()
    text = text.replace("port = 29536", f"port = {hil.bus_port}")
    text = text.replace('path = "/tmp/archer-imu"', f'path = "socket://127.0.0.1:{hil.imu_port}"')
    for item in HIL_DEADLINES:  # the detectors not under test, relaxed as for the preflight
        key, value = item.removeprefix("canopen.").split("=")
        pattern = r"^timeout = [0-9.]+" if key == "imu.timeout" else rf"^{key} = [0-9.]+"
        text, n = re.subn(pattern, f"{key.removeprefix('imu.')} = {value}", text, flags=re.M)
        assert n == 1, key
    canopen_toml = tmp_path / "canopen.toml"
    canopen_toml.write_text(text)
    env = {**hil.env, "ARCHER_CANOPEN_CONFIG": str(canopen_toml), "ARCHER_OPERATOR_TOKEN": "preflight-test-token-0123"}
    argv = [sys.executable, "-m", "deploy.cli", "up", "--profile", "hardware", "--no-dashboard", "--no-record"]
    argv += ["--zenoh-config", str(hil.zenoh)]
    stack = subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        with open_session(hil.zenoh) as session:
            key = topics.cmd_key("archer", "arm")
            statuses: list[messages.LowlevelStatus] = []
            sub = session.declare_subscriber(
                topics.TOPICS["lowlevel_status"].key("archer"),
                lambda s: statuses.append(messages.decode(s.payload.to_bytes(), messages.LowlevelStatus)),
            )
            end = time.monotonic() + 120.0
            while not statuses:
                assert stack.poll() is None and time.monotonic() < end, stack.stdout.read() if stack.stdout else ""
                time.sleep(0.1)

            def arm(request: messages.CommandRequest) -> messages.CommandReply:
                replies = list(session.get(key, payload=messages.encode(request), timeout=5.0))
                assert replies and replies[0].ok is not None
                return messages.decode(replies[0].ok.payload.to_bytes(), messages.CommandReply)

            refused = arm(messages.CommandRequest(operator="tester"))
            assert not refused.ok and refused.state == "IDLE"
            assert "arming refused" in refused.error, refused.error
            assert "run `archer preflight" in refused.error, refused.error
            busy = hil.preflight()
            assert busy.returncode == 2 and "lowlevel" in busy.stderr, busy.stdout + busy.stderr
            if statuses[-1].state == "FAULT":  # a detector tripped by the machine's load meanwhile: not under test
                session.get(topics.cmd_key("archer", "reset"), payload=messages.encode(messages.CommandRequest()))
                time.sleep(0.5)
            accepted = arm(
                messages.CommandRequest(operator="tester", override_preflight="bench test, drives unpowered")
            )
            assert accepted.ok and accepted.state == "ARMED", accepted
            end = time.monotonic() + DEADLINE
            # Recorded: in the transition's reason, or (when the first plan's RUNNING follows within the same
            # status period, so no status carries ARMED) in the command's audit entry, which the session keeps.
            override = "preflight overridden: bench test, drives unpowered"
            while not any(override in s.reason or any(override in a.reason for a in s.audit) for s in list(statuses)):
                assert time.monotonic() < end, sorted({s.reason for s in statuses})
                time.sleep(0.05)
            sub.undeclare()
    finally:
        if stack.poll() is None:
            stack.send_signal(signal.SIGINT)
            try:
                stack.wait(timeout=40)
            except subprocess.TimeoutExpired:
                stack.kill()
                stack.wait()
