"""The static bus checks: every configured node, its identity, its PDO mapping, heartbeats, EMCY, supply.

Its own master on the bus (``canopen`` over :func:`lowlevel.backends.canopen.open_can_bus`), before
the lowlevel's commissioning (:class:`~lowlevel.backends.canopen.CanopenBackend` resets communication
again, so nothing written here stays): NMT reset communication and the boot-ups (``bus.nodes``); per
node by SDO the device type 0x1000 and identity 0x1018:1..3 against the EDS's (vendor: configs/canopen.toml
``vendor_id``) (``bus.identity``); the archer PDO mapping (RPDO1, TPDO1, TPDO3 of the module docstring
of :mod:`lowlevel.backends.canopen`) written with ``canopen`` and every communication and mapping
entry read back raw (``bus.pdo``); the heartbeat producer 0x1017 set to ``drive_heartbeat_ms`` and the
heartbeats' mean period over a window (``bus.heartbeat``); no EMCY received with a non-zero code and
0x1001 / 0x603F zero (``bus.emcy``); the DC link voltage 0x6079 (mV) inside ``preflight.supply_v``
(``supply``). The serial numbers 0x1018:4 go into the pass marker.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any

import can
import canopen
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from core.messages import PreflightCheck
from lowlevel.canopen_config import CanopenConfig, DriveEntry
from lowlevel.drivers import cia301
from lowlevel.drivers.cia301 import NmtCommand
from lowlevel.drivers.pdo import EMCY_NAMES
from lowlevel.drivers.socketcand import open_can_bus
from lowlevel.preflight.checks import failed, not_run, passed, range_check
from lowlevel.preflight.config import PreflightConfig
from lowlevel.preflight.errors import PreflightError

_SDO_ERRORS = (SdoAbortedError, SdoCommunicationError, canopen.ObjectDictionaryError, KeyError)


@dataclass
class BusFindings:
    """What the static checks read: ``answered`` nodes, ``serials`` 0x1018:4 by node, the checks."""

    answered: set[int] = field(default_factory=set)
    serials: dict[int, int] = field(default_factory=dict)
    checks: list[PreflightCheck] = field(default_factory=list)


def expected_pdos(entry: DriveEntry, wheel_position_every: int, telemetry_every: int) -> dict[tuple[int, int], int]:
    """(index, sub) → value of the archer mapping of a drive: communication cob-id / type, mapping entries."""
    n = entry.node
    feedback = 0x606C0020 if entry.kind == "wheel" else 0x60640020
    out = {
        (0x1400, 1): 0x200 + n,
        (0x1400, 2): 1,
        (0x1600, 0): 2,
        (0x1600, 1): 0x60400010,
        (0x1600, 2): 0x60710010,
        (0x1800, 1): 0x180 + n,
        (0x1800, 2): 1,
        (0x1A00, 0): 2,
        (0x1A00, 1): 0x60410010,
        (0x1A00, 2): feedback,
    }
    out.update(
        {(0x1802, 1): 0x380 + n, (0x1802, 2): wheel_position_every if entry.kind == "wheel" else telemetry_every}
    )
    out.update({(0x1A02, 0): 2, (0x1A02, 1): 0x60640020, (0x1A02, 2): 0x60F40020})
    out.update({(0x1803, 1): 0x480 + n, (0x1803, 2): telemetry_every, (0x1A03, 0): 3})
    out.update({(0x1A03, 1): 0x60780010, (0x1A03, 2): 0x60790020, (0x1A03, 3): 0x22A20010})
    return out


def _map(node: canopen.RemoteNode, entry: DriveEntry, wheel_position_every: int, telemetry_every: int) -> None:
    """Write the archer mapping (as the lowlevel's commissioning does)."""
    position_every = wheel_position_every if entry.kind == "wheel" else telemetry_every
    channels: list[tuple[Any, int, tuple[int, ...], int]] = [
        (node.rpdo[1], cia301.RPDO_BASES[0], (0x6040, 0x6071), 1),
        (node.tpdo[1], cia301.TPDO_BASES[0], (0x6041, 0x606C if entry.kind == "wheel" else 0x6064), 1),
        (node.tpdo[3], cia301.TPDO_BASES[2], (0x6064, 0x60F4), position_every),
        (node.tpdo[4], cia301.TPDO_BASES[3], (0x6078, 0x6079, 0x22A2), telemetry_every),
    ]
    for pdo, base, variables, trans in channels:
        pdo.cob_id = base + entry.node
        pdo.clear()
        for index in variables:
            pdo.add_variable(index)
        pdo.trans_type = trans
        pdo.enabled = True
        pdo.save()


def _raw(node: canopen.RemoteNode, index: int, sub: int) -> int:
    obj = node.sdo[index]
    var = obj[sub] if isinstance(obj, canopen.sdo.SdoRecord | canopen.sdo.SdoArray) else obj
    return int(var.raw)


class _Listener:
    """Heartbeats (time, state) and EMCYs of the configured nodes, from the notifier thread."""

    def __init__(self, nodes: set[int]) -> None:
        self.nodes = nodes
        self.lock = threading.Lock()
        self.booted: set[int] = set()
        self.beats: dict[int, list[float]] = {n: [] for n in nodes}
        self.emcy: list[tuple[int, int]] = []

    def heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        node = can_id - cia301.HEARTBEAT_BASE
        with self.lock:
            if bytes(data[:1]) == b"\x00":
                self.booted.add(node)
            self.beats[node].append(time.monotonic())

    def emergency(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) >= 2:
            with self.lock:
                self.emcy.append((can_id - cia301.EMCY_BASE, int.from_bytes(bytes(data[:2]), "little")))


def check_bus(cfg: CanopenConfig, pf: PreflightConfig) -> BusFindings:
    """Run the static checks (module docstring) on the configured bus; never raises for what it finds."""
    findings = BusFindings()
    nodes = {d.node for d in cfg.drives}
    listener = _Listener(nodes)
    network = open_stand_network(cfg, "preflight")
    try:
        for node in nodes:
            network.subscribe(cia301.HEARTBEAT_BASE + node, listener.heartbeat)
            network.subscribe(cia301.EMCY_BASE + node, listener.emergency)
        deadline = time.monotonic() + cfg.boot_timeout
        while listener.booted < nodes and time.monotonic() < deadline:
            network.send_message(cia301.NMT_COB_ID, bytes((int(NmtCommand.RESET_COMMUNICATION), 0)))
            resend = time.monotonic() + 0.25
            while listener.booted < nodes and time.monotonic() < resend:
                time.sleep(0.005)
        findings.answered = set(listener.booted)
        missing = sorted(nodes - findings.answered)
        expected = f"nodes {sorted(nodes)} (configs/canopen.toml)"
        if missing:
            findings.checks.append(
                failed(
                    "bus.nodes",
                    f"answered {sorted(findings.answered)}",
                    expected,
                    f"no boot-up from node(s) {missing} within {cfg.boot_timeout:g} s after NMT reset communication: "
                    "check the drive's power, its node id (DIP switches / 0x2F... of the vendor), the CAN cable and "
                    "termination, and the bitrate",
                )
            )
        else:
            findings.checks.append(passed("bus.nodes", f"answered {sorted(findings.answered)}", expected))
        remotes = {}
        for entry in cfg.drives:
            if entry.node in findings.answered:
                remote = canopen.RemoteNode(entry.node, str(cfg.eds_path))
                network.add_node(remote)
                remote.sdo.RESPONSE_TIMEOUT = cfg.sdo_timeout
                remotes[entry.node] = (entry, remote)
        findings.checks.append(_identity(cfg, remotes, findings))
        findings.checks.append(_pdo(cfg, remotes))
        with listener.lock:
            for beats in listener.beats.values():
                beats.clear()
        for _, remote in remotes.values():
            try:
                remote.sdo[0x1017].raw = cfg.drive_heartbeat_ms
            except _SDO_ERRORS:
                pass  # reported by the heartbeat check (no period)
        time.sleep(pf.heartbeat_window_s)
        findings.checks.append(_heartbeat(cfg, pf, listener, sorted(remotes)))
        findings.checks.append(_emcy(remotes, listener))
        findings.checks.append(_supply(pf, remotes))
    finally:
        network.disconnect()
    return findings


def open_stand_network(cfg: CanopenConfig, tool: str) -> canopen.Network:
    """A connected CANopen master of the configured bus for a stand tool (``archer preflight``, ``drives``,
    ``calibrate``: ``tool`` names it in the errors), once no other master drives the bus (waiting for that
    also lets a new socketcand client settle). :class:`PreflightError` when the bus cannot be opened or is
    mastered (the network is then disconnected)."""
    try:
        network = canopen.Network(open_can_bus(cfg.bus.bus_kwargs()))
    except (can.CanError, OSError) as exc:
        raise PreflightError(
            f"cannot open the CAN bus {cfg.bus.bus_kwargs()}: {exc} (is `archer hil` running?)"
        ) from exc
    network.NOTIFIER_CYCLE = 0.05
    network.connect()
    try:
        _refuse_if_mastered(network, cfg, tool)
    except PreflightError:
        network.disconnect()
        raise
    return network


def _refuse_if_mastered(network: canopen.Network, cfg: CanopenConfig, tool: str) -> None:
    """:class:`PreflightError` if another master drives the bus (its SYNC or its heartbeat seen within 3 of
    its heartbeat periods): the stack guard asks the Zenoh mesh, this asks the bus itself."""
    seen: list[int] = []
    master = cia301.HEARTBEAT_BASE + cfg.master_node_id
    for cob in (cia301.SYNC_COB_ID, master):
        network.subscribe(cob, lambda can_id, data, timestamp: seen.append(can_id))
    time.sleep(max(0.1, 3 * cfg.master_heartbeat_ms / 1000.0))
    for cob in (cia301.SYNC_COB_ID, master):
        network.unsubscribe(cob)
    if seen:
        what = "SYNC" if cia301.SYNC_COB_ID in seen else f"the heartbeat of node {cfg.master_node_id}"
        raise PreflightError(
            f"another CANopen master is active on the bus ({what} seen): a lowlevel is running — stop it first "
            f"({tool} is a master itself and would reset the drives under it)"
        )


def _identity(
    cfg: CanopenConfig, remotes: dict[int, tuple[DriveEntry, canopen.RemoteNode]], findings: BusFindings
) -> PreflightCheck:
    if not remotes:
        return not_run("bus.identity", "no node answered")
    od: Any = canopen.import_od(str(cfg.eds_path), 1)
    want = {
        (0x1000, 0): ("device type", int(od[0x1000].default)),
        (0x1018, 1): ("vendor id", cfg.vendor_id),
        (0x1018, 2): ("product code", int(od[0x1018][2].default)),
        (0x1018, 3): ("revision", int(od[0x1018][3].default)),
    }
    problems = []
    for node, (_, remote) in sorted(remotes.items()):
        try:
            for (index, sub), (what, expected) in want.items():
                value = _raw(remote, index, sub)
                if value != expected:
                    problems.append(
                        f"node {node} {what} 0x{index:04X}:{sub} is 0x{value:08X}, expected 0x{expected:08X}"
                    )
            findings.serials[node] = _raw(remote, 0x1018, 4)
        except _SDO_ERRORS as exc:
            problems.append(f"node {node}: reading its identity failed: {exc}")
    expected_text = ", ".join(f"{what} 0x{v:08X}" for what, v in want.values()) + f" ({cfg.eds_path.name})"
    if problems:
        return failed(
            "bus.identity",
            "; ".join(problems),
            expected_text,
            "a drive of another model, firmware or vendor is on that node id: fit the drive the EDS describes, "
            "or give configs/canopen.toml (vendor_id, eds) that drive's EDS after checking its objects",
        )
    return passed("bus.identity", f"{len(remotes)} drives match", expected_text)


def _pdo(cfg: CanopenConfig, remotes: dict[int, tuple[DriveEntry, canopen.RemoteNode]]) -> PreflightCheck:
    if not remotes:
        return not_run("bus.pdo", "no node answered")
    problems = []
    for node, (entry, remote) in sorted(remotes.items()):
        try:
            _map(remote, entry, cfg.wheel_position_every, cfg.telemetry_every)
            for (index, sub), expected in expected_pdos(entry, cfg.wheel_position_every, cfg.telemetry_every).items():
                value = _raw(remote, index, sub)
                if index in (0x1400, 0x1800, 0x1802) and sub == 1:  # cob-id: valid (bit 31 clear), RTR bit ignored
                    value &= ~cia301.COB_ID_NO_RTR
                if value != expected:
                    problems.append(f"node {node} 0x{index:04X}:{sub} reads 0x{value:X}, written 0x{expected:X}")
        except _SDO_ERRORS as exc:
            problems.append(f"node {node}: the mapping was refused: {exc}")
    expected_text = "RPDO1 0x6040+0x6071, TPDO1 0x6041+feedback, TPDO3 0x6064 (wheels), read back as written"
    if problems:
        return failed(
            "bus.pdo",
            "; ".join(problems[:4]),
            expected_text,
            "the drive does not keep the PDO mapping the lowlevel needs: check its PDO capabilities (EDS/DCF) "
            "and firmware, or a stored mapping that locks the PDOs",
        )
    return passed("bus.pdo", f"{len(remotes)} drives mapped", expected_text)


def _heartbeat(cfg: CanopenConfig, pf: PreflightConfig, listener: _Listener, nodes: list[int]) -> PreflightCheck:
    if not nodes:
        return not_run("bus.heartbeat", "no node answered")
    period = cfg.drive_heartbeat_ms / 1000.0
    lo, hi = period * (1.0 - pf.heartbeat_tolerance), period * (1.0 + pf.heartbeat_tolerance)
    values, problems = [], []
    with listener.lock:
        beats = {n: list(listener.beats[n]) for n in nodes}
    for node in nodes:
        times = beats[node]
        if len(times) < 3:
            problems.append(f"node {node}: {len(times)} heartbeats in {pf.heartbeat_window_s:g} s")
            continue
        mean = (times[-1] - times[1]) / (len(times) - 2)  # the first one may be the boot-up's
        values.append(f"node {node} {1e3 * mean:.0f} ms")
        if not lo <= mean <= hi:
            problems.append(f"node {node} every {1e3 * mean:.0f} ms")
    expected = f"{1e3 * lo:.0f}..{1e3 * hi:.0f} ms (canopen.drive_heartbeat_ms {cfg.drive_heartbeat_ms})"
    if problems:
        return failed(
            "bus.heartbeat",
            "; ".join(values + problems),
            expected,
            "the drive does not produce its heartbeat at 0x1017's period: check 0x1017 is writable and the bus "
            "is not overloaded (candump); a missing one also faults the lowlevel (heartbeat_lost)",
        )
    return passed("bus.heartbeat", ", ".join(values), expected)


def _emcy(remotes: dict[int, tuple[DriveEntry, canopen.RemoteNode]], listener: _Listener) -> PreflightCheck:
    if not remotes:
        return not_run("bus.emcy", "no node answered")
    with listener.lock:
        received = [(n, c) for n, c in listener.emcy if c != 0]
    problems = [f"node {n} EMCY 0x{c:04X} ({EMCY_NAMES.get(c, 'error')})" for n, c in received]
    for node, (_, remote) in sorted(remotes.items()):
        try:
            register, code = _raw(remote, 0x1001, 0), _raw(remote, 0x603F, 0)
        except _SDO_ERRORS as exc:
            problems.append(f"node {node}: reading 0x1001 / 0x603F failed: {exc}")
            continue
        if register or code:
            problems.append(f"node {node} error register 0x{register:02X}, error code 0x{code:04X}")
    if problems:
        return failed(
            "bus.emcy",
            "; ".join(problems),
            "no EMCY; 0x1001 = 0, 0x603F = 0",
            "a drive reports an error: read it in the vendor's tool, fix its cause (supply, motor, encoder, STO), "
            "then power-cycle or fault-reset it",
        )
    return passed("bus.emcy", "none pending", "no EMCY; 0x1001 = 0, 0x603F = 0")


def _supply(pf: PreflightConfig, remotes: dict[int, tuple[DriveEntry, canopen.RemoteNode]]) -> PreflightCheck:
    if not remotes:
        return not_run("supply", "no node answered")
    lo, hi = pf.supply_v
    volts: dict[int, float] = {}
    for node, (_, remote) in sorted(remotes.items()):
        try:
            volts[node] = _raw(remote, 0x6079, 0) / 1000.0
        except _SDO_ERRORS as exc:
            return PreflightCheck(
                name="supply",
                passed=False,
                value=f"node {node}: 0x6079 unreadable",
                expected=f"{lo:g}..{hi:g} V",
                hint=f"the drive does not serve the DC link voltage 0x6079 ({exc}): check its EDS / firmware",
            )
    node, worst = min(volts.items(), key=lambda kv: min(kv[1] - lo, hi - kv[1]))
    check = range_check(
        "supply",
        worst,
        lo,
        hi,
        "V",
        f"node {node}'s DC link is {worst:g} V: charge or replace the battery, check the supply's setting and the "
        "power wiring (preflight.supply_v is the allowed range)",
    )
    text = ", ".join(f"node {n} {v:g} V" for n, v in volts.items())
    return PreflightCheck(name=check.name, passed=check.passed, value=text, expected=check.expected, hint=check.hint)
