"""A simulated CiA 402 drive modeled on the ELMO Gold Solo Twitter, as a pure state object.

No threads, no clock: the owner feeds frames (:meth:`Drive.handle`), SYNCs (:meth:`Drive.on_sync`)
and time (:meth:`Drive.tick`), and sends the frames each call returns. ``hil.bus`` does that on
a socketcand server; a test can do it with a fake clock.

CiA 301: NMT (boot-up 0x700+id data 0x00, pre-operational / operational / stopped, reset node
restores every object, reset communication 0x1000–0x1FFF, both re-boot into pre-operational),
SDO server (expedited and segmented upload/download, abort codes), heartbeat producer (0x1017,
ms) and consumer (0x1016 subs: node << 16 | ms; armed by the first heartbeat; on timeout EMCY
0x8130 and the 0x6007 reaction: 1 fault, 2 disable voltage, 3 quick stop), PDOs only in
OPERATIONAL: RPDOs with transmission type 0..240 are latched and applied at the next SYNC,
254/255 at once; TPDOs 1..240 every n SYNCs, 0 on SYNC when changed, 254/255 by event timer
(0x18xx:05, ms). Mapping changes follow CiA 301 (disable by COB-ID bit 31, count 0, entries,
count, enable) and are checked. EMCY (0x1014, default 0x80+id) carries 0x603F and 0x1001.

CiA 402 (modes 0x6060: 10 = cyclic synchronous torque): controlword 0x6040 / statusword 0x6041,
target torque 0x6071 (‰ of rated torque 0x6076, mN·m) saturated at max torque 0x6072 (‰,
statusword bit 11 while limiting), a first-order current-loop lag, torque actual 0x6077 and
current actual 0x6078 (‰), position actual 0x6064 (counts) and velocity actual 0x606C
(counts/s) from :meth:`Drive.set_feedback`. At SYNC the TPDOs sample first, then the latched
RPDOs are applied (as a drive samples its inputs at the SYNC instant).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import NamedTuple

import can

from core.params import Robot
from hil.od import EDS_PATH, ObjectStore, SdoAbort, Value
from lowlevel.drivers import cia301
from lowlevel.drivers.cia301 import (
    COB_ID_EXTENDED,
    COB_ID_INVALID,
    SDO_RX_BASE,
    AbortTransfer,
    DownloadSegment,
    InitiateDownload,
    InitiateUpload,
    MapEntry,
    NmtCommand,
    NmtState,
    SdoAbortCode,
    SdoRequestError,
    UploadSegment,
)
from lowlevel.drivers.cia402 import MODE_CST, State402, next_state, statusword

# EMCY error codes (CiA 301 table 21 / ELMO).
EMCY_NO_ERROR = 0x0000
EMCY_OVER_CURRENT = 0x8311
EMCY_UNDER_VOLTAGE = 0x3120
EMCY_FEEDBACK = 0x7300
EMCY_HEARTBEAT = 0x8130
EMCY_BUS_OFF_RECOVERED = 0x8140
EMCY_PDO_LENGTH = 0x8210
EMCY_PDO_LENGTH_EXCEEDED = 0x8220
EMCY_STO = 0xFF20

_ENABLED_STATES = (State402.READY_TO_SWITCH_ON, State402.SWITCHED_ON, State402.OPERATION_ENABLED)
_INT32 = 2**31


def error_register_for(code: int) -> int:
    """Error register 0x1001 for EMCY ``code``: bit 0 generic plus current / voltage / comms."""
    if code == EMCY_NO_ERROR:
        return 0x00
    register = 0x01
    if code >> 12 == 0x2 or code >> 8 == 0x83:
        register |= 0x02
    elif code >> 12 == 0x3:
        register |= 0x04
    elif code >> 12 == 0x4:
        register |= 0x08
    elif code >> 8 in (0x81, 0x82):
        register |= 0x10
    elif code >> 12 in (0x6, 0x7):
        register |= 0x20
    return register


@dataclass(frozen=True)
class DriveConfig:
    """Factory setup of one drive.

    :param kind: ``"wheel"`` (position in rad, counts/rad) or ``"foot"`` (foot deflection ℓ in m,
        counts/m of linear travel).
    :param rated_current_ma: 0x6075 (mA). :param rated_torque_mnm: 0x6076 (mN·m).
    :param max_torque_permille: 0x6072 (‰ of rated torque).
    :param counts_per_unit: encoder counts per rad (wheel) or per m (foot).
    :param torque_time_constant: current-loop lag (s); 0 for none.
    :param sdo_timeout: s without a segment before a segmented SDO transfer is aborted.
    """

    node_id: int
    kind: str
    rated_current_ma: int
    rated_torque_mnm: int
    max_torque_permille: int
    counts_per_unit: float
    torque_time_constant: float = 2e-4
    device_name: str = "Gold Solo Twitter (archer HIL)"
    eds_path: Path = EDS_PATH
    sdo_timeout: float = 1.0

    def __post_init__(self) -> None:
        if not 1 <= self.node_id <= 127:
            raise ValueError(f"node id {self.node_id} outside 1..127")
        if self.kind not in ("wheel", "foot"):
            raise ValueError(f"drive kind {self.kind!r} must be 'wheel' or 'foot'")
        if self.rated_current_ma <= 0 or self.rated_torque_mnm <= 0 or not 0 < self.max_torque_permille <= 0xFFFF:
            raise ValueError("rated current, rated torque and max torque must be positive (max torque ≤ 65535 ‰)")
        if self.counts_per_unit <= 0 or self.torque_time_constant < 0:
            raise ValueError("counts_per_unit must be > 0 and torque_time_constant ≥ 0")


def wheel_drive_config(robot: Robot, node_id: int) -> DriveConfig:
    """Wheel drive: rated current = the current clamp, rated torque = Kt × it, max = the limit."""
    rated_current = robot.actuators.wheel_current_max
    rated_torque = robot.actuators.wheel_torque_constant * rated_current
    return DriveConfig(
        node_id=node_id,
        kind="wheel",
        rated_current_ma=round(rated_current * 1000),
        rated_torque_mnm=round(rated_torque * 1000),
        max_torque_permille=min(0xFFFF, round(robot.limits.wheel_torque_max / rated_torque * 1000)),
        counts_per_unit=robot.actuators.wheel_encoder_counts_per_rev / (2 * math.pi),
    )


def foot_drive_config(robot: Robot, node_id: int = 4) -> DriveConfig:
    """Foot drive: rated torque = the motor torque limit, rated current = that / Kt."""
    foot = robot.foot
    return DriveConfig(
        node_id=node_id,
        kind="foot",
        rated_current_ma=round(foot.motor_torque_max / foot.motor_torque_constant * 1000),
        rated_torque_mnm=round(foot.motor_torque_max * 1000),
        max_torque_permille=1000,
        counts_per_unit=foot.encoder_counts_per_mm * 1000.0,
    )


def drive_configs(robot: Robot) -> tuple[DriveConfig, ...]:
    """ARCHER's four drives: nodes 1–3 wheels, node 4 foot."""
    return (*(wheel_drive_config(robot, n) for n in (1, 2, 3)), foot_drive_config(robot, 4))


