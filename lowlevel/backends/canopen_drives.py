"""What the canopen master knows of its drives, from the frames they send, and the faults it implies.

:class:`DriveSet` keeps one :class:`DriveView` per configured drive and updates it from the
frames of that node: TPDO1 (statusword → CiA 402 state, wheel velocity or foot position), TPDO3
(wheel position, stamped in robot time, and the following error), TPDO4 (current, DC link voltage, temperature), EMCY
(fault ``emcy_0x<code>`` naming the node) and heartbeat (fault ``nmt_state`` when a drive leaves
OPERATIONAL). Once per cycle it counts the missing TPDO1s (fault ``tpdo_timeout`` after
``missed_cycles_fault`` in a row) and checks the heartbeats (``heartbeat_lost`` after
``drive_heartbeat_timeout_ms``) and, while enabled, the CiA 402 states (``drive_state``). Each
fault is latched once per occurrence until :meth:`DriveSet.reset_latches`.

Counts convert with ``wheel_counts_per_rev`` (counts per 2π rad) and ``foot_counts_per_mm``
(counts per mm of foot travel, 1000× per m). Times come from the backend's clocks.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np

from core import messages
from core.wire_status import DRIVE_CURRENT_A_MAX, DRIVE_DC_BUS_V_MAX, DRIVE_TEMPERATURE_C_RANGE
from lowlevel.canopen_config import CanopenConfig, DriveEntry
from lowlevel.drivers import cia301
from lowlevel.drivers.cia301 import NmtState
from lowlevel.drivers.cia402 import CW_DISABLE_VOLTAGE, State402, decode_statusword
from lowlevel.drivers.errors import FrameError
from lowlevel.drivers.pdo import EMCY_NAMES, parse_tpdo1, parse_tpdo3, parse_tpdo4
from lowlevel.mocap_source import FloatArray

_LOG = logging.getLogger("archer.lowlevel.canopen")


@dataclass
class DriveView:
    """What the master knows of one drive."""

    entry: DriveEntry
    counts_per_unit: float
    statusword: int = 0
    state: State402 = State402.NOT_READY_TO_SWITCH_ON
    value: int = 0
    position: int = 0
    t_position: float = 0.0
    velocity: float = 0.0
    got_tpdo: bool = False
    missed: int = 0
    tpdo_fault: bool = False
    hb_t: float | None = None
    hb_state: NmtState | None = None
    hb_fault: bool = False
    controlword: int = CW_DISABLE_VOLTAGE
    last_emcy: int = 0
    last_emcy_t: float = 0.0
    current_permille: int = 0
    dc_bus_mv: int = 0
    temperature_dc: int = 0
    following_error: int = 0

    @property
    def node(self) -> int:
        return self.entry.node


@dataclass
class CycleStats:
    """Counters and the SYNC → last TPDO latencies (s) of recent cycles."""

    cycles: int = 0
    complete: int = 0
    skipped: int = 0
    missed_tpdos: int = 0
    late_frames: int = 0
    bad_frames: int = 0
    imu_samples: int = 0
    sync_to_tpdo: deque[float] = field(default_factory=lambda: deque(maxlen=20000))


class DriveSet:
    """The drives of a :class:`~lowlevel.canopen_config.CanopenConfig`, updated from their frames.

    ``fault(code, message)`` receives the faults; ``robot_time()`` stamps a TPDO3 (s, now),
    ``bus_time()`` a heartbeat (s, the heartbeat time base), ``cycle_time()`` an EMCY (s, the
    robot time of the current cycle)."""

    def __init__(
        self,
        config: CanopenConfig,
        *,
        stats: CycleStats,
        fault: Callable[[str, str], None],
        robot_time: Callable[[], float],
        bus_time: Callable[[], float],
        cycle_time: Callable[[], float],
    ) -> None:
        self.config = config
        self.stats = stats
        self._fault = fault
        self._robot_time = robot_time
        self._bus_time = bus_time
        self._cycle_time = cycle_time
        wheel_cpu = config.wheel_counts_per_rev / (2.0 * math.pi)
        foot_cpu = config.foot_counts_per_mm * 1000.0
        self.drives = [DriveView(d, wheel_cpu if d.kind == "wheel" else foot_cpu) for d in config.drives]
        self.by_node = {d.node: d for d in self.drives}
        self._wheels = sorted((d for d in self.drives if d.entry.kind == "wheel"), key=lambda d: d.entry.wheel)
        self._foot = next(d for d in self.drives if d.entry.kind == "foot")

    # ------------------------------------------------------------------ frames

    def handle(self, msg: can.Message) -> int | None:
        """Process one received data frame of a drive; the node id if it is a TPDO1.

        A frame of an unknown node is ignored; a malformed one is counted in ``stats.bad_frames``."""
        cob = msg.arbitration_id
        data = bytes(msg.data[: msg.dlc])
        base, node = cob & 0x780, cob & 0x7F
        drive = self.by_node.get(node)
        if drive is None:
            return None
        try:
            if base == cia301.TPDO_BASES[0]:
                statusword, value = parse_tpdo1(data)
                self._on_tpdo1(drive, statusword, value)
                return node
            if base == cia301.TPDO_BASES[2]:
                position, drive.following_error = parse_tpdo3(data)
                if drive.entry.kind == "wheel":
                    drive.position, drive.t_position = position, self._robot_time()
            elif base == cia301.TPDO_BASES[3]:
                drive.current_permille, drive.dc_bus_mv, drive.temperature_dc = parse_tpdo4(data)
            elif base == cia301.EMCY_BASE:
                self._on_emcy(cia301.parse_emcy(msg))
            elif base == cia301.HEARTBEAT_BASE:
                _, state = cia301.parse_heartbeat(msg)
                self._on_heartbeat(drive, state)
        except FrameError as exc:
            self.stats.bad_frames += 1
            _LOG.debug("bad frame 0x%03X: %s", cob, exc)
        return None

    def _on_tpdo1(self, drive: DriveView, statusword: int, value: int) -> None:
        drive.statusword = statusword
        drive.state = decode_statusword(statusword)
        drive.value = value
        drive.got_tpdo = True
        if drive.entry.kind == "wheel":
            drive.velocity = value / drive.counts_per_unit

    def _on_emcy(self, emcy: cia301.Emcy) -> None:
        drive = self.by_node[emcy.node]
        drive.last_emcy, drive.last_emcy_t = emcy.code, self._cycle_time()
        if emcy.code == 0:
            return
        name = EMCY_NAMES.get(emcy.code, "error")
        self._fault(f"emcy_0x{emcy.code:04X}", f"node {emcy.node} {name} (error register 0x{emcy.register:02X})")

    def _on_heartbeat(self, drive: DriveView, state: NmtState) -> None:
        drive.hb_t = self._bus_time()
        drive.hb_fault = False
        if state is not NmtState.OPERATIONAL and drive.hb_state is NmtState.OPERATIONAL:
            self._fault("nmt_state", f"node {drive.node} heartbeat reports {state.name} (expected OPERATIONAL)")
        drive.hb_state = state

    # ------------------------------------------------------------------ per cycle

    def begin_cycle(self) -> None:
        """Before a SYNC: no drive has sent this cycle's TPDO1 yet."""
        for drive in self.drives:
            drive.got_tpdo = False

    def count_tpdos(self) -> None:
        """After a recorded cycle: a drive without its TPDO1 for ``missed_cycles_fault`` cycles faults."""
        for drive in self.drives:
            if drive.got_tpdo:
                drive.missed = 0
                drive.tpdo_fault = False
            else:
                drive.missed += 1
                if drive.missed >= self.config.missed_cycles_fault and not drive.tpdo_fault:
                    drive.tpdo_fault = True
                    self._fault("tpdo_timeout", f"node {drive.node}: no TPDO for {drive.missed} cycles after SYNC")

    def heartbeat_overdue(self, now: float) -> bool:
        """Whether a drive's heartbeat is older than ``drive_heartbeat_timeout_ms`` at bus time ``now``
        and not yet reported."""
        timeout = self.config.drive_heartbeat_timeout_ms / 1000.0
        return any(d.hb_t is not None and now - d.hb_t > timeout and not d.hb_fault for d in self.drives)

    def check(self, now: float, enabled: bool) -> bool:
        """Fault ``heartbeat_lost`` for an overdue heartbeat at bus time ``now`` and, while ``enabled``,
        ``drive_state`` for a drive that left OPERATION ENABLED; whether still enabled."""
        timeout = self.config.drive_heartbeat_timeout_ms / 1000.0
        for drive in self.drives:
            if drive.hb_t is not None and now - drive.hb_t > timeout and not drive.hb_fault:
                drive.hb_fault = True
                self._fault("heartbeat_lost", f"node {drive.node}: no heartbeat for {1e3 * (now - drive.hb_t):.0f} ms")
            if enabled and drive.got_tpdo and drive.state is not State402.OPERATION_ENABLED:
                enabled = False
                self._fault("drive_state", f"node {drive.node} left OPERATION ENABLED: {drive.state.name}")
        return enabled

    def reset_latches(self) -> None:
        """Each drive's heartbeat and TPDO fault latches cleared (the operator's reset)."""
        for drive in self.drives:
            drive.hb_fault = False
            drive.tpdo_fault = False

    # ------------------------------------------------------------------ readings

    def wheel_speeds(self) -> FloatArray:
        """Wheel velocities (rad/s), wheel order."""
        return np.array([d.velocity for d in self._wheels])

    def wheel_angles(self, t: float) -> FloatArray:
        """Wheel angles (rad) at robot time ``t`` s: the last TPDO3 extrapolated with the velocity."""
        return np.array([d.position / d.counts_per_unit + d.velocity * (t - d.t_position) for d in self._wheels])

    def foot_deflection(self) -> float:
        """Foot travel (m) of the last TPDO1."""
        return self._foot.value / self._foot.counts_per_unit

    def statuses(self) -> tuple[messages.DriveStatus, ...]:
        """Each drive's CiA 402 state, statusword, last EMCY and TPDO4 telemetry, for ``LowlevelStatus.drives``."""
        out = []
        for d in self.drives:
            current_a, dc_bus_v, temperature_c = _telemetry(d)
            out.append(
                messages.DriveStatus(
                    node=d.node,
                    state=d.state.name,
                    statusword=d.statusword & 0xFFFF,
                    last_emcy=d.last_emcy,
                    last_emcy_t=d.last_emcy_t,
                    current_a=current_a,
                    dc_bus_v=dc_bus_v,
                    temperature_c=temperature_c,
                    following_error=d.following_error,
                )
            )
        return tuple(out)


def _telemetry(d: DriveView) -> tuple[float, float, float]:
    """(current A, DC link V, temperature °C) of the TPDO4 of ``d``, clamped into the wire bounds:
    current = ‰ × rated mA / 10⁶, DC link = mV / 1000, temperature = (0.1 °C) / 10."""
    current_a = d.current_permille * d.entry.rated_current_ma / 1e6
    lo, hi = DRIVE_TEMPERATURE_C_RANGE
    return (
        max(-DRIVE_CURRENT_A_MAX, min(DRIVE_CURRENT_A_MAX, current_a)),
        min(DRIVE_DC_BUS_V_MAX, d.dc_bus_mv / 1000.0),
        max(lo, min(hi, d.temperature_dc / 10.0)),
    )
