"""A hung subscriber over the canopen backend against the HIL plant: the drives' heartbeat never lapses.

The master heartbeat goes out with the loop's own SYNC (lowlevel/backends/canopen.py), so a loop held
in a BLOCK put for 5 s is, to every drive's 100 ms consumer, a dead master (EMCY 0x8130, the drive
leaves OPERATION ENABLED). Real plant process, real socketcand TCP, real Zenoh on loopback, a real
peer process that stops reading.
"""

from __future__ import annotations

import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from support import free_port
from test_lowlevel_handoff import HUNG_PEER, _read_line, wait_until

from core import topics
from core.params import Robot
from deploy.zenoh_session import open_session
from hil.config import load_hil_config
from hil.remote import PlantProcess
from lowlevel.backends.canopen import CanopenBackend
from lowlevel.canopen_config import load_canopen_config
from lowlevel.config import load_lowlevel_config
from lowlevel.drivers.cia402 import State402
from lowlevel.loop import LowlevelLoop
from lowlevel.node import LowlevelNode

ROBOT_ID = "handoffhil"
NODES = (1, 2, 3, 4)


@pytest.fixture
def plant(tmp_path: Path) -> Iterator[PlantProcess]:
    with PlantProcess() as process:
        process.open(load_hil_config(overrides=['hil.plant.stand="always"']), imu_link=str(tmp_path / "imu"))
        try:
            yield process
        finally:
            process.close_plant()


def _left_enabled(plant: PlantProcess) -> dict[int, int]:
    """Per drive, how many times it has left OPERATION ENABLED."""
    return {n: sum(t.old is State402.OPERATION_ENABLED for t in plant.transitions(n)) for n in NODES}


def test_a_hung_subscriber_never_lets_the_drives_heartbeat_lapse(robot_hw: Robot, plant: PlantProcess) -> None:
    robot = robot_hw  # the canopen backend drives the hardware limits
    """While the status lane waits in Zenoh's put (the hand-off's status queue overflows: ≥ 0.4 s), the
    canopen loop keeps cycling and beating: no drive leaves OPERATION ENABLED, no EMCY 0x8130, no FAULT
    (the drives' consumer at the shipped 100 ms)."""
    overrides = [f"canopen.bus.port={plant.port}", f"canopen.imu.path={plant.imu_link}", 'canopen.mocap.source="none"']
    backend = CanopenBackend(robot, config=load_canopen_config(overrides=overrides))
    assert backend.config.consumer_timeout_ms == 100
    loop = LowlevelLoop(robot, load_lowlevel_config(overrides=["lowlevel.rate_hz=500"]), backend, autostart=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    prefix = topics.key(ROBOT_ID, "state").rsplit("/", 1)[0]
    with open_session(endpoint=f"{endpoint}#so_sndbuf=4096") as session:
        hung = subprocess.Popen(
            [sys.executable, "-c", HUNG_PEER, endpoint, f"{prefix}/**"], stdout=subprocess.PIPE, text=True
        )
        try:
            _read_line(hung, "ready")
            node = LowlevelNode(loop, session, robot_id=ROBOT_ID)
            thread = threading.Thread(target=node.run, daemon=True)
            thread.start()
            wait_until(lambda: set(plant.drive_states().values()) == {State402.OPERATION_ENABLED}, "drives enabled")
            left_before = _left_enabled(plant)
            _read_line(hung, "hung")
            wait_until(lambda: node.handoff.dropped["lowlevel_status"] > 0, "the status queue to drop its oldest")
            assert "lowlevel_status" in node.handoff.busy()
            cycles = loop.controller.cycles
            wait_until(lambda: loop.controller.cycles > cycles + 200, "the loop to cycle while the status put waits")
            assert "lowlevel_status" in node.handoff.busy()
            assert _left_enabled(plant) == left_before
            assert set(plant.drive_states().values()) == {State402.OPERATION_ENABLED}
            faults = [f.code for f in loop.supervisor.faults]
            assert not any(code.startswith("emcy_0x8130") for code in faults), faults
            assert loop.supervisor.state == "ARMED"
            node.stop()
            thread.join(30.0)
            assert not thread.is_alive()
            node.close(flush_timeout=0.1)
        finally:
            hung.kill()
            hung.wait()
            backend.close()
