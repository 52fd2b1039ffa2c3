"""The simulated drives commissioned by the real ``canopen`` package over a socketcand client.

Server, drive-bus thread and master all run here on 127.0.0.1 (ephemeral port). Timing is
asserted in drive ticks in test_drive.py; here only transitions and frame contents are checked.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections.abc import Callable, Iterator

import can
import canopen
import pytest
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from core.params import Robot
from hil.bus import BusFaults, DriveBus
from hil.drive import Drive, drive_configs
from hil.od import EDS_PATH
from hil.socketcand import SocketcandServer
from lowlevel.drivers.cia402 import State402

DEADLINE = 5.0  # s: generous upper bound for waiting on an asynchronous event (never asserted)


class Rig:
    def __init__(self, server: SocketcandServer, bus: DriveBus, network: canopen.Network):
        self.server = server
        self.bus = bus
        self.network = network

    def node(self, node_id: int = 1) -> canopen.BaseNode402:
        node = canopen.BaseNode402(node_id, str(EDS_PATH))
        self.network.add_node(node)
        return node

    def frames(self, cob_id: int) -> tuple[list[can.Message], threading.Event]:
        """Collect frames with ``cob_id``; the event is set on each."""
        got: list[can.Message] = []
        event = threading.Event()

        def on_frame(can_id: int, data: bytearray, timestamp: float) -> None:
            got.append(can.Message(arbitration_id=can_id, data=bytes(data), timestamp=timestamp))
            event.set()

        self.network.subscribe(cob_id, on_frame)
        return got, event


def _wait(predicate: Callable[[], object], timeout: float = DEADLINE) -> bool:
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            return False
        time.sleep(0.002)
    return True


@pytest.fixture
def rig(robot: Robot) -> Iterator[Rig]:
    with SocketcandServer(port=0) as server:
        bus = DriveBus(server, [Drive(c) for c in drive_configs(robot)]).start()
        network = canopen.Network()
        network.connect(interface="socketcand", host="127.0.0.1", port=server.port, channel="can0")
        try:
            assert server.wait_for_clients(1)
            yield Rig(server, bus, network)
        finally:
            network.disconnect()
            bus.stop()


def test_boot_up_after_nmt_reset(rig: Rig) -> None:
    got, event = rig.frames(0x701)
    node = rig.node(1)
    node.nmt.send_command(0x81)
    assert event.wait(DEADLINE)
    assert bytes(got[0].data) == b"\x00"
    others, _ = rig.frames(0x704)
    rig.network.nmt.send_command(0x82)  # broadcast reset communication: every node re-boots
    assert _wait(lambda: len(others) == 1 and len(got) == 2)


def test_sdo_expedited_segmented_and_aborts(rig: Rig) -> None:
    node = rig.node(2)
    assert node.sdo[0x1018][1].raw == 0x9A
    assert node.sdo[0x1008].raw == "Gold Solo Twitter (archer HIL)"  # segmented upload
    node.sdo[0x6072].raw = 700
    assert node.sdo[0x6072].raw == 700
    node.sdo.download(0x6075, 0, struct.pack("<I", 11000), force_segment=True)  # segmented download
    assert node.sdo[0x6075].raw == 11000
    with pytest.raises(SdoAbortedError) as missing:
        node.sdo.upload(0x2000, 0)
    assert missing.value.code == 0x06020000
    with pytest.raises(SdoAbortedError) as read_only:
        node.sdo[0x6041].raw = 0
    assert read_only.value.code == 0x06010002
    with pytest.raises(SdoAbortedError) as no_sub:
        node.sdo.upload(0x1018, 7)
    assert no_sub.value.code == 0x06090011
    with pytest.raises(SdoAbortedError) as length:
        node.sdo.download(0x6072, 0, b"\x01\x02\x03\x04")
    assert length.value.code == 0x06070010
    got, event = rig.frames(0x582)
    rig.network.send_message(0x602, bytes((0xE0, 0x40, 0x60, 0, 0, 0, 0, 0)))
    assert event.wait(DEADLINE)
    assert bytes(got[0].data)[0] == 0x80 and struct.unpack_from("<I", bytes(got[0].data), 4)[0] == 0x05040001


def test_pdo_remapping_and_nmt_gating(rig: Rig) -> None:
    node = rig.node(3)
    node.tpdo.read()
    node.rpdo.read()
    tpdo = node.tpdo[1]
    tpdo.clear()
    tpdo.add_variable(0x6041)
    tpdo.add_variable(0x606C)
    tpdo.add_variable(0x6077)
    tpdo.trans_type = 1
    tpdo.enabled = True
    node.tpdo[3].clear()
    node.tpdo[3].add_variable(0x6064)
    node.tpdo[3].cob_id = 0x383
    node.tpdo[3].trans_type = 2
    node.tpdo[3].enabled = True
    node.tpdo.save()
    node.sdo[0x1017].raw = 5  # heartbeat every 5 ms: an ordering marker
    counts_per_rad = 102400 / (2 * math.pi)
    rig.bus.set_feedback(3, 0.5, 3.0)
    tpdo1, tpdo1_event = rig.frames(0x183)
    tpdo3, _ = rig.frames(0x383)
    beats, _ = rig.frames(0x703)

    node.nmt.state = "OPERATIONAL"
    assert _wait(lambda: any(bytes(m.data) == b"\x05" for m in beats))
    for _ in range(4):
        tpdo1_event.clear()
        rig.network.sync.transmit()
        assert tpdo1_event.wait(DEADLINE)
    assert _wait(lambda: len(tpdo3) == 2)  # trans type 2: every 2nd SYNC
    assert len(tpdo1) == 4
    status, velocity, torque = struct.unpack("<HiH", bytes(tpdo1[-1].data))
    assert status & 0x4F == 0x40 and velocity == round(3.0 * counts_per_rad) and torque == 0
    assert struct.unpack("<i", bytes(tpdo3[-1].data))[0] == round(0.5 * counts_per_rad)
    # canopen's own PDO decoding agrees with the mapping it wrote.
    assert node.tpdo[1]["Velocity actual value"].raw == round(3.0 * counts_per_rad)

    node.nmt.state = "STOPPED"
    assert _wait(lambda: bytes(beats[-1].data) == b"\x04")
    n_before = len(tpdo1)
    rig.network.sync.transmit()
    n_beats = len(beats)
    assert _wait(lambda: len(beats) >= n_beats + 2)  # heartbeats sent after the SYNC was handled
    assert len(tpdo1) == n_before

    node.nmt.state = "OPERATIONAL"
    tpdo1_event.clear()
    rig.network.sync.transmit()
    assert tpdo1_event.wait(DEADLINE)
    assert len(tpdo1) == n_before + 1


def test_cia402_bring_up_and_torque(rig: Rig) -> None:
    node = rig.node(1)
    node.sdo[0x6060].raw = 10
    node.sdo[0x6076].raw = 1000  # commission 1 N·m rated torque and read it back
    assert node.sdo[0x6076].raw == 1000
    node.state = "SWITCH ON DISABLED"
    node.state = "OPERATION ENABLED"
    with rig.bus.lock:
        transitions = [(t.old, t.new, t.reason) for t in rig.bus.drive(1).transitions]
    assert transitions[-3:] == [
        (State402.SWITCH_ON_DISABLED, State402.READY_TO_SWITCH_ON, "controlword 0x0006"),
        (State402.READY_TO_SWITCH_ON, State402.SWITCHED_ON, "controlword 0x0007"),
        (State402.SWITCHED_ON, State402.OPERATION_ENABLED, "controlword 0x000F"),
    ]
    node.sdo[0x6071].raw = 400
    assert _wait(lambda: abs(rig.bus.torque_commands()[1] - 0.4) < 1e-9)
    assert node.sdo[0x6077].raw == 400
    node.sdo[0x6072].raw = 250
    node.sdo[0x6071].raw = -900
    assert _wait(lambda: abs(rig.bus.torque_commands()[1] + 0.25) < 1e-9)
    assert node.sdo[0x6041].raw & 0x0800
    node.state = "SWITCHED ON"
    assert rig.bus.torque_commands()[1] == 0.0
    assert rig.bus.torque_commands()[2] == 0.0  # other drives untouched


def test_master_heartbeat_loss_leaves_operation_enabled(rig: Rig) -> None:
    node = rig.node(2)
    node.sdo[0x1016][1].raw = (0x7F << 16) | 100
    node.sdo[0x6060].raw = 10
    task = rig.network.send_periodic(0x77F, b"\x05", 0.02)
    try:
        node.state = "OPERATION ENABLED"
        node.sdo[0x6071].raw = 100
        assert _wait(lambda: rig.bus.torque_commands()[2] > 0.0)
        with rig.bus.lock:
            assert rig.bus.drive(2).state is State402.OPERATION_ENABLED
    finally:
        task.stop()
    assert _wait(lambda: any(e.code == 0x8130 for e in node.emcy.log))  # heartbeat event
    assert _wait(lambda: rig.bus.drive(2).state is State402.FAULT)
    assert rig.bus.torque_commands()[2] == 0.0
    with rig.bus.lock:
        lost = [t for t in rig.bus.drive(2).transitions if t.old is State402.OPERATION_ENABLED]
    assert "heartbeat of node 127 lost" in lost[-1].reason


def test_injected_over_current_fault_and_reset(rig: Rig) -> None:
    node = rig.node(4)
    node.sdo[0x6060].raw = 10
    node.state = "OPERATION ENABLED"
    rig.bus.inject_fault(4, 0x8311)
    assert _wait(lambda: any(e.code == 0x8311 for e in node.emcy.log))
    error = next(e for e in node.emcy.log if e.code == 0x8311)
    assert error.register & 0x02  # current error
    assert _wait(lambda: node.state == "FAULT")
    assert node.sdo[0x603F].raw == 0x8311
    node.controlword = 0x00
    node.controlword = 0x80  # rising edge of fault reset
    assert node.state == "SWITCH ON DISABLED"
    assert _wait(lambda: node.emcy.log[-1].code == 0x0000)  # EMCY "error reset"
    assert node.emcy.active == []
    node.state = "OPERATION ENABLED"
    assert node.state == "OPERATION ENABLED"


def test_bus_faults_drop_frames_and_bus_off(rig: Rig) -> None:
    node = rig.node(1)
    node.sdo.RESPONSE_TIMEOUT = 0.05
    node.sdo.MAX_RETRIES = 1  # canopen counts attempts: 1 = no retry (0 would retry forever)
    rig.bus.set_faults(BusFaults(drop_probability=1.0))
    with pytest.raises(SdoCommunicationError):
        node.sdo.upload(0x1018, 1)
    rig.bus.set_faults(BusFaults())
    assert node.sdo[0x1018][1].raw == 0x9A
    rig.bus.bus_off(0.3)
    assert rig.server.stats().error_frames == 1  # the bus-off error frame went to the clients
    with pytest.raises(SdoCommunicationError):
        node.sdo.upload(0x1018, 1)  # nobody answers during bus-off
    with rig.bus.lock:
        assert 0x8140 in rig.bus.drive(1).emcy_sent  # the drives' connection-lost reaction ran
    assert _wait(lambda: not rig.bus.bus_off_active)
    node.sdo.RESPONSE_TIMEOUT = 0.3
    assert node.sdo[0x1018][1].raw == 0x9A