class Transition(NamedTuple):
    """A CiA 402 state change at drive time ``t`` (s)."""

    t: float
    old: State402
    new: State402
    reason: str


@dataclass
class _Pdo:
    number: int
    cob_id: int
    valid: bool
    trans_type: int
    event_timer_ms: int
    entries: list[tuple[int, int, int]]
    sync_count: int = 0
    next_event: float = 0.0
    last_data: bytes | None = None

    @property
    def size(self) -> int:
        return sum(n for _, _, n in self.entries)


class ConsumerExpiry(NamedTuple):
    """A heartbeat-consumer timeout seen by a drive, all in drive time (s): the monitored ``node``,
    its ``timeout``, the ``last`` heartbeat consumed, the ``previous_tick`` (still within the
    timeout) and the tick that detected the expiry (``detected``). The detection is on time when
    ``previous_tick - last <= timeout < detected - last``: the first tick past the timeout."""

    node: int
    timeout: float
    last: float
    previous_tick: float
    detected: float


@dataclass
class _Consumer:
    """A monitored heartbeat: timeout (s), drive time of the last one (None: not armed yet)."""

    timeout: float
    last: float | None = None
    expired: bool = False


class _SdoKind(Enum):
    DOWNLOAD = "download"
    UPLOAD = "upload"


@dataclass
class _SdoSession:
    kind: _SdoKind
    index: int
    sub: int
    t_last: float
    toggle: int = 0
    size: int | None = None
    data: bytearray = field(default_factory=bytearray)
    offset: int = 0


