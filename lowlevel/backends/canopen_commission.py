"""Commissioning the CANopen network before the cycle starts (the ``canopen`` package).

NMT reset communication until every drive has booted (:func:`await_boot_ups`); each drive over
SDO (:func:`commission_drive`); NMT start until every drive's heartbeat reports OPERATIONAL
(:func:`start_and_await_operational`).

Per drive, in order: the vendor id (0x1018:1), the rated current 0x6075 and rated torque 0x6076
read and checked against ``configs/canopen.toml`` (never written); the limits' torque checked
against that rating × ``peak_torque_ratio`` (:mod:`lowlevel.drive_limits`); mode 0x6060 = 10 (CST)
written and 0x6061 read back; max torque 0x6072 from the robot's limits profile written and read
back; target torque 0x6071 = 0; abort connection option 0x6007; heartbeat consumer 0x1016:1 =
master id << 16 | ms; producer 0x1017; and the PDO mapping of :mod:`lowlevel.drivers.pdo`.

Any mismatch or SDO error raises :class:`~lowlevel.errors.LowlevelError` naming the node and the
object; the caller (:meth:`lowlevel.backends.canopen.CanopenBackend.start`) closes the bus.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import canopen
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from core.params import Robot
from lowlevel.canopen_config import CanopenConfig, DriveEntry
from lowlevel.drive_limits import check_torque_rating, max_torque_permille
from lowlevel.drivers import cia301
from lowlevel.drivers.cia301 import NmtCommand, NmtState
from lowlevel.drivers.cia402 import MODE_CST
from lowlevel.errors import LowlevelError


def await_boot_ups(network: canopen.Network, nodes: set[int], timeout: float) -> None:
    """NMT reset communication (repeated every 0.25 s) until every node of ``nodes`` has sent its
    boot-up; :class:`LowlevelError` naming the silent ones after ``timeout`` s."""
    booted: set[int] = set()

    def on_frame(can_id: int, data: bytearray, timestamp: float) -> None:
        if bytes(data[:1]) == b"\x00":
            booted.add(can_id - cia301.HEARTBEAT_BASE)

    for node in nodes:
        network.subscribe(cia301.HEARTBEAT_BASE + node, on_frame)
    deadline = time.monotonic() + timeout
    while not booted >= nodes:
        if time.monotonic() > deadline:
            raise LowlevelError(_missing("boot-up after NMT reset communication", nodes, booted, timeout))
        network.send_message(cia301.NMT_COB_ID, bytes((int(NmtCommand.RESET_COMMUNICATION), 0)))
        resend = time.monotonic() + 0.25
        while not booted >= nodes and time.monotonic() < resend:
            time.sleep(0.005)


def start_and_await_operational(
    network: canopen.Network, nodes: set[int], timeout: float, wait_step: Callable[[], None]
) -> None:
    """NMT start, then until every node's heartbeat reports OPERATIONAL (frames handled by the
    canopen notifier; ``wait_step`` runs meanwhile); :class:`LowlevelError` after ``timeout`` s."""
    states: dict[int, int] = {}

    def on_frame(can_id: int, data: bytearray, timestamp: float) -> None:
        if data:
            states[can_id - cia301.HEARTBEAT_BASE] = data[0] & 0x7F

    for node in nodes:
        network.subscribe(cia301.HEARTBEAT_BASE + node, on_frame)
    network.send_message(cia301.NMT_COB_ID, bytes((int(NmtCommand.START), 0)))
    operational = int(NmtState.OPERATIONAL)
    deadline = time.monotonic() + timeout
    while not all(states.get(n) == operational for n in nodes):
        if time.monotonic() > deadline:
            seen = {n for n, s in states.items() if s == operational}
            raise LowlevelError(_missing("OPERATIONAL heartbeat", nodes, seen, timeout))
        wait_step()
        time.sleep(0.005)


def _missing(what: str, nodes: set[int], seen: set[int], timeout: float) -> str:
    return f"canopen: no {what} from drive node(s) {sorted(nodes - seen)} within {timeout:g} s"


def commission_drive(
    network: canopen.Network, entry: DriveEntry, *, robot: Robot, config: CanopenConfig, allow_sim_limits: bool
) -> None:
    """Check, configure and map the drive ``entry`` on ``network``; :class:`LowlevelError` on any refusal."""
    node = canopen.RemoteNode(entry.node, str(config.eds_path))
    network.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = config.sdo_timeout
    try:
        sdo_expect(node, 0x1018, 1, config.vendor_id, "vendor id")
        sdo_expect(node, 0x6075, 0, entry.rated_current_ma, "rated current (mA)")
        sdo_expect(node, 0x6076, 0, entry.rated_torque_mnm, "rated torque (mN·m)")
        # The limits' torque for this drive within its rated torque (just read back) × the peak ratio.
        check_torque_rating(
            robot, entry, entry.rated_torque_mnm, config.peak_torque_ratio, allow_sim_limits=allow_sim_limits
        )
        sdo_write(node, 0x6060, 0, MODE_CST, "modes of operation")
        sdo_expect(node, 0x6061, 0, MODE_CST, "modes of operation display")
        permille = max_torque_permille(robot, entry, entry.rated_torque_mnm)
        sdo_write(node, 0x6072, 0, permille, "max torque (‰)", check=True)
        sdo_write(node, 0x6071, 0, 0, "target torque")
        sdo_write(node, 0x6007, 0, config.abort_connection_option, "abort connection option", check=True)
        consumer = (config.master_node_id << 16) | config.consumer_timeout_ms
        sdo_write(node, 0x1016, 1, consumer, "consumer heartbeat time", check=True)
        sdo_write(node, 0x1017, 0, config.drive_heartbeat_ms, "producer heartbeat time", check=True)
        map_pdos(node, entry, wheel_position_every=config.wheel_position_every, telemetry_every=config.telemetry_every)
    except (SdoAbortedError, SdoCommunicationError, canopen.ObjectDictionaryError, KeyError) as exc:
        raise LowlevelError(f"canopen: drive node {entry.node} ({entry.kind}) commissioning failed: {exc}") from exc


def _variable(node: canopen.RemoteNode, index: int, sub: int) -> Any:
    obj = node.sdo[index]
    return obj[sub] if isinstance(obj, canopen.sdo.SdoRecord | canopen.sdo.SdoArray) else obj


def sdo_read(node: canopen.RemoteNode, index: int, sub: int, what: str) -> Any:
    """Object ``index:sub`` of ``node`` over SDO; an abort or timeout is a :class:`LowlevelError`."""
    try:
        return _variable(node, index, sub).raw
    except (SdoAbortedError, SdoCommunicationError) as exc:
        raise LowlevelError(f"canopen: drive node {node.id}: reading 0x{index:04X}:{sub:02X} ({what}): {exc}") from exc


def sdo_expect(node: canopen.RemoteNode, index: int, sub: int, expected: int, what: str) -> None:
    """Read ``index:sub``; a value other than ``expected`` is a :class:`LowlevelError` naming both."""
    value = sdo_read(node, index, sub, what)
    if value != expected:
        raise LowlevelError(
            f"canopen: drive node {node.id}: object 0x{index:04X}:{sub:02X} ({what}) is {value}, "
            f"configs/canopen.toml expects {expected}"
        )


def sdo_write(node: canopen.RemoteNode, index: int, sub: int, value: int, what: str, *, check: bool = False) -> None:
    """Write ``value`` to ``index:sub`` (and read it back when ``check``); a refusal is a :class:`LowlevelError`."""
    try:
        _variable(node, index, sub).raw = value
    except (SdoAbortedError, SdoCommunicationError) as exc:
        raise LowlevelError(
            f"canopen: drive node {node.id}: writing {value} to 0x{index:04X}:{sub:02X} ({what}) refused: {exc}"
        ) from exc
    if check:
        sdo_expect(node, index, sub, value, what)


def map_pdos(node: canopen.RemoteNode, entry: DriveEntry, *, wheel_position_every: int, telemetry_every: int) -> None:
    """RPDO1 (controlword + target torque, synchronous), TPDO1 (statusword + velocity for a wheel,
    position for the foot, every SYNC), TPDO3 (position + following error 0x60F4, a wheel's every
    ``wheel_position_every`` SYNCs, the foot's every ``telemetry_every``) and TPDO4 (current 0x6078 +
    DC link 0x6079 + drive temperature 0x22A2 every ``telemetry_every`` SYNCs)."""
    rpdo = node.rpdo[1]
    rpdo.cob_id = cia301.RPDO_BASES[0] + entry.node
    rpdo.clear()
    rpdo.add_variable(0x6040)
    rpdo.add_variable(0x6071)
    rpdo.trans_type = 1
    rpdo.enabled = True
    rpdo.save()
    tpdo = node.tpdo[1]
    tpdo.cob_id = cia301.TPDO_BASES[0] + entry.node
    tpdo.clear()
    tpdo.add_variable(0x6041)
    tpdo.add_variable(0x606C if entry.kind == "wheel" else 0x6064)
    tpdo.trans_type = 1
    tpdo.enabled = True
    tpdo.save()
    tpdo3 = node.tpdo[3]
    tpdo3.cob_id = cia301.TPDO_BASES[2] + entry.node
    tpdo3.clear()
    tpdo3.add_variable(0x6064)
    tpdo3.add_variable(0x60F4)
    tpdo3.trans_type = wheel_position_every if entry.kind == "wheel" else telemetry_every
    tpdo3.enabled = True
    tpdo3.save()
    tpdo4 = node.tpdo[4]
    tpdo4.cob_id = cia301.TPDO_BASES[3] + entry.node
    tpdo4.clear()
    for index in (0x6078, 0x6079, 0x22A2):
        tpdo4.add_variable(index)
    tpdo4.trans_type = telemetry_every
    tpdo4.enabled = True
    tpdo4.save()
