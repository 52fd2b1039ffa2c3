"""The ``canopen`` backend: four CiA 402 drives on a CAN bus, a VN-100 on a serial port, mocap.

This module runs the cycle; its parts live beside it: the PDO frames, scaling and bus load in
:mod:`lowlevel.drivers.pdo`, the per-drive SDO commissioning in
:mod:`lowlevel.backends.canopen_commission`, the VN-100 link and the mocap watchdog in
:mod:`lowlevel.backends.canopen_sensors`, the mocap sources in :mod:`lowlevel.mocap_source`.

**Start-up** (:meth:`CanopenBackend.start`, with the ``canopen`` package over the configured
python-can bus): NMT reset communication and the four boot-ups; each drive commissioned
(:func:`~lowlevel.backends.canopen_commission.commission_drive`: identity and rating checked,
CST mode, the limits profile's max torque, heartbeat consumer and producer, the PDO mapping);
then the master heartbeat starts (0x700 + id, sent by the cycle's own thread when due:
:meth:`~CanopenBackend._beat_if_due`), NMT start, and every drive must report OPERATIONAL in its
heartbeat; last the VN-100's first packet. Any refusal raises :class:`~lowlevel.errors.LowlevelError`
naming the node and the object, after closing the backend.

The default loop is 500 Hz: the cyclic traffic is 39–48 % of 1 Mbit/s there, 79–95 % at 1 kHz
(:func:`lowlevel.drivers.pdo.bus_load`).

**Cycle** (raw python-can frames, struct pack/unpack, :mod:`lowlevel.drivers.cia301` /
:mod:`~lowlevel.drivers.cia402`): :meth:`~CanopenBackend.wait_next` sleeps to the next period,
handles what arrived (EMCY → fault ``emcy_0x8311`` "node 2 over-current", heartbeats, error
frames → ``bus_off`` / ``can_error``), sends SYNC, collects the TPDO1s until
``tpdo_timeout_ms`` (a drive missing ``missed_cycles_fault`` cycles in a row → ``tpdo_timeout``),
polls the VN-100 (none for ``imu.timeout`` → ``imu_lost``) and the mocap source (none for
``mocap.fault_timeout`` since the last sample, or since the drives were enabled → ``mocap_lost``;
before arming a mocap not yet up is a warning);
:meth:`~CanopenBackend.write` sends the RPDOs (applied by the drives at the next SYNC). While
enabled, a drive not reporting OPERATION ENABLED → ``drive_state``; a drive heartbeat missing
for ``drive_heartbeat_timeout_ms`` → ``heartbeat_lost``; a heartbeat not OPERATIONAL →
``nmt_state``. Each fault is reported once per occurrence through :meth:`poll_faults`;
:meth:`~CanopenBackend.reset_faults` (the operator's ``reset``) clears those latches, so a
condition still present (a bus still off, an IMU still silent) is reported again.

**Enable / disable**: :meth:`set_enabled` (True) runs the CiA 402 bring-up on the PDO channel
(fault reset 0x00 → 0x80 if needed, then 0x06 → 0x07 → 0x0F, one SYNC per step, each drive
advanced from the state its statusword reports) until every drive is OPERATION ENABLED or
``enable_timeout`` s (of SYNC time in lockstep; then fault ``enable_failed``); False sends controlword 0x00 (disable
voltage); :meth:`quick_stop` 0x02. Torque is zero in every RPDO unless enabled.

**Robot time** is the backend's monotonic clock from :meth:`start` (the SYNC instant of each
cycle); with ``lockstep=True`` (tests against ``archer hil --lockstep``) it is cycles × period
and nothing sleeps: the plant advances one period per SYNC. Lockstep also puts the heartbeats on
SYNC time: the master heartbeat goes out every ``master_heartbeat_ms`` worth of SYNCs (instead
of the wall clock), the drives' heartbeats are timed by SYNCs sent, and
while commissioning waits for heartbeats it sends SYNCs — the lockstep plant's drives tick only
on SYNC, so no detector on either side depends on how the processes are scheduled. Mocap samples come from an
injected :class:`~lowlevel.mocap_source.MocapSource` (a :class:`~lowlevel.mocap_source.MocapBuffer`;
``archer lowlevel`` builds a :class:`~lowlevel.mocap_source.ZenohMocapSource` of the ``mocap`` topic
and passes it in, :meth:`CanopenBackend.from_args`); the backend opens no session. A sample
published with ``latency`` L was taken L s before it arrived. Without a source the config must say
``mocap.source = "none"``.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Callable
from typing import Any

import can
import canopen
import numpy as np

from core import messages
from core.params import Robot
from lowlevel.backends.base import Backend, BackendContext, SensorReading
from lowlevel.backends.canopen_commission import await_boot_ups, commission_drive, start_and_await_operational
from lowlevel.backends.canopen_drives import CycleStats, DriveSet
from lowlevel.backends.canopen_sensors import MocapWatch, Vn100Link
from lowlevel.calibration import load_calibration
from lowlevel.can_tap import CanTap
from lowlevel.canopen_config import CanopenConfig, load_canopen_config
from lowlevel.drive_limits import ALLOW_SIM_LIMITS_FLAG, check_limits_profile
from lowlevel.drivers import cia301
from lowlevel.drivers.cia301 import NmtCommand, NmtState
from lowlevel.drivers.cia402 import (
    CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION,
    CW_QUICK_STOP,
    State402,
)
from lowlevel.drivers.pdo import (
    bring_up_controlword,
    foot_motor_torque,
    rpdo_frame,
    torque_permille,
)
from lowlevel.drivers.socketcand import SocketcandBus, open_can_bus, send_frames
from lowlevel.errors import LowlevelError
from lowlevel.mocap_source import FloatArray, MocapSource

_LOG = logging.getLogger("archer.lowlevel.canopen")

#: s a lockstep master waits for the TPDOs of a SYNC (the plant runs its physics first): a bound
#: for a stalled plant process, not a timing requirement.
LOCKSTEP_TPDO_WAIT = 5.0
#: SocketCAN error class bit of a bus-off.
CAN_ERR_BUSOFF = 0x040


# --------------------------------------------------------------------------- backend


class CanopenBackend(Backend):
    """Sensors and commands over CANopen; see the module docstring."""

    name = "canopen"
    default_limits = "hardware"
    rate_source = "canopen.rate_hz, configs/canopen.toml"

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument(
            ALLOW_SIM_LIMITS_FLAG,
            action="store_true",
            help="run the drives with the sim limits (15 N·m; a HIL rehearsal only, never the robot)",
        )

    @classmethod
    def from_args(cls, args: argparse.Namespace, robot: Robot, context: BackendContext) -> CanopenBackend:
        """configs/canopen.toml (or ``$ARCHER_CANOPEN_CONFIG``) with the ``--set canopen.*`` overrides,
        ``--lockstep``, ``--allow-sim-limits``; the mocap source from ``context`` when the config's
        ``mocap.source`` is "zenoh"; the foot zero of the robot's calibration file (:mod:`lowlevel.calibration`,
        by ``context.robot_id``). The limits are checked first, before anything is opened."""
        allow_sim_limits = bool(args.allow_sim_limits)
        if not allow_sim_limits:
            check_limits_profile(robot, allow_sim_limits=False)  # before the mocap's session (the backend warns)
        overrides = tuple(o for o in args.overrides if o.startswith("canopen."))
        cfg = load_canopen_config(overrides=overrides)
        mocap: MocapSource | None = None
        if cfg.mocap.source == "zenoh":
            if context.mocap_source is None:
                raise LowlevelError(
                    'canopen: mocap.source is "zenoh" but the command gave no mocap source; '
                    'set canopen.mocap.source="none" to run without mocap'
                )
            mocap = context.mocap_source()
        try:
            foot_zero_m = load_calibration(robot_id=context.robot_id).foot_zero_m
            return cls(
                robot,
                config=cfg,
                mocap=mocap,
                lockstep=bool(args.lockstep),
                allow_sim_limits=allow_sim_limits,
                foot_zero_m=foot_zero_m,
            )
        except LowlevelError:
            if mocap is not None:
                mocap.close()
            raise

    def __init__(
        self,
        robot: Robot,
        *,
        config: CanopenConfig,
        mocap: MocapSource | None = None,
        lockstep: bool = False,
        clock: Callable[[], float] = time.monotonic,
        allow_sim_limits: bool = False,
        foot_zero_m: float = 0.0,
    ) -> None:
        check_limits_profile(robot, allow_sim_limits=allow_sim_limits)
        if mocap is None and config.mocap.source != "none":
            raise LowlevelError(
                f'canopen: mocap.source is "{config.mocap.source}" but no mocap source was given: pass mocap= '
                '(a lowlevel.mocap_source.MocapSource, e.g. a MocapBuffer) or set canopen.mocap.source="none"'
            )
        self.robot = robot
        self.allow_sim_limits = allow_sim_limits
        self.config = config
        self.period_s = config.period_s
        #: m: the foot encoder's reading at its hard stop (:mod:`lowlevel.calibration`), subtracted from it.
        self.foot_zero_m = float(foot_zero_m)
        self.lockstep = lockstep
        self.mocap = mocap
        self._clock = clock
        self.stats = CycleStats()
        self._drives = DriveSet(
            config,
            stats=self.stats,
            fault=self._fault,
            robot_time=self._robot_time,
            bus_time=self._bus_time,
            cycle_time=lambda: self._t,
        )
        self.drives = self._drives.drives
        self._by_node = self._drives.by_node
        self._bus: can.BusABC | None = None
        self._network: canopen.Network | None = None
        self._heartbeat: Any = None
        self._imu = Vn100Link(config.imu, self._fault)
        self._mocap = MocapWatch(mocap, config.mocap.fault_timeout, self._fault)
        self._faults: list[tuple[str, str]] = []
        self._enabled = False
        self._t0 = 0.0
        self._cycle = 0
        self._t = 0.0
        self._bus_error = False
        self._closed = False
        self._syncs = 0
        self._next_heartbeat = 0.0
        self._deferred: list[can.Message] = []
        #: Every frame sent and received, for the ``lowlevel/can`` topic (None when ``record_can`` is off).
        self.can_tap: CanTap | None = CanTap(clock=clock, channel=config.bus.channel) if config.record_can else None

    # ------------------------------------------------------------------ start-up

    def start(self) -> None:
        """Connect, commission the drives, start heartbeats and NMT, open the IMU; robot time 0 is now.

        A refusal (:class:`LowlevelError`) closes the backend first: the bus, the IMU and the
        mocap subscriber's session."""
        if self._bus is not None:
            return
        if self._closed:
            raise LowlevelError("canopen: the backend was closed; open a new one")
        logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
        logging.getLogger("canopen").setLevel(logging.WARNING)
        try:
            self._start()
        except LowlevelError:
            self.close()
            raise

    def _start(self) -> None:
        cfg = self.config
        try:
            self._bus = open_can_bus(cfg.bus.bus_kwargs())
        except (can.CanError, OSError, TimeoutError) as exc:
            raise LowlevelError(f"canopen: cannot open the CAN bus {cfg.bus.bus_kwargs()}: {exc}") from exc
        network = canopen.Network(self._bus)
        network.NOTIFIER_CYCLE = 0.05
        if self.can_tap is not None:
            self.can_tap.attach(network)
        network.connect()
        self._network = network
        await_boot_ups(network, set(self._by_node), cfg.boot_timeout)
        for drive in self.drives:
            commission_drive(network, drive.entry, robot=self.robot, config=cfg, allow_sim_limits=self.allow_sim_limits)
        self._next_heartbeat = self._bus_time()  # the master heartbeat: sent by _beat_if_due from here on
        self._beat_if_due()
        start_and_await_operational(network, set(self._by_node), cfg.boot_timeout, self._nmt_wait_step)
        assert network.notifier is not None
        network.notifier.stop(1.0)
        network.notifier = None
        self._drain()
        self._mocap.wait_first(self.config.mocap.wait, keep_alive=self._beat_if_due, wait_step=self._imu_wait_step)
        self._imu.open(keep_alive=self._beat_if_due, wait_step=self._imu_wait_step)
        self._t0 = self._clock()
        if self.can_tap is not None:
            self.can_tap.origin = self._t0
        self._cycle = 0
        now = self._bus_time()
        for drive in self.drives:
            drive.hb_t = now
            drive.t_position = 0.0

    def _nmt_wait_step(self) -> None:
        """While the OPERATIONAL heartbeats are awaited: a SYNC in lockstep (the plant's drives tick
        on SYNC), else the master heartbeat when due."""
        if self.lockstep:
            self._send_sync()
        else:
            self._beat_if_due()

    def _imu_wait_step(self) -> None:
        """While the first VN-100 packet is awaited: a SYNC in lockstep (the plant's IMU runs on
        SYNC time), else the master heartbeat when due."""
        if self.lockstep:
            self._sync_once(record=False)
        else:
            self._beat_if_due()

    # ------------------------------------------------------------------ the cycle

    def wait_next(self) -> float:
        """Sleep to the next period, SYNC, collect the TPDOs and sensors; robot time s of the SYNC."""
        if self._bus is None:
            self.start()
        if not self.lockstep:
            target = self._t0 + (self._cycle + 1) * self.period_s
            delay = target - self._clock()
            if delay > 0.0:
                time.sleep(delay)
            due = int((self._clock() - self._t0) / self.period_s)
            if due > self._cycle + 1:
                self.stats.skipped += due - self._cycle - 1
            self._cycle = max(due, self._cycle + 1)
        self._sync_once(record=True)
        self.stats.imu_samples += self._imu.poll(self._t)
        self._mocap.poll(self._t, t0=self._t0, lockstep=self.lockstep, enabled=self._enabled)
        self._check_health()
        return self._t

    def _robot_time(self) -> float:
        return self._cycle * self.period_s if self.lockstep else self._clock() - self._t0

    def _bus_time(self) -> float:
        """Heartbeat time base (s): SYNCs sent × period in lockstep, else the monotonic clock."""
        return self._syncs * self.period_s if self.lockstep else self._clock()

    def _beat_if_due(self) -> None:
        """Send the master heartbeat if it is due (:meth:`_due_heartbeat`); commissioning's waits call it."""
        assert self._bus is not None
        beat = self._due_heartbeat()
        if beat is not None:
            self._bus.send(beat)
            if self.can_tap is not None:
                self.can_tap.tx(beat)

    def _due_heartbeat(self) -> can.Message | None:
        """The master heartbeat 0x700 + id when due (every ``master_heartbeat_ms`` of bus time), else None.

        Sent from the thread that runs the cycle — with every SYNC that finds it due and in
        commissioning's waits — not from a ``send_periodic`` thread: on 2 loaded cores that thread
        waited up to 78 ms for the GIL while the loop kept its period (docs/decisions.md, HIL), and
        a heartbeat that outlives a hung loop would keep the drives enabled on a stale torque. A
        loop stalled for the consumer time (100 ms) now stops the motors, as a dead one does.
        """
        now = self._bus_time()
        if now < self._next_heartbeat - 1e-9:
            return None
        period = self.config.master_heartbeat_ms / 1000.0
        self._next_heartbeat += period
        if now - self._next_heartbeat > period:  # far behind (a stall): restart the schedule
            self._next_heartbeat = now + period
        return cia301.heartbeat_frame(self.config.master_node_id, NmtState.OPERATIONAL)

    def _send_sync(self) -> None:
        """SYNC, preceded by the master heartbeat when it is due (on SYNC time in lockstep), in one write."""
        assert self._bus is not None
        beat = self._due_heartbeat()
        frames, self._deferred = self._deferred, []  # the last cycle's RPDOs, on a batching bus
        if beat is not None:
            frames.append(beat)
        frames.append(cia301.sync_frame())
        if self._send(frames):
            self._syncs += 1

    def _sync_once(self, *, record: bool) -> None:
        assert self._bus is not None
        bus = self._bus
        self._drain()
        self._drives.begin_cycle()
        t_sync = self._clock()
        if self.lockstep:
            self._cycle += 1
        if record:
            self._t = self._robot_time()
        self._send_sync()
        wait = self.config.tpdo_timeout_ms * 1e-3
        deadline = t_sync + (max(wait, LOCKSTEP_TPDO_WAIT) if self.lockstep else wait)
        pending = {d.node for d in self.drives}
        last = t_sync
        while pending:
            remaining = deadline - self._clock()
            msg = bus.recv(timeout=max(0.0, remaining)) if remaining > 0.0 else bus.recv(timeout=0.0)
            if msg is None:
                if remaining <= 0.0:
                    break
                continue
            node = self._handle(msg)
            if node is not None:
                pending.discard(node)
                last = self._clock()
        if not record:
            return
        self.stats.cycles += 1
        if pending:
            self.stats.missed_tpdos += len(pending)
        else:
            self.stats.complete += 1
            self.stats.sync_to_tpdo.append(last - t_sync)
        self._drives.count_tpdos()

    def _drain(self) -> None:
        assert self._bus is not None
        while True:
            msg = self._bus.recv(timeout=0.0)
            if msg is None:
                return
            if self._handle(msg) is not None:
                self.stats.late_frames += 1

    def _handle(self, msg: can.Message) -> int | None:
        """Process one received frame; the node id if it is a TPDO1."""
        if self.can_tap is not None:
            self.can_tap.rx(msg)
        if msg.is_error_frame:
            self._on_error_frame(msg)
            return None
        return self._drives.handle(msg)

    def _on_error_frame(self, msg: can.Message) -> None:
        """An error frame: fault ``bus_off`` / ``can_error``, once until :meth:`reset_faults`."""
        if self._bus_error:
            return
        self._bus_error = True
        if msg.arbitration_id & CAN_ERR_BUSOFF:
            self._fault("bus_off", "CAN controller bus-off (error frame)")
        else:
            self._fault("can_error", f"CAN error frame class 0x{msg.arbitration_id:X}")

    def reset_faults(self) -> None:
        """The operator reset the faults (``cmd/reset``): clear every once-per-occurrence latch.

        The CAN error flag (a later error frame or failed send is reported again), the IMU and
        mocap loss flags and each drive's heartbeat and TPDO flags: a condition that is still
        present after the reset is reported again at the next check, so a reset never hides it.
        """
        self._bus_error = False
        self._imu.lost = False
        self._mocap.lost = False
        self._drives.reset_latches()

    def _check_health(self) -> None:
        now = self._bus_time()
        if self._drives.heartbeat_overdue(now):
            # Read what has arrived before calling a heartbeat lost: a loop preempted after this
            # cycle's drain has the drives' heartbeats waiting in the socket, not missing.
            self._drain()
            now = self._bus_time()
        self._enabled = self._drives.check(now, self._enabled)

    def _fault(self, code: str, message: str) -> None:
        _LOG.warning("fault %s: %s", code, message)
        self._faults.append((code, message))

    def read(self) -> SensorReading:
        """The sensors of the current cycle."""
        mocap = self._mocap.reading
        return SensorReading(
            t_s=self._t,
            quat_wxyz=self._imu.quat_wxyz.copy(),
            angular_velocity_body=self._imu.gyro_body.copy(),
            wheel_angles_rad=self._drives.wheel_angles(self._t),
            wheel_speeds_rad_s=self._drives.wheel_speeds(),
            foot_deflection_m=self._drives.foot_deflection() - self.foot_zero_m,
            mocap=None if mocap is None else SensorReading.mocap_fix(self._t, mocap[0], mocap[1]),
        )

    def write(self, wheel_torques_nm: FloatArray, foot_force_n: float) -> None:
        """RPDOs for the next SYNC: torques (N·m) and cable force (N), zero unless enabled.

        Sent at once on a CAN bus; on socketcand (:class:`SocketcandBus`) they go in the next SYNC's
        TCP write, ahead of it — the drives latch them until that SYNC either way — so a cycle
        costs one write and wakes the simulated bus once."""
        if self._bus is None:
            return
        tau = np.asarray(wheel_torques_nm, dtype=np.float64).reshape(-1)
        foot = self.robot.foot
        frames = []
        for drive in self.drives:
            rated = drive.entry.rated_torque_mnm
            if not self._enabled:
                torque = 0
            elif drive.entry.kind == "wheel":
                torque = torque_permille(float(tau[drive.entry.wheel]), rated)
            else:
                motor = foot_motor_torque(float(foot_force_n), foot.pulley_radius, foot.gear_ratio)
                torque = torque_permille(motor, rated)
            frames.append(rpdo_frame(drive.node, drive.controlword, torque))
        if isinstance(self._bus, SocketcandBus):
            # One TCP write per cycle: the RPDOs go with the next SYNC (applied at that SYNC either
            # way, RPDO1 being synchronous); a controlword sent meanwhile supersedes them.
            self._deferred = frames
            return
        self._send(frames)

    def _send_controlwords(self) -> None:
        assert self._bus is not None
        self._deferred = []  # superseded: a quick stop or disable must not be followed by old RPDOs
        frames = [rpdo_frame(drive.node, drive.controlword, 0) for drive in self.drives]
        self._send(frames)

    def _send(self, frames: list[can.Message]) -> bool:
        """Send ``frames`` (:func:`send_frames`) and record them in the CAN tap; a failed send is
        the ``can_error`` fault (:meth:`_send_failed`). True when sent."""
        assert self._bus is not None
        try:
            send_frames(self._bus, frames)
        except (can.CanError, OSError) as exc:
            self._send_failed(exc)
            return False
        tap = self.can_tap
        if tap is not None:
            for frame in frames:
                tap.tx(frame)
        return True

    def _send_failed(self, exc: BaseException) -> None:
        """A frame could not be sent (the bus or its server is gone): fault ``can_error``, once."""
        if not self._bus_error:
            self._bus_error = True
            self._fault("can_error", f"CAN send failed: {exc}")

    def set_enabled(self, enabled: bool) -> None:
        """Bring every drive to OPERATION ENABLED (True) or disable voltage (False); never raises."""
        if self._bus is None:
            return
        if not enabled:
            self._enabled = False
            for drive in self.drives:
                drive.controlword = CW_DISABLE_VOLTAGE
            self._send_controlwords()
            return
        deadline = self._bus_time() + self.config.enable_timeout
        while True:
            self._sync_once(record=False)
            if all(d.state is State402.OPERATION_ENABLED for d in self.drives) and all(
                d.controlword == CW_ENABLE_OPERATION for d in self.drives
            ):
                self._enabled = True
                self._mocap.armed_t = self._t
                return
            if self._bus_time() > deadline:
                stuck = ", ".join(
                    f"node {d.node} {d.state.name}" for d in self.drives if d.state is not State402.OPERATION_ENABLED
                )
                for drive in self.drives:
                    drive.controlword = CW_DISABLE_VOLTAGE
                self._send_controlwords()
                self._fault(
                    "enable_failed", f"CiA 402 bring-up timed out after {self.config.enable_timeout:g} s: {stuck}"
                )
                return
            for drive in self.drives:
                drive.controlword = bring_up_controlword(drive.state, drive.controlword)
            self._send_controlwords()

    def quick_stop(self) -> None:
        """Controlword 0x02 (quick stop) to every drive, zero torque."""
        if self._bus is None:
            return
        self._enabled = False
        for drive in self.drives:
            drive.controlword = CW_QUICK_STOP
        self._send_controlwords()

    def poll_faults(self) -> list[tuple[str, str]]:
        faults, self._faults = self._faults, []
        return faults

    @property
    def mocap_samples(self) -> int:
        """Mocap samples the backend's source accepted (``LowlevelStatus.mocap_samples``; 0 without one)."""
        return self._mocap.samples

    def drive_statuses(self) -> tuple[messages.DriveStatus, ...]:
        """Each drive's CiA 402 state, statusword and last EMCY, for ``LowlevelStatus.drives``."""
        return self._drives.statuses()

    def drive_states(self) -> dict[int, State402]:
        """The CiA 402 state each drive last reported, by node."""
        return {d.node: d.state for d in self.drives}

    def close(self) -> None:
        """Disable the drives, NMT pre-operational, stop the heartbeat, close the bus and the IMU."""
        if self._closed:
            return
        self._closed = True
        bus = self._bus
        if bus is not None:
            try:
                if self._network is None or self._network.notifier is None:
                    for drive in self.drives:
                        drive.controlword = CW_DISABLE_VOLTAGE
                    self._send_controlwords()
                    bus.send(cia301.sync_frame())
                bus.send(cia301.nmt_frame(NmtCommand.ENTER_PRE_OPERATIONAL, 0))
            except (can.CanError, OSError) as exc:
                _LOG.warning("canopen: could not disable the drives on close: %s", exc)
            if self._heartbeat is not None:
                self._heartbeat.stop()
            if self._network is not None and self._network.notifier is not None:
                self._network.notifier.stop(1.0)
            bus.shutdown()
            self._bus = None
        self._imu.close()
        self._mocap.close()