class Drive:
    """One simulated drive; see the module docstring. Not thread-safe (one owner at a time)."""

    def __init__(self, config: DriveConfig):
        self.config = config
        self.node_id = config.node_id
        self.store = ObjectStore(
            config.eds_path,
            config.node_id,
            defaults={
                (0x6075, 0): config.rated_current_ma,
                (0x6076, 0): config.rated_torque_mnm,
                (0x6072, 0): config.max_torque_permille,
                (0x1008, 0): config.device_name,
            },
            validate=self._validate,
            on_write=self._on_write,
        )
        self.nmt_state: NmtState | None = None
        self.state = State402.NOT_READY_TO_SWITCH_ON
        self.transitions: list[Transition] = []
        self.consumer_expiries: list[ConsumerExpiry] = []
        self.emcy_sent: list[int] = []
        self.rpdo_errors = 0
        #: Times the parameters were stored (0x1010:1 written with the "save" signature).
        self.parameter_saves = 0
        self._t = 0.0
        self._t_prev = 0.0
        self._out: list[can.Message] = []
        self._cw_prev = 0
        self._torque = 0.0
        self._limited = False
        self._position = 0.0
        self._velocity = 0.0
        self._fault_persistent = False
        self._heartbeat_on = True
        self._hb_next = 0.0
        self._consumers: dict[int, _Consumer] = {}
        self._sdo_session: _SdoSession | None = None
        self._rpdos: list[_Pdo] = []
        self._tpdos: list[_Pdo] = []
        self._latched: dict[int, bytes] = {}
        self._pdo_length_reported = False
        self._rx_cobs: frozenset[int] | None = None
        self.store.providers.update(
            {
                (0x6041, 0): self._statusword,
                (0x6061, 0): lambda: self.store.get(0x6060),
                (0x6064, 0): lambda: _wrap_int32(round(self._position * self.config.counts_per_unit)),
                (0x606C, 0): lambda: _clamp(round(self._velocity * self.config.counts_per_unit), -_INT32, _INT32 - 1),
                (0x6077, 0): self._torque_permille,
                (0x6078, 0): self._torque_permille,
            }
        )
        self._load_pdos()
        self._load_consumers()

    # --- public API -------------------------------------------------------------------------

    @property
    def powered(self) -> bool:
        """True after :meth:`power_on`."""
        return self.nmt_state is not None

    def power_on(self) -> list[can.Message]:
        """Boot: INITIALISING → boot-up message → PRE-OPERATIONAL; CiA 402 → SWITCH ON DISABLED."""
        self._reset_application("power on")
        return self._drain()

    def handle(self, msg: can.Message, t: float | None = None) -> list[can.Message]:
        """Process one received frame; return the frames to send in response.

        ``t``: when the frame arrived, in drive time (default: the last :meth:`tick`). A monitored
        heartbeat is consumed at that instant, as a drive's CAN controller timestamps it: a tick
        that runs late does not age the heartbeats that arrived before it.
        """
        if not self.powered or msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return []
        cob = msg.arbitration_id
        data = bytes(msg.data[: msg.dlc])
        if cob == cia301.NMT_COB_ID:
            try:
                command, node = cia301.parse_nmt(msg)
            except cia301.FrameError:
                return []
            if node in (0, self.node_id):
                self._nmt(command)
            return self._drain()
        if cob - cia301.HEARTBEAT_BASE in self._consumers:
            self._heartbeat_received(cob - cia301.HEARTBEAT_BASE, self._t if t is None else t)
            return []
        if self.nmt_state is NmtState.STOPPED:
            return []
        if cob == self._sync_cob():
            return self.on_sync()
        if cob == SDO_RX_BASE + self.node_id:
            self._sdo(data)
            return self._drain()
        if self.nmt_state is NmtState.OPERATIONAL:
            for pdo in self._rpdos:
                if pdo.valid and pdo.cob_id == cob:
                    self._rpdo_received(pdo, data)
                    break
        return self._drain()

    def on_sync(self) -> list[can.Message]:
        """A SYNC: send the due synchronous TPDOs (sampled now), then apply latched RPDOs."""
        if self.nmt_state is not NmtState.OPERATIONAL:
            return []
        for pdo in self._tpdos:
            if not pdo.valid or pdo.trans_type > 240:
                continue
            data = self._pack(pdo)
            if pdo.trans_type == 0:
                if data != pdo.last_data:
                    self._send_tpdo(pdo, data)
                continue
            pdo.sync_count += 1
            if pdo.sync_count >= pdo.trans_type:
                pdo.sync_count = 0
                self._send_tpdo(pdo, data)
        latched, self._latched = self._latched, {}
        for number in sorted(latched):
            self._apply_rpdo(self._rpdos[number - 1], latched[number])
        return self._drain()

    def tick(self, dt: float, t: float) -> list[can.Message]:
        """Advance drive time to ``t`` (s) by ``dt`` (s): current loop, heartbeats, timeouts."""
        self._t_prev, self._t = self._t, t
        if not self.powered:
            return []
        self._update_torque(dt)
        if self.state is State402.FAULT_REACTION_ACTIVE:
            self._transition(State402.FAULT, "fault reaction complete")
        elif self.state is State402.QUICK_STOP_ACTIVE and self.store.get(0x605A) in (0, 1, 2):
            self._transition(State402.SWITCH_ON_DISABLED, "quick stop complete")
        self._heartbeat_producer(t)
        self._heartbeat_consumer(t)
        self._sdo_timeout(t)
        if self.nmt_state is NmtState.OPERATIONAL:
            for pdo in self._tpdos:
                if pdo.valid and pdo.trans_type >= 254 and pdo.event_timer_ms > 0 and t >= pdo.next_event:
                    pdo.next_event = max(pdo.next_event + pdo.event_timer_ms / 1000.0, t)
                    self._send_tpdo(pdo, self._pack(pdo))
        return self._drain()

    def set_feedback(self, position: float, velocity: float) -> None:
        """Encoder feedback: wheel angle (rad) and rate (rad/s), or foot deflection ℓ (m) and rate (m/s)."""
        self._position = position
        self._velocity = velocity

    def torque_command(self) -> float:
        """Motor torque the drive produces now (N·m at the motor shaft); 0 unless Operation Enabled."""
        return self._torque if self.state is State402.OPERATION_ENABLED else 0.0

    def inject_fault(self, code: int, *, persistent: bool = False) -> list[can.Message]:
        """Raise fault ``code`` (e.g. 0x8311 over-current, 0x3120 under-voltage, 0x7300 feedback).

        The drive goes through FAULT REACTION ACTIVE to FAULT and sends an EMCY. A persistent
        fault survives fault resets until :meth:`clear_fault_condition`.
        """
        self._fault_persistent = persistent
        self._enter_fault(code, f"injected fault 0x{code:04X}")
        return self._drain()

    def clear_fault_condition(self) -> None:
        """Remove the cause of a persistent fault (a fault reset is still needed)."""
        self._fault_persistent = False

    def stop_heartbeat(self) -> None:
        """Silence the heartbeat producer (the drive looks dead to the master)."""
        self._heartbeat_on = False

    def resume_heartbeat(self) -> None:
        """Restart the heartbeat producer."""
        self._heartbeat_on = True
        self._hb_next = self._t

    def connection_lost(self, reason: str, code: int = EMCY_BUS_OFF_RECOVERED) -> list[can.Message]:
        """A communication loss seen by the drive (e.g. bus-off): EMCY ``code`` and the 0x6007 reaction."""
        self._abort_connection(reason, code)
        return self._drain()

    def rx_cob_ids(self) -> frozenset[int]:
        """COB-IDs this drive consumes (NMT, SYNC, its SDO, valid RPDOs, monitored heartbeats).

        Computed when the PDOs, consumers or SYNC COB-ID change (it is asked for every frame)."""
        cobs = self._rx_cobs
        if cobs is None:
            ids = {cia301.NMT_COB_ID, self._sync_cob(), SDO_RX_BASE + self.node_id}
            ids.update(p.cob_id for p in self._rpdos if p.valid)
            ids.update(cia301.HEARTBEAT_BASE + n for n in self._consumers)
            cobs = self._rx_cobs = frozenset(ids)
        return cobs

    # --- NMT ---------------------------------------------------------------------------------

    def _nmt(self, command: NmtCommand) -> None:
        if command is NmtCommand.START:
            self.nmt_state = NmtState.OPERATIONAL
        elif command is NmtCommand.STOP:
            if self.nmt_state is not NmtState.STOPPED:
                self.nmt_state = NmtState.STOPPED
                if self.state is State402.OPERATION_ENABLED:
                    self._abort_connection("NMT stopped", EMCY_HEARTBEAT)
        elif command is NmtCommand.ENTER_PRE_OPERATIONAL:
            self.nmt_state = NmtState.PRE_OPERATIONAL
        elif command is NmtCommand.RESET_NODE:
            self._reset_application("NMT reset node")
        elif command is NmtCommand.RESET_COMMUNICATION:
            self._reset_communication()

    def _reset_application(self, reason: str) -> None:
        self.store.reset()
        self._torque = 0.0
        self._cw_prev = 0
        self._fault_persistent = False
        if self.state is not State402.SWITCH_ON_DISABLED:
            self._transition(State402.SWITCH_ON_DISABLED, reason)
        self._reset_communication()

    def _reset_communication(self) -> None:
        self.store.reset(0x1000, 0x1FFF)
        self._sdo_session = None
        self._latched.clear()
        self._load_pdos()
        self._load_consumers()
        self.nmt_state = NmtState.PRE_OPERATIONAL
        self._out.append(cia301.heartbeat_frame(self.node_id, NmtState.BOOTUP))
        self._hb_next = self._t + self.store.get(0x1017) / 1000.0

    # --- heartbeat ---------------------------------------------------------------------------

    def _heartbeat_producer(self, t: float) -> None:
        period = self.store.get(0x1017) / 1000.0
        if period <= 0 or not self._heartbeat_on or t < self._hb_next:
            return
        assert self.nmt_state is not None
        self._out.append(cia301.heartbeat_frame(self.node_id, self.nmt_state))
        self._hb_next = self._hb_next + period if t - self._hb_next < period else t + period

    def _load_consumers(self) -> None:
        consumers: dict[int, _Consumer] = {}
        for sub in range(1, self.store.get(0x1016, 0) + 1):
            value = self.store.get(0x1016, sub)
            node, ms = (value >> 16) & 0xFF, value & 0xFFFF
            if node and ms:
                consumers[node] = _Consumer(ms / 1000.0)
        self._consumers = consumers
        self._rx_cobs = None

    def _heartbeat_received(self, node: int, t: float) -> None:
        consumer = self._consumers[node]
        consumer.last = max(t, consumer.last) if consumer.last is not None else t
        consumer.expired = False

    def _heartbeat_consumer(self, t: float) -> None:
        for node, consumer in self._consumers.items():
            if consumer.last is None or consumer.expired:
                continue
            if t - consumer.last > consumer.timeout:
                consumer.expired = True
                self.consumer_expiries.append(ConsumerExpiry(node, consumer.timeout, consumer.last, self._t_prev, t))
                self._abort_connection(f"heartbeat of node {node} lost", EMCY_HEARTBEAT)

    def _abort_connection(self, reason: str, code: int) -> None:
        """EMCY ``code``; if the power stage is (being) enabled, the 0x6007 reaction."""
        option = self.store.get(0x6007)
        active = self.state in (*_ENABLED_STATES, State402.QUICK_STOP_ACTIVE)
        if option == 1 and active:
            self._enter_fault(code, reason)
            return
        self._emcy(code)
        if option == 2 and self.state in (*_ENABLED_STATES, State402.QUICK_STOP_ACTIVE):
            self._transition(State402.SWITCH_ON_DISABLED, reason)
        elif option == 3:
            if self.state is State402.OPERATION_ENABLED:
                self._transition(State402.QUICK_STOP_ACTIVE, reason)
            elif self.state in _ENABLED_STATES:
                self._transition(State402.SWITCH_ON_DISABLED, reason)

    # --- CiA 402 -----------------------------------------------------------------------------

    def _transition(self, new: State402, reason: str) -> None:
        old = self.state
        self.state = new
        if new is not State402.OPERATION_ENABLED:
            self._torque = 0.0
        self.transitions.append(Transition(self._t, old, new, reason))

    def _enter_fault(self, code: int, reason: str) -> None:
        self.store.set(0x603F, 0, code)
        self.store.set(0x1001, 0, error_register_for(code))
        if self.state not in (State402.FAULT, State402.FAULT_REACTION_ACTIVE):
            self._transition(State402.FAULT_REACTION_ACTIVE, reason)
        self._emcy(code)

    def _apply_controlword(self, controlword: int) -> None:
        previous, self._cw_prev = self._cw_prev, controlword
        if self.state is State402.FAULT and self._fault_persistent:
            return
        new = next_state(self.state, controlword, previous, quick_stop_option=self.store.get(0x605A))
        if new is self.state:
            return
        self._transition(new, f"controlword 0x{controlword:04X}")
        if new is State402.SWITCH_ON_DISABLED and self.store.get(0x603F) != EMCY_NO_ERROR:
            self.store.set(0x603F, 0, EMCY_NO_ERROR)
            self.store.set(0x1001, 0, 0)
            self._emcy(EMCY_NO_ERROR)

    def _statusword(self) -> int:
        undervoltage = self.store.get(0x603F) == EMCY_UNDER_VOLTAGE
        return statusword(self.state, voltage_enabled=not undervoltage, internal_limit=self._limited)

    def _torque_target(self) -> float:
        """Saturated target torque (N·m) of the current-loop input."""
        self._limited = False
        if self.state is not State402.OPERATION_ENABLED or self.store.get(0x6061) != MODE_CST:
            return 0.0
        target = self.store.get(0x6071)
        limit = self.store.get(0x6072)
        self._limited = abs(target) > limit
        return _clamp(target, -limit, limit) * self.store.get(0x6076) / 1e6

    def _update_torque(self, dt: float) -> None:
        target = self._torque_target()
        if self.state is not State402.OPERATION_ENABLED:
            self._torque = 0.0
            return
        tau = self.config.torque_time_constant
        alpha = 1.0 if tau <= 0 else 1.0 - math.exp(-max(dt, 0.0) / tau)
        self._torque += (target - self._torque) * alpha

    def _torque_permille(self) -> int:
        rated = self.store.get(0x6076)
        return _clamp(round(self.torque_command() * 1e6 / rated), -32768, 32767) if rated else 0

    # --- EMCY --------------------------------------------------------------------------------

    def _emcy(self, code: int) -> None:
        cob = self.store.get(0x1014)
        if self.nmt_state not in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL) or cob & COB_ID_INVALID:
            return
        register = self.store.get(0x1001)
        self._out.append(cia301.emcy_frame(self.node_id, code, register, cob_id=cob & 0x7FF))
        self.emcy_sent.append(code)

    # --- SDO server --------------------------------------------------------------------------

    def _abort(self, index: int, sub: int, code: int) -> None:
        self._sdo_session = None
        self._out.append(cia301.sdo_abort_frame(self.node_id, index, sub, code))

    def _sdo(self, data: bytes) -> None:
        try:
            request = cia301.parse_sdo_request(data)
        except SdoRequestError as exc:
            self._abort(exc.index, exc.sub, exc.code)
            return
        if isinstance(request, AbortTransfer):
            self._sdo_session = None
            return
        session = self._sdo_session
        if isinstance(request, DownloadSegment | UploadSegment):
            expected = _SdoKind.DOWNLOAD if isinstance(request, DownloadSegment) else _SdoKind.UPLOAD
            if session is None or session.kind is not expected:
                self._abort(0, 0, SdoAbortCode.UNKNOWN_COMMAND)
            elif request.toggle != session.toggle:
                self._abort(session.index, session.sub, SdoAbortCode.TOGGLE_BIT)
            elif isinstance(request, DownloadSegment):
                self._download_segment(session, request)
            else:
                self._upload_segment(session)
            return
        self._sdo_session = None
        try:
            if isinstance(request, InitiateDownload):
                self._initiate_download(request)
            elif isinstance(request, InitiateUpload):
                self._initiate_upload(request)
        except SdoAbort as exc:
            self._abort(request.index, request.sub, exc.code)

    def _initiate_download(self, request: InitiateDownload) -> None:
        var = self.store.variable(request.index, request.sub)
        if request.expedited:
            payload = request.data
            if request.size is None and var.fixed_size:
                payload = payload[: len(self.store.get_raw(request.index, request.sub))]
            self.store.write(request.index, request.sub, payload)
            self._out.append(cia301.sdo_download_response(self.node_id, request.index, request.sub))
            return
        if not var.writable:
            raise SdoAbort(SdoAbortCode.READ_ONLY, request.index, request.sub)
        size = len(self.store.get_raw(request.index, request.sub))
        if request.size is not None and var.fixed_size and request.size != size:
            raise SdoAbort(SdoAbortCode.LENGTH_MISMATCH, request.index, request.sub)
        self._sdo_session = _SdoSession(_SdoKind.DOWNLOAD, request.index, request.sub, self._t, size=request.size)
        self._out.append(cia301.sdo_download_response(self.node_id, request.index, request.sub))

    def _download_segment(self, session: _SdoSession, request: DownloadSegment) -> None:
        session.data.extend(request.data)
        session.t_last = self._t
        if not request.last:
            if session.size is not None and len(session.data) > session.size:
                self._abort(session.index, session.sub, SdoAbortCode.LENGTH_TOO_HIGH)
                return
            self._out.append(cia301.sdo_download_segment_response(self.node_id, session.toggle))
            session.toggle ^= 1
            return
        self._sdo_session = None
        if session.size is not None and len(session.data) != session.size:
            self._abort(session.index, session.sub, SdoAbortCode.LENGTH_MISMATCH)
            return
        try:
            self.store.write(session.index, session.sub, bytes(session.data))
        except SdoAbort as exc:
            self._abort(session.index, session.sub, exc.code)
            return
        self._out.append(cia301.sdo_download_segment_response(self.node_id, session.toggle))

    def _initiate_upload(self, request: InitiateUpload) -> None:
        raw = self.store.read(request.index, request.sub)
        if 1 <= len(raw) <= 4:
            self._out.append(cia301.sdo_upload_expedited(self.node_id, request.index, request.sub, raw))
            return
        self._sdo_session = _SdoSession(
            _SdoKind.UPLOAD, request.index, request.sub, self._t, size=len(raw), data=bytearray(raw)
        )
        self._out.append(cia301.sdo_upload_segmented(self.node_id, request.index, request.sub, len(raw)))

    def _upload_segment(self, session: _SdoSession) -> None:
        chunk = bytes(session.data[session.offset : session.offset + 7])
        session.offset += len(chunk)
        last = session.offset >= len(session.data)
        self._out.append(cia301.sdo_upload_segment(self.node_id, session.toggle, chunk, last))
        session.toggle ^= 1
        session.t_last = self._t
        if last:
            self._sdo_session = None

    def _sdo_timeout(self, t: float) -> None:
        session = self._sdo_session
        if session is not None and t - session.t_last > self.config.sdo_timeout:
            self._abort(session.index, session.sub, SdoAbortCode.TIMEOUT)

    # --- object-dictionary hooks -------------------------------------------------------------

    def _validate(self, index: int, sub: int, value: Value) -> None:
        if not isinstance(value, int):
            return  # every object with a rule is an integer
        if 0x1400 <= index <= 0x1403 or 0x1800 <= index <= 0x1803:
            self._validate_pdo_comm(index, sub, int(value))
        elif 0x1600 <= index <= 0x1603 or 0x1A00 <= index <= 0x1A03:
            self._validate_pdo_map(index, sub, int(value))
        elif index == 0x1010 and value != cia301.SAVE_SIGNATURE:
            raise SdoAbort(SdoAbortCode.GENERAL, index, sub, f"0x{value:08X} is not the save signature 0x65766173")
        elif index == 0x6060 and value not in (0, MODE_CST):
            raise SdoAbort(SdoAbortCode.VALUE_RANGE, index, sub, f"mode {value} unsupported (0 or 10)")
        elif index == 0x605A and value not in (0, 1, 2, 5, 6):
            raise SdoAbort(SdoAbortCode.VALUE_RANGE, index, sub, f"quick stop option {value} unsupported")
        elif index == 0x1016 and sub >= 1 and (int(value) >> 16) & 0xFF > 127:
            raise SdoAbort(SdoAbortCode.VALUE_RANGE, index, sub, "consumer node id > 127")
        elif index == 0x1005 and int(value) & (0x4000_0000 | COB_ID_EXTENDED):
            raise SdoAbort(SdoAbortCode.VALUE_RANGE, index, sub, "the drive cannot produce SYNC or use 29-bit ids")
        elif index in (0x6075, 0x6076) and int(value) == 0:
            raise SdoAbort(SdoAbortCode.VALUE_TOO_LOW, index, sub, "rated value must be > 0")

    def _validate_pdo_comm(self, index: int, sub: int, value: int) -> None:
        if sub == 1:
            if value & COB_ID_EXTENDED:
                raise SdoAbort(SdoAbortCode.VALUE_RANGE, index, sub, "29-bit PDO COB-IDs unsupported")
            current = self.store.get(index, 1)
            valid_now, valid_new = not current & COB_ID_INVALID, not value & COB_ID_INVALID
            if valid_new and (value & 0x7FF) in (0, *range(0x700, 0x800)):
                raise SdoAbort(SdoAbortCode.VALUE_RANGE, index, sub, f"COB-ID 0x{value & 0x7FF:03X} is reserved")
            if valid_now and valid_new and (value & 0x7FF) != (current & 0x7FF):
                raise SdoAbort(SdoAbortCode.VALUE_RANGE, index, sub, "change the COB-ID of a valid PDO")
        elif sub == 2 and 240 < value < 254:
            raise SdoAbort(SdoAbortCode.VALUE_RANGE, index, sub, f"transmission type {value} unsupported")

    def _validate_pdo_map(self, index: int, sub: int, value: int) -> None:
        receive = index < 0x1A00
        comm = (0x1400 if receive else 0x1800) + (index & 0x3)
        if not self.store.get(comm, 1) & COB_ID_INVALID:
            raise SdoAbort(SdoAbortCode.DEVICE_STATE, index, sub, "disable the PDO (COB-ID bit 31) first")
        if sub == 0:
            if value > 8:
                raise SdoAbort(SdoAbortCode.PDO_LENGTH_EXCEEDED, index, sub, f"{value} entries > 8")
            entries = [MapEntry.decode(self.store.get(index, s)) for s in range(1, value + 1)]
            for s, entry in enumerate(entries, start=1):
                self._check_mappable(index, s, entry, receive)
            if sum(e.bits for e in entries) > 64:
                raise SdoAbort(SdoAbortCode.PDO_LENGTH_EXCEEDED, index, sub, "mapping exceeds 8 bytes")
            return
        if self.store.get(index, 0) != 0:
            raise SdoAbort(SdoAbortCode.DEVICE_STATE, index, sub, "set the number of mapped objects to 0 first")
        if value:
            self._check_mappable(index, sub, MapEntry.decode(value), receive)

    def _check_mappable(self, index: int, sub: int, entry: MapEntry, receive: bool) -> None:
        if (entry.index, entry.sub) not in self.store:
            raise SdoAbort(SdoAbortCode.NO_OBJECT, index, sub, f"0x{entry.index:04X}:{entry.sub:02X} does not exist")
        var = self.store.variable(entry.index, entry.sub)
        allowed = var.writable if receive else var.readable
        if not var.pdo_mappable or not allowed or not var.fixed_size or entry.bits != len(var):
            raise SdoAbort(SdoAbortCode.NOT_MAPPABLE, index, sub, f"0x{entry.index:04X}:{entry.sub:02X} not mappable")

    def _on_write(self, index: int, sub: int, value: Value) -> None:
        if index == 0x6040:
            self._apply_controlword(int(value))
        elif 0x1400 <= index <= 0x1BFF:
            self._load_pdos()
        elif index == 0x1016:
            self._load_consumers()
        elif index == 0x1017:
            self._hb_next = self._t
        elif index == 0x1005:
            self._rx_cobs = None
        elif index == 0x1010:
            self.parameter_saves += 1
            self.store.set(0x1010, sub, 1)  # reads back its capability: saves on command

    # --- PDOs --------------------------------------------------------------------------------

    def _load_pdos(self) -> None:
        self._rx_cobs = None
        self._rpdos = [self._read_pdo(0x1400, 0x1600, n) for n in range(4)]
        self._tpdos = [self._read_pdo(0x1800, 0x1A00, n) for n in range(4)]

    def _read_pdo(self, comm: int, mapping: int, n: int) -> _Pdo:
        cob = self.store.get(comm + n, 1)
        event_timer = self.store.get(comm + n, 5) if (comm + n, 5) in self.store else 0
        entries = []
        for sub in range(1, self.store.get(mapping + n, 0) + 1):
            entry = MapEntry.decode(self.store.get(mapping + n, sub))
            entries.append((entry.index, entry.sub, entry.bits // 8))
        return _Pdo(
            number=n + 1,
            cob_id=cob & 0x7FF,
            valid=not cob & COB_ID_INVALID and bool(entries),
            trans_type=self.store.get(comm + n, 2),
            event_timer_ms=event_timer,
            entries=entries,
            next_event=self._t,
        )

    def _pack(self, pdo: _Pdo) -> bytes:
        return b"".join(self.store.get_raw(index, sub) for index, sub, _ in pdo.entries)

    def _send_tpdo(self, pdo: _Pdo, data: bytes) -> None:
        pdo.last_data = data
        self._out.append(can.Message(arbitration_id=pdo.cob_id, data=data, is_extended_id=False))

    def _rpdo_received(self, pdo: _Pdo, data: bytes) -> None:
        if len(data) < pdo.size:
            if not self._pdo_length_reported:
                self._pdo_length_reported = True
                self._emcy(EMCY_PDO_LENGTH)
            return
        if len(data) > pdo.size and not self._pdo_length_reported:
            self._pdo_length_reported = True
            self._emcy(EMCY_PDO_LENGTH_EXCEEDED)
        elif len(data) == pdo.size:
            self._pdo_length_reported = False
        payload = data[: pdo.size]
        if pdo.trans_type <= 240:
            self._latched[pdo.number] = payload
        else:
            self._apply_rpdo(pdo, payload)

    def _apply_rpdo(self, pdo: _Pdo, payload: bytes) -> None:
        offset = 0
        for index, sub, size in pdo.entries:
            try:
                self.store.write(index, sub, payload[offset : offset + size])
            except SdoAbort:
                self.rpdo_errors += 1
            offset += size

    def _sync_cob(self) -> int:
        return int(self.store.get(0x1005)) & 0x7FF

    def _drain(self) -> list[can.Message]:
        out, self._out = self._out, []
        return out


def make_drives(configs: Iterable[DriveConfig]) -> list[Drive]:
    """One :class:`Drive` per config (not yet powered)."""
    return [Drive(c) for c in configs]


def _clamp(value: int, low: int, high: int) -> int:
    return max(low, min(high, value))


def _wrap_int32(value: int) -> int:
    return (value + _INT32) % (2 * _INT32) - _INT32
