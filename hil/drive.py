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
(counts/s) from :meth:`Drive.set_feedback`, following error actual 0x60F4 (velocity × a small lag,
counts) and the drive temperature 0x22A2 (ELMO manufacturer object, 0.1 °C, an i²t thermal model);
DC link voltage 0x6079 (mV) is the plant's supply. At SYNC the TPDOs sample first, then the latched
RPDOs are applied (as a drive samples its inputs at the SYNC instant).

This module holds :class:`Drive` (the frame / SYNC / time entry points, NMT and the public API)
and re-exports the names of the parts, each in its own module: the factory setup and EMCY codes
(``hil.drive_config``), the object-dictionary rules and SDO server (``hil.drive_od``), PDOs,
heartbeats and EMCY (``hil.drive_comm``) and the CiA 402 power stage with the torque model
(``hil.drive_cia402``).
"""

from __future__ import annotations

from collections.abc import Iterable

import can

from hil.drive_cia402 import PowerStage, Transition, _clamp
from hil.drive_comm import Communication, ConsumerExpiry, _Consumer, _Pdo
from hil.drive_config import (
    EMCY_BUS_OFF_RECOVERED,
    EMCY_FEEDBACK,
    EMCY_HEARTBEAT,
    EMCY_NO_ERROR,
    EMCY_OVER_CURRENT,
    EMCY_PDO_LENGTH,
    EMCY_PDO_LENGTH_EXCEEDED,
    EMCY_STO,
    EMCY_UNDER_VOLTAGE,
    DriveConfig,
    drive_configs,
    error_register_for,
    foot_drive_config,
    wheel_drive_config,
)
from hil.drive_od import ObjectDictionaryServer, _SdoSession
from hil.od import ObjectStore
from lowlevel.drivers import cia301
from lowlevel.drivers.cia301 import SDO_RX_BASE, NmtCommand, NmtState
from lowlevel.drivers.cia402 import State402

__all__ = [
    "EMCY_BUS_OFF_RECOVERED",
    "EMCY_FEEDBACK",
    "EMCY_HEARTBEAT",
    "EMCY_NO_ERROR",
    "EMCY_OVER_CURRENT",
    "EMCY_PDO_LENGTH",
    "EMCY_PDO_LENGTH_EXCEEDED",
    "EMCY_STO",
    "EMCY_UNDER_VOLTAGE",
    "ConsumerExpiry",
    "Drive",
    "DriveConfig",
    "Transition",
    "drive_configs",
    "error_register_for",
    "foot_drive_config",
    "make_drives",
    "wheel_drive_config",
]

_INT32 = 2**31


class Drive(PowerStage, Communication, ObjectDictionaryServer):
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
        self._temperature_c = config.ambient_c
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
                (0x60F4, 0): self._following_error,
                (0x22A2, 0): self._temperature_decidegrees,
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
        self._update_temperature(dt)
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

    def temperature_c(self) -> float:
        """Drive temperature (°C) of the thermal model (0x22A2 carries it in 0.1 °C)."""
        return self._temperature_c

    def _following_error(self) -> int:
        """0x60F4 (counts): the velocity (counts/s) × the modelled position-loop lag ``following_lag`` s."""
        counts = self._velocity * self.config.counts_per_unit * self.config.following_lag
        return _clamp(round(counts), -_INT32, _INT32 - 1)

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

    def _drain(self) -> list[can.Message]:
        out, self._out = self._out, []
        return out


def make_drives(configs: Iterable[DriveConfig]) -> list[Drive]:
    """One :class:`Drive` per config (not yet powered)."""
    return [Drive(c) for c in configs]


def _wrap_int32(value: int) -> int:
    return (value + _INT32) % (2 * _INT32) - _INT32
