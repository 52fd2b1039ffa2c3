"""The drives get the hardware limits (issue 16, item 1 and its "done when"), over the simulated bus.

A real plant (:class:`hil.remote.PlantProcess`, socketcand on an ephemeral port) or a real
``archer hil`` process; the master commissions over python-can's socketcand client; 0x6072 is read
back by SDO from every drive by a second CANopen client on the same bus, as an operator's tool would.
Waits are bounded by generous deadlines (never asserted).
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import canopen
import pytest
from support import free_port

from core.params import Robot
from hil.config import load_hil_config
from hil.drive import drive_configs
from hil.od import EDS_PATH
from hil.remote import PlantProcess
from lowlevel.backends.canopen import CanopenBackend
from lowlevel.canopen_config import CanopenConfig, load_canopen_config
from lowlevel.drivers.cia402 import State402, decode_statusword
from lowlevel.errors import LowlevelError

DEADLINE = 10.0
REPO = Path(__file__).resolve().parent.parent
#: The drives' timeouts at the configs' upper bounds (a loaded machine).
RELAXED = {"consumer_timeout_ms": 500, "drive_heartbeat_timeout_ms": 1000, "enable_timeout": 5.0}
#: 0x6072 of the hardware limits: 1.5 N·m of a wheel's 996 mN·m rated torque; the foot's 6 N·m of 6000 mN·m.
HARDWARE_MAX_TORQUE = {1: 1506, 2: 1506, 3: 1506, 4: 1000}
#: The first 4 bytes of an expedited 2-byte SDO download to 0x6072:00.
MAX_TORQUE_SDO = b"\x2b\x72\x60\x00"
TOKEN = "hil-test-operator-token-0123456789"


def canopen_config(plant: PlantProcess, **extra: object) -> CanopenConfig:
    overrides = [f"canopen.bus.port={plant.port}", f"canopen.imu.path={plant.imu_link}", 'canopen.mocap.source="none"']
    overrides += [f"canopen.{k}={v}" for k, v in {**RELAXED, **extra}.items()]
    return load_canopen_config(overrides=overrides)


def sdo_read(port: int, nodes: tuple[int, ...], index: int) -> dict[int, int]:
    """``index``:00 of each node, read by SDO upload from a CANopen client of its own on the bus."""
    bus = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=port, tcp_tune=True)
    network = canopen.Network(bus)
    network.connect()
    time.sleep(0.5)  # the server delivers frames to a new client after its join grace (hil/socketcand.py, 50 ms)
    try:
        out = {}
        for node_id in nodes:
            node = network.add_node(node_id, str(EDS_PATH))
            node.sdo.RESPONSE_TIMEOUT = 2.0
            out[node_id] = int.from_bytes(node.sdo.upload(index, 0), "little")
        return out
    finally:
        network.disconnect()


@pytest.fixture(scope="module")
def plant_process() -> Iterator[PlantProcess]:
    with PlantProcess() as process:
        yield process


@pytest.fixture
def sim_commissioned_plant(robot: Robot, plant_process: PlantProcess, tmp_path: Path) -> Iterator[PlantProcess]:
    """A plant whose drives hold the 0x6072 of the sim limits (15 N·m: 15060 ‰), as if last commissioned so."""
    drives = list(drive_configs(robot))
    assert {d.node_id: d.max_torque_permille for d in drives}[1] == 15060
    plant_process.open(
        load_hil_config(overrides=['hil.plant.stand="always"']), drives=drives, imu_link=str(tmp_path / "imu")
    )
    try:
        yield plant_process
    finally:
        plant_process.close_plant()


def test_commissioning_writes_the_hardware_max_torque_to_every_drive(
    robot_hw: Robot, sim_commissioned_plant: PlantProcess
) -> None:
    plant = sim_commissioned_plant
    assert sdo_read(plant.port, (1, 2, 3, 4), 0x6072)[1] == 15060
    backend = CanopenBackend(robot_hw, config=canopen_config(plant))
    try:
        backend.start()
        assert sdo_read(plant.port, (1, 2, 3, 4), 0x6072) == HARDWARE_MAX_TORQUE
    finally:
        backend.close()


def test_limits_above_the_drives_rating_refuse_naming_the_drive(
    robot_hw: Robot, sim_commissioned_plant: PlantProcess
) -> None:
    plant = sim_commissioned_plant
    backend = CanopenBackend(robot_hw, config=canopen_config(plant, peak_torque_ratio=1.2))
    with pytest.raises(
        LowlevelError,
        match=r"drive node 1 \(wheel 0\): the limits ask wheel torque 1.5 N·m .* rated torque 0x6076 996 mN·m × "
        r"canopen.peak_torque_ratio 1.2 = 1.195 N·m. Fix: lower \[limits.hardware\] wheel_torque_max",
    ):
        backend.start()
    backend.close()
    assert plant.od_get(1, 0x6072) == 15060  # refused before its max torque was written
    assert State402.OPERATION_ENABLED not in plant.drive_states().values()


def test_sim_limits_run_on_the_drives_only_when_opted_in(
    robot: Robot, sim_commissioned_plant: PlantProcess, caplog: pytest.LogCaptureFixture
) -> None:
    plant = sim_commissioned_plant
    with pytest.raises(LowlevelError, match=r"refusing to drive real motors with the 'sim' limits profile"):
        CanopenBackend(robot, config=canopen_config(plant))
    with caplog.at_level(logging.WARNING, logger="archer.lowlevel.canopen"):
        backend = CanopenBackend(robot, config=canopen_config(plant), allow_sim_limits=True)
        try:
            backend.start()
        finally:
            backend.close()
    assert "NOT the robot's hardware limits" in caplog.text
    assert "drive node 1 (wheel 0): the limits ask wheel torque 15 N·m" in caplog.text  # warned, not refused
    assert plant.od_get(1, 0x6072) == 15060


# --------------------------------------------------------------------------- archer hil + archer up --profile hardware


def _zenoh_config(tmp_path: Path) -> Path:
    path = tmp_path / "zenoh.json5"
    path.write_text(
        json.dumps(
            {
                "mode": "peer",
                "listen": {"endpoints": [f"tcp/127.0.0.1:{free_port()}"]},
                "connect": {"endpoints": []},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        )
    )
    return path


def _stop(proc: subprocess.Popen[bytes]) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.stdout.read().decode(errors="replace") if proc.stdout else ""


def test_archer_hil_and_the_hardware_profile_commission_the_hardware_limits_and_do_not_arm(tmp_path: Path) -> None:
    """`archer hil` alone plus `archer up --profile hardware --no-dashboard` on configs/canopen.toml (its
    bus port and VN-100 moved to free ones): every drive is written the hardware 0x6072 by the stack's
    lowlevel (seen on the wire, read back by SDO) and none is enabled: the profile does not arm by itself."""
    bus_port, imu_port = free_port(), free_port()
    text = (REPO / "configs" / "canopen.toml").read_text()
    text = re.sub(r"^port = \d+", f"port = {bus_port}", text, flags=re.M)
    text = re.sub(r'^path = ".*?"', f'path = "socket://127.0.0.1:{imu_port}"', text, flags=re.M)
    canopen_toml = tmp_path / "canopen.toml"
    canopen_toml.write_text(text)
    zenoh = _zenoh_config(tmp_path)
    env = {**os.environ, "ARCHER_CANOPEN_CONFIG": str(canopen_toml), "ARCHER_OPERATOR_TOKEN": TOKEN}
    env["OPENBLAS_NUM_THREADS"] = "1"
    hil_argv = [sys.executable, "-m", "deploy.cli", "hil", "--port", str(bus_port), "--zenoh-config", str(zenoh)]
    hil_argv += ["--set", 'hil.imu.transport="tcp"', "--set", f"hil.imu.port={imu_port}"]
    up_argv = [sys.executable, "-m", "deploy.cli", "up", "--profile", "hardware", "--no-dashboard", "--no-record"]
    up_argv += ["--zenoh-config", str(zenoh)]
    written: dict[int, int] = {}
    hil = subprocess.Popen(hil_argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    stack: subprocess.Popen[bytes] | None = None
    watch_bus: can.BusABC | None = None
    stop = threading.Event()
    try:
        end = time.monotonic() + 60.0
        while watch_bus is None:
            assert hil.poll() is None and time.monotonic() < end, _stop(hil)
            try:
                watch_bus = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=bus_port)
            except (OSError, can.CanError):
                time.sleep(0.2)

        def watch() -> None:  # SDO downloads of 0x6072:00 (expedited, 2 bytes: 0x2B) from the master
            assert watch_bus is not None
            while not stop.is_set():
                msg = watch_bus.recv(timeout=0.05)
                if msg is not None and 0x601 <= msg.arbitration_id <= 0x604 and bytes(msg.data[:4]) == MAX_TORQUE_SDO:
                    written[msg.arbitration_id - 0x600] = int.from_bytes(msg.data[4:6], "little")

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        stack = subprocess.Popen(up_argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        end = time.monotonic() + 90.0
        while len(written) < 4:
            assert stack.poll() is None and time.monotonic() < end, (written, _stop(stack))
            time.sleep(0.1)
        time.sleep(2.0)  # the stack runs on: it must not arm by itself
        assert stack.poll() is None, _stop(stack)
        assert sdo_read(bus_port, (1, 2, 3, 4), 0x6072) == HARDWARE_MAX_TORQUE
        states = {n: decode_statusword(s) for n, s in sdo_read(bus_port, (1, 2, 3, 4), 0x6041).items()}
    finally:
        stop.set()
        output = _stop(stack) if stack is not None else ""
        if watch_bus is not None:
            watch_bus.shutdown()
        hil_output = _stop(hil)
    assert written == HARDWARE_MAX_TORQUE, output
    assert State402.OPERATION_ENABLED not in states.values(), (states, output)
    assert "limits hardware: wheel torque 1.5 N·m, wheel speed 600 rad/s, spring 6213 N/m" in output, output
    assert "lowlevel: loop at 500 Hz on the canopen cycle" in output, output
    assert "limits hardware: wheel torque 1.5 N·m" in hil_output, hil_output


def test_plant_drives_hold_the_hardware_max_torque_by_default(robot_hw: Robot) -> None:
    """configs/hil.toml runs the hardware limits: the twin's drives start at the hardware 0x6072 too."""
    assert load_hil_config().limits == "hardware"
    assert {d.node_id: d.max_torque_permille for d in drive_configs(robot_hw)} == HARDWARE_MAX_TORQUE
