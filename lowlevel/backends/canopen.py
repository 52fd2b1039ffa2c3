"""The ``canopen`` backend: four CiA 402 drives on a CAN bus, a VN-100 on a serial port, mocap.

**Commissioning** (:meth:`CanopenBackend.start`, with the ``canopen`` package over the
configured python-can bus): NMT reset communication and the four boot-ups; per drive, the
vendor id (0x1018:1), the rated current 0x6075 and rated torque 0x6076 read and checked
against ``configs/canopen.toml`` (never written), mode 0x6060 = 10 written and 0x6061 read
back, max torque 0x6072 from the robot's limits profile written and read back (refused above
rated × ``peak_torque_ratio``, and the ``sim`` profile without an opt-in: :mod:`lowlevel.drive_limits`), abort
connection option 0x6007, heartbeat consumer 0x1016:1 = master id << 16 | ms, producer 0x1017,
and the PDO mapping; then the master heartbeat starts (0x700 + id, sent by the cycle's own
thread when due: :meth:`~CanopenBackend._beat_if_due`), NMT start, and every drive must report
OPERATIONAL in its heartbeat. Any mismatch or SDO error raises
:class:`~lowlevel.errors.LowlevelError` naming the node and the object.

**PDO mapping** (compact; PDO2 is ELMO's binary-interpreter channel and is left alone):

- RPDO1 0x200+n, synchronous (applied at the next SYNC): controlword 0x6040 (u16) + target
  torque 0x6071 (i16, ‰ of rated torque) — 4 bytes;
- TPDO1 0x180+n, every SYNC: statusword 0x6041 (u16) + velocity actual 0x606C (i32, counts/s)
  for a wheel, position actual 0x6064 (i32, counts of foot travel) for the foot — 6 bytes;
- TPDO3 0x380+n (wheels only), every ``wheel_position_every`` SYNCs: position actual (i32) —
  4 bytes; between two, the wheel angle is extrapolated with the velocity.

Bus load at 1 Mbit/s (bits per frame from 47 + 8·bytes to that plus the worst-case stuff
bits; heartbeats ≈ 0.6 %): per cycle SYNC 47–55, 4 RPDOs 4 × 79–95, 4 TPDO1 4 × 95–115,
TPDO3 3/10 × 79–95 ≈ 24–29 → 767–924 bits: **38–46 % at 500 Hz, 77–92 % at 1 kHz**
(:func:`cycle_bits`). The default loop is 500 Hz.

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
injected :class:`MocapSource` (:class:`MocapBuffer`; :func:`open_canopen_backend` subscribes
the ``mocap`` topic when configured): a sample published with ``latency`` L was taken L s
before it arrived.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import can
import canopen
import numpy as np
import numpy.typing as npt
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from core import messages
from core.params import Robot
from lowlevel.can_tap import CanTap
from lowlevel.canopen_config import CanopenConfig, DriveEntry, load_canopen_config
from lowlevel.drive_limits import check_limits_profile, check_torque_rating, max_torque_permille
from lowlevel.drivers import cia301
from lowlevel.drivers.cia301 import NmtCommand, NmtState
from lowlevel.drivers.cia402 import (
    CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_QUICK_STOP,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    MODE_CST,
    State402,
    decode_statusword,
)
from lowlevel.drivers.errors import FrameError
from lowlevel.drivers.socketcand import SocketcandBus
from lowlevel.drivers.vn100 import Vn100ConnectionError, Vn100Reader, is_socket_url
from lowlevel.errors import LowlevelError

FloatArray = npt.NDArray[np.float64]
_LOG = logging.getLogger("archer.lowlevel.canopen")

_RPDO = struct.Struct("<Hh")
_TPDO1 = struct.Struct("<Hi")
_TPDO3 = struct.Struct("<i")
_INT16 = 32767
EMCY_NAMES = {
    0x8311: "over-current",
    0x3120: "under-voltage",
    0x7300: "feedback error",
    0x8130: "heartbeat event",
    0x8140: "bus-off recovered",
    0x8210: "PDO length",
    0x8220: "PDO length exceeded",
    0xFF20: "STO",
}
#: s a lockstep master waits for the TPDOs of a SYNC (the plant runs its physics first): a bound
#: for a stalled plant process, not a timing requirement.
LOCKSTEP_TPDO_WAIT = 5.0
#: SocketCAN error class bit of a bus-off.
CAN_ERR_BUSOFF = 0x040
#: s between connection attempts to a ``socket://`` VN-100 server that refused (within ``imu.wait``).
IMU_CONNECT_RETRY_S = 0.05


# --------------------------------------------------------------------------- pure helpers


def frame_bits_range(data_bytes: int) -> tuple[int, int]:
    """Bits of an 11-bit data frame with ``data_bytes`` bytes: without and with worst-case stuffing."""
    stuffed = 34 + 8 * data_bytes
    return 13 + stuffed, 13 + stuffed + (stuffed - 1) // 4


def cycle_bits(n_drives: int = 4, wheel_position_every: int = 10, n_wheels: int = 3) -> tuple[float, float]:
    """(min, max) bits per cycle of the mapping above: SYNC + RPDO1s + TPDO1s + the TPDO3 share."""
    lo = hi = 0.0
    for size, count in ((0, 1), (4, n_drives), (6, n_drives), (4, n_wheels / wheel_position_every)):
        a, b = frame_bits_range(size)
        lo, hi = lo + a * count, hi + b * count
    return lo, hi


def bus_load(rate_hz: float, bitrate: int = 1_000_000, **kwargs: int) -> tuple[float, float]:
    """(min, max) fraction of the bitrate the cyclic traffic uses at ``rate_hz``."""
    lo, hi = cycle_bits(**kwargs)
    return lo * rate_hz / bitrate, hi * rate_hz / bitrate


def torque_permille(torque_nm: float, rated_mnm: int) -> int:
    """Target torque 0x6071 (‰ of the rated torque, i16) for ``torque_nm`` N·m."""
    value = round(torque_nm * 1e6 / rated_mnm) if math.isfinite(torque_nm) else 0
    return max(-_INT16, min(_INT16, value))


def foot_motor_torque(cable_force_n: float, pulley_radius: float, gear_ratio: float) -> float:
    """Foot motor-shaft torque (N·m) for a cable pull (N): ``f · r / gear``; the cable cannot push."""
    return max(0.0, cable_force_n) * pulley_radius / gear_ratio


def open_can_bus(kwargs: dict[str, Any]) -> can.BusABC:
    """The CAN bus of ``kwargs`` (``CanopenConfig.bus.bus_kwargs()``): python-can's ``can.Bus``, except
    ``interface = "socketcand"``, which gets :class:`~lowlevel.drivers.socketcand.SocketcandBus`
    (several frames per TCP write, no per-frame debug formatting; python-can's own client
    cost the cyclic path ~5 ``sendall`` + 5 ``setsockopt`` calls per cycle)."""
    if kwargs.get("interface") == "socketcand":
        return SocketcandBus(
            kwargs["channel"], kwargs["host"], int(kwargs["port"]), tcp_tune=bool(kwargs.get("tcp_tune", True))
        )
    return can.Bus(**kwargs)


def send_frames(bus: can.BusABC, frames: list[can.Message]) -> None:
    """Send ``frames`` in order: one write when the bus can batch (:class:`SocketcandBus`)."""
    if isinstance(bus, SocketcandBus):
        bus.send_batch(frames)
    else:
        for frame in frames:
            bus.send(frame)


def rpdo_frame(node: int, controlword: int, torque: int) -> can.Message:
    """RPDO1 of ``node``: controlword (u16) + target torque (i16, ‰)."""
    return can.Message(arbitration_id=0x200 + node, data=_RPDO.pack(controlword, torque), is_extended_id=False)


def parse_tpdo1(data: bytes) -> tuple[int, int]:
    """(statusword, velocity or position counts) of a TPDO1; :class:`FrameError` if not 6 bytes."""
    if len(data) != _TPDO1.size:
        raise FrameError(f"TPDO1 must carry {_TPDO1.size} bytes, got {len(data)}")
    statusword, value = _TPDO1.unpack(data)
    return int(statusword), int(value)


def parse_tpdo3(data: bytes) -> int:
    """Wheel position (counts) of a TPDO3; :class:`FrameError` if not 4 bytes."""
    if len(data) != _TPDO3.size:
        raise FrameError(f"TPDO3 must carry {_TPDO3.size} bytes, got {len(data)}")
    return int(_TPDO3.unpack(data)[0])


def bring_up_controlword(state: State402, previous: int) -> int:
    """The next controlword of the enable sequence from ``state`` (``previous`` for the reset edge)."""
    if state is State402.FAULT:
        return CW_FAULT_RESET if previous == CW_DISABLE_VOLTAGE else CW_DISABLE_VOLTAGE
    if state is State402.SWITCH_ON_DISABLED:
        return CW_SHUTDOWN
    if state is State402.READY_TO_SWITCH_ON:
        return CW_SWITCH_ON
    if state in (State402.SWITCHED_ON, State402.OPERATION_ENABLED):
        return CW_ENABLE_OPERATION
    return CW_DISABLE_VOLTAGE


# --------------------------------------------------------------------------- mocap sources


class MocapSource(Protocol):
    """Where mocap samples come from: :meth:`take` the newest since the last call."""

    def take(self) -> tuple[FloatArray, float, float] | None:
        """(marker position world m, latency s, arrival ``time.monotonic()``) or None."""
        ...

    def close(self) -> None: ...


class MocapBuffer:
    """A thread-safe latest-sample holder: :meth:`push` from any thread, :meth:`take` in the loop."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: tuple[FloatArray, float, float] | None = None
        self.received = 0
        self.rejected = 0

    def push(self, position: FloatArray | tuple[float, float, float], latency: float) -> None:
        """A sample of the marker (world m) taken ``latency`` s ago; non-finite ones are rejected."""
        p = np.asarray(position, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)) or not (math.isfinite(latency) and latency >= 0.0):
            self.rejected += 1
            return
        with self._lock:
            self._latest = (p.copy(), float(latency), self._clock())
            self.received += 1

    def take(self) -> tuple[FloatArray, float, float] | None:
        with self._lock:
            sample, self._latest = self._latest, None
        return sample

    def close(self) -> None:
        """Nothing to release."""


class ZenohMocapSource(MocapBuffer):
    """A :class:`MocapBuffer` fed by the ``mocap`` topic (``core.messages.Mocap``) of a Zenoh session."""

    def __init__(self, session: Any, robot_id: str, *, owns_session: bool = False) -> None:
        from core import messages, topics
        from core.errors import WireError

        super().__init__()
        self._session = session
        self._owns = owns_session
        self.decode_errors = 0

        def on_sample(sample: Any) -> None:
            try:
                msg = messages.decode(sample.payload.to_bytes(), messages.Mocap, key=str(sample.key_expr))
            except WireError:
                self.decode_errors += 1
                return
            self.push(msg.position, msg.latency)

        self._sub = session.declare_subscriber(topics.key(robot_id, "mocap"), on_sample)

    def close(self) -> None:
        self._sub.undeclare()
        if self._owns:
            self._session.close()


# --------------------------------------------------------------------------- reading


@dataclass(frozen=True, slots=True)
class CanopenReading:
    """A cycle's sensors (:class:`lowlevel.estimator.SensorReadingLike`), robot time ``t`` s."""

    t: float
    imu_quat_wxyz: FloatArray
    imu_gyro_body: FloatArray
    mocap_position: FloatArray | None
    mocap_t: float | None
    wheel_angles: FloatArray
    wheel_speeds: FloatArray
    foot_deflection: float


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


# --------------------------------------------------------------------------- backend


class CanopenBackend:
    """Sensors and commands over CANopen; see the module docstring."""

    name = "canopen"

    def __init__(
        self,
        robot: Robot,
        *,
        config: CanopenConfig,
        mocap: MocapSource | None = None,
        lockstep: bool = False,
        clock: Callable[[], float] = time.monotonic,
        allow_sim_limits: bool = False,
    ) -> None:
        check_limits_profile(robot, allow_sim_limits=allow_sim_limits)
        self.robot = robot
        self.allow_sim_limits = allow_sim_limits
        self.config = config
        self.period_s = config.period_s
        self.lockstep = lockstep
        self.mocap = mocap
        self._clock = clock
        wheel_cpu = config.wheel_counts_per_rev / (2.0 * math.pi)
        foot_cpu = config.foot_counts_per_mm * 1000.0
        self.drives = [DriveView(d, wheel_cpu if d.kind == "wheel" else foot_cpu) for d in config.drives]
        self._by_node = {d.node: d for d in self.drives}
        self._wheels = sorted((d for d in self.drives if d.entry.kind == "wheel"), key=lambda d: d.entry.wheel)
        self._foot = next(d for d in self.drives if d.entry.kind == "foot")
        self.stats = CycleStats()
        self._bus: can.BusABC | None = None
        self._network: canopen.Network | None = None
        self._heartbeat: Any = None
        self._imu: Vn100Reader | None = None
        self._faults: list[tuple[str, str]] = []
        self._enabled = False
        self._t0 = 0.0
        self._cycle = 0
        self._t = 0.0
        self._imu_quat = np.array([1.0, 0.0, 0.0, 0.0])
        self._imu_gyro = np.zeros(3)
        self._imu_t: float | None = None
        self._imu_fault = False
        self._mocap_t_last: float | None = None
        self._mocap_armed_t: float | None = None
        self._mocap_fault = False
        self._mocap_warned = False
        self._mocap_reading: tuple[FloatArray, float] | None = None
        self._bus_error = False
        self._closed = False
        self._syncs = 0
        self._next_heartbeat = 0.0
        self._deferred: list[can.Message] = []
        #: Every frame sent and received, for the ``lowlevel/can`` topic (None when ``record_can`` is off).
        self.can_tap: CanTap | None = CanTap(clock=clock, channel=config.bus.channel) if config.record_can else None

    # ------------------------------------------------------------------ commissioning

    def start(self) -> None:
        """Connect, commission the drives, start heartbeats and NMT, open the IMU; robot time 0 is now."""
        if self._bus is not None:
            return
        if self._closed:
            raise LowlevelError("canopen: the backend was closed; open a new one")
        cfg = self.config
        logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
        logging.getLogger("canopen").setLevel(logging.WARNING)
        try:
            self._bus = open_can_bus(cfg.bus.bus_kwargs())
        except (can.CanError, OSError, TimeoutError) as exc:
            self.close()  # the mocap subscriber's session too
            raise LowlevelError(f"canopen: cannot open the CAN bus {cfg.bus.bus_kwargs()}: {exc}") from exc
        network = canopen.Network(self._bus)
        network.NOTIFIER_CYCLE = 0.05
        if self.can_tap is not None:
            self.can_tap.attach(network)
        network.connect()
        self._network = network
        booted: set[int] = set()
        for drive in self.drives:
            network.subscribe(cia301.HEARTBEAT_BASE + drive.node, self._boot_listener(booted))
        deadline = time.monotonic() + cfg.boot_timeout
        while not booted >= set(self._by_node):
            if time.monotonic() > deadline:
                self.close()
                raise LowlevelError(self._missing("boot-up after NMT reset communication", booted))
            network.send_message(cia301.NMT_COB_ID, bytes((int(NmtCommand.RESET_COMMUNICATION), 0)))
            resend = time.monotonic() + 0.25
            while not booted >= set(self._by_node) and time.monotonic() < resend:
                time.sleep(0.005)
        for drive in self.drives:
            self._commission(network, drive)
        self._next_heartbeat = self._bus_time()  # the master heartbeat: sent by _beat_if_due from here on
        self._beat_if_due()
        states: dict[int, int] = {}
        for drive in self.drives:
            network.subscribe(cia301.HEARTBEAT_BASE + drive.node, self._state_listener(states))
        network.send_message(cia301.NMT_COB_ID, bytes((int(NmtCommand.START), 0)))
        operational = int(NmtState.OPERATIONAL)
        self._wait(
            lambda: all(states.get(n) == operational for n in self._by_node),
            cfg.boot_timeout,
            lambda: self._missing("OPERATIONAL heartbeat", {n for n, s in states.items() if s == operational}),
        )
        assert network.notifier is not None
        network.notifier.stop(1.0)
        network.notifier = None
        self._drain()
        self._open_imu()
        self._t0 = self._clock()
        if self.can_tap is not None:
            self.can_tap.origin = self._t0
        self._cycle = 0
        now = self._bus_time()
        for drive in self.drives:
            drive.hb_t = now
            drive.t_position = 0.0

    def _boot_listener(self, booted: set[int]) -> Callable[[int, bytearray, float], None]:
        def on_frame(can_id: int, data: bytearray, timestamp: float) -> None:
            if bytes(data[:1]) == b"\x00":
                booted.add(can_id - cia301.HEARTBEAT_BASE)

        return on_frame

    def _state_listener(self, states: dict[int, int]) -> Callable[[int, bytearray, float], None]:
        def on_frame(can_id: int, data: bytearray, timestamp: float) -> None:
            if data:
                states[can_id - cia301.HEARTBEAT_BASE] = data[0] & 0x7F

        return on_frame

    def _missing(self, what: str, seen: set[int]) -> str:
        missing = sorted(set(self._by_node) - seen)
        return f"canopen: no {what} from drive node(s) {missing} within {self.config.boot_timeout:g} s"

    def _wait(self, done: Callable[[], bool], timeout: float, message: Callable[[], str]) -> None:
        """Until ``done()`` (frames handled by the canopen notifier); lockstep: SYNCs meanwhile."""
        deadline = time.monotonic() + timeout
        while not done():
            if time.monotonic() > deadline:
                self.close()
                raise LowlevelError(message())
            if self.lockstep:
                self._send_sync()
            else:
                self._beat_if_due()
            time.sleep(0.005)

    def _commission(self, network: canopen.Network, drive: DriveView) -> None:
        cfg = self.config
        node = canopen.RemoteNode(drive.node, str(cfg.eds_path))
        network.add_node(node)
        node.sdo.RESPONSE_TIMEOUT = cfg.sdo_timeout
        entry = drive.entry
        try:
            self._expect(node, 0x1018, 1, cfg.vendor_id, "vendor id")
            self._expect(node, 0x6075, 0, entry.rated_current_ma, "rated current (mA)")
            self._expect(node, 0x6076, 0, entry.rated_torque_mnm, "rated torque (mN·m)")
            self._check_rating(entry)
            self._write(node, 0x6060, 0, MODE_CST, "modes of operation")
            self._expect(node, 0x6061, 0, MODE_CST, "modes of operation display")
            self._write(node, 0x6072, 0, self._max_torque_permille(entry), "max torque (‰)", check=True)
            self._write(node, 0x6071, 0, 0, "target torque")
            self._write(node, 0x6007, 0, cfg.abort_connection_option, "abort connection option", check=True)
            consumer = (cfg.master_node_id << 16) | cfg.consumer_timeout_ms
            self._write(node, 0x1016, 1, consumer, "consumer heartbeat time", check=True)
            self._write(node, 0x1017, 0, cfg.drive_heartbeat_ms, "producer heartbeat time", check=True)
            self._map_pdos(node, entry)
        except (SdoAbortedError, SdoCommunicationError, canopen.ObjectDictionaryError, KeyError) as exc:
            self.close()
            raise LowlevelError(f"canopen: drive node {drive.node} ({entry.kind}) commissioning failed: {exc}") from exc

    def _check_rating(self, entry: DriveEntry) -> None:
        """The limits' torque for this drive within its rated torque (just read back) × the peak ratio."""
        try:
            check_torque_rating(
                self.robot,
                entry,
                entry.rated_torque_mnm,
                self.config.peak_torque_ratio,
                allow_sim_limits=self.allow_sim_limits,
            )
        except LowlevelError:
            self.close()
            raise

    def _max_torque_permille(self, entry: DriveEntry) -> int:
        return max_torque_permille(self.robot, entry, entry.rated_torque_mnm)

    def _variable(self, node: canopen.RemoteNode, index: int, sub: int) -> Any:
        obj = node.sdo[index]
        return obj[sub] if isinstance(obj, canopen.sdo.SdoRecord | canopen.sdo.SdoArray) else obj

    def _read(self, node: canopen.RemoteNode, index: int, sub: int, what: str) -> Any:
        try:
            return self._variable(node, index, sub).raw
        except (SdoAbortedError, SdoCommunicationError) as exc:
            self.close()
            raise LowlevelError(
                f"canopen: drive node {node.id}: reading 0x{index:04X}:{sub:02X} ({what}): {exc}"
            ) from exc

    def _expect(self, node: canopen.RemoteNode, index: int, sub: int, expected: int, what: str) -> None:
        value = self._read(node, index, sub, what)
        if value != expected:
            self.close()
            raise LowlevelError(
                f"canopen: drive node {node.id}: object 0x{index:04X}:{sub:02X} ({what}) is {value}, "
                f"configs/canopen.toml expects {expected}"
            )

    def _write(
        self, node: canopen.RemoteNode, index: int, sub: int, value: int, what: str, *, check: bool = False
    ) -> None:
        try:
            self._variable(node, index, sub).raw = value
        except (SdoAbortedError, SdoCommunicationError) as exc:
            self.close()
            raise LowlevelError(
                f"canopen: drive node {node.id}: writing {value} to 0x{index:04X}:{sub:02X} ({what}) refused: {exc}"
            ) from exc
        if check:
            self._expect(node, index, sub, value, what)

    def _map_pdos(self, node: canopen.RemoteNode, entry: DriveEntry) -> None:
        cfg = self.config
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
        if entry.kind == "wheel":
            tpdo3 = node.tpdo[3]
            tpdo3.cob_id = cia301.TPDO_BASES[2] + entry.node
            tpdo3.clear()
            tpdo3.add_variable(0x6064)
            tpdo3.trans_type = cfg.wheel_position_every
            tpdo3.enabled = True
            tpdo3.save()

    def _open_imu(self) -> None:
        """Open the VN-100 (a device, or a ``socket://`` server) and wait for its first packet, all
        within ``imu.wait`` s, keeping the master heartbeat going; :class:`LowlevelError` otherwise."""
        cfg = self.config.imu
        deadline = time.monotonic() + cfg.wait
        if is_socket_url(cfg.path):
            self._imu = self._connect_imu(deadline)
        else:
            while not Path(cfg.path).exists():
                if time.monotonic() > deadline:
                    self.close()
                    raise LowlevelError(f"canopen: IMU port {cfg.path} does not exist (waited {cfg.wait:g} s)")
                self._beat_if_due()
                time.sleep(0.002)
            try:
                self._imu = Vn100Reader(cfg.path, cfg.baudrate, timeout=0.0)
            except OSError as exc:
                self.close()
                raise LowlevelError(f"canopen: cannot open the IMU port {cfg.path}: {exc}") from exc
        while not self._poll_first_imu():
            if time.monotonic() > deadline:
                self.close()
                raise LowlevelError(f"canopen: no VN-100 packet on {cfg.path} within {cfg.wait:g} s")
            if self.lockstep:
                self._sync_once(record=False)
            else:
                self._beat_if_due()
            time.sleep(0.002)
        self._imu_t = None

    def _connect_imu(self, deadline: float) -> Vn100Reader:
        """Connect to the ``socket://`` VN-100 server, retrying every :data:`IMU_CONNECT_RETRY_S` until
        ``deadline`` (``time.monotonic()`` s): ``archer up`` starts the HIL first, but it may not
        listen yet. A refusal past the deadline is a :class:`LowlevelError` saying to start ``archer hil``."""
        cfg = self.config.imu
        next_try = 0.0
        while True:
            now = time.monotonic()
            if now >= next_try:
                try:
                    return Vn100Reader(cfg.path, cfg.baudrate, timeout=0.0)
                except Vn100ConnectionError as exc:
                    if now > deadline:
                        self.close()
                        raise LowlevelError(f"canopen: {exc} (retried for {cfg.wait:g} s)") from exc
                next_try = now + IMU_CONNECT_RETRY_S
            self._beat_if_due()
            time.sleep(0.002)

    def _poll_first_imu(self) -> bool:
        """Whether the first VN-100 packet has arrived; a port closed meanwhile is a :class:`LowlevelError`
        (over TCP: the HIL serves one lowlevel at a time and closes a second one's connection)."""
        assert self._imu is not None
        try:
            return bool(self._imu.poll())
        except OSError as exc:
            path = self.config.imu.path
            self.close()
            hint = " (the HIL serves one lowlevel at a time: is another one connected?)" if is_socket_url(path) else ""
            raise LowlevelError(f"canopen: the IMU port {path} closed before the first packet: {exc}{hint}") from exc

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
        self._poll_imu()
        self._poll_mocap()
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
        for drive in self.drives:
            drive.got_tpdo = False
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
        for drive in self.drives:
            if drive.got_tpdo:
                drive.missed = 0
                drive.tpdo_fault = False
            else:
                drive.missed += 1
                if drive.missed >= self.config.missed_cycles_fault and not drive.tpdo_fault:
                    drive.tpdo_fault = True
                    self._fault("tpdo_timeout", f"node {drive.node}: no TPDO for {drive.missed} cycles after SYNC")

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
        cob = msg.arbitration_id
        data = bytes(msg.data[: msg.dlc])
        base, node = cob & 0x780, cob & 0x7F
        drive = self._by_node.get(node)
        if drive is None:
            return None
        try:
            if base == cia301.TPDO_BASES[0]:
                statusword, value = parse_tpdo1(data)
                self._on_tpdo1(drive, statusword, value)
                return node
            if base == cia301.TPDO_BASES[2] and drive.entry.kind == "wheel":
                drive.position = parse_tpdo3(data)
                drive.t_position = self._robot_time()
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
        drive = self._by_node[emcy.node]
        drive.last_emcy, drive.last_emcy_t = emcy.code, self._t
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
        self._imu_fault = False
        self._mocap_fault = False
        for drive in self.drives:
            drive.hb_fault = False
            drive.tpdo_fault = False

    def _poll_imu(self) -> None:
        assert self._imu is not None
        try:
            samples = self._imu.poll()
        except OSError as exc:  # the port went away (USB unplugged, the HIL's pty closed): no packets
            samples = []
            if not self._imu_fault:
                self._imu_fault = True
                self._fault("imu_lost", f"VN-100 port error: {exc}")
        if samples:
            sample = samples[-1]
            self._imu_quat = sample.quat_wxyz
            self._imu_gyro = sample.angular_rate_body
            self._imu_t = self._t
            self._imu_fault = False
            self.stats.imu_samples += len(samples)
        elif self._imu_t is None:
            self._imu_t = self._t
        elif self._t - self._imu_t > self.config.imu.timeout and not self._imu_fault:
            self._imu_fault = True
            self._fault("imu_lost", f"no VN-100 packet for {1e3 * (self._t - self._imu_t):.0f} ms")

    def _poll_mocap(self) -> None:
        """Take the newest mocap sample; fault ``mocap_lost`` after ``mocap.fault_timeout`` s without one.

        The gap is counted from the last sample or, when the drives were enabled later, from
        that enable: a mocap that stops faults, and so does one that never arrived after arming
        (the loop must not run on a position it never had). Before arming, a mocap that has not
        come up yet (on the stand it may start late) is only a warning, once.
        """
        self._mocap_reading = None
        if self.mocap is None:
            return
        sample = self.mocap.take()
        if sample is not None:
            position, latency, arrival = sample
            arrived = self._t if self.lockstep else min(self._t, arrival - self._t0)
            self._mocap_reading = (position, arrived - latency)
            self._mocap_t_last = self._t
            self._mocap_fault = False
            return
        timeout = self.config.mocap.fault_timeout
        if timeout <= 0.0 or self._mocap_fault:
            return
        armed_t = self._mocap_armed_t if self._enabled else None
        last = self._mocap_t_last
        if armed_t is not None and (last is None or armed_t > last):
            if self._t - armed_t > timeout:
                self._mocap_fault = True
                gap_ms = 1e3 * (self._t - armed_t)
                self._fault("mocap_lost", f"no mocap sample since the drives were enabled {gap_ms:.0f} ms ago")
        elif last is not None:
            if self._t - last > timeout:
                self._mocap_fault = True
                self._fault("mocap_lost", f"no mocap sample for {1e3 * (self._t - last):.0f} ms")
        elif self._t > timeout and not self._mocap_warned:
            self._mocap_warned = True
            _LOG.warning(
                "no mocap sample yet after %.0f ms (disarmed: not a fault; arming without one faults mocap_lost "
                "after %.0f ms)",
                1e3 * self._t,
                1e3 * timeout,
            )

    def _check_health(self) -> None:
        now = self._bus_time()
        timeout = self.config.drive_heartbeat_timeout_ms / 1000.0
        if any(d.hb_t is not None and now - d.hb_t > timeout and not d.hb_fault for d in self.drives):
            # Read what has arrived before calling a heartbeat lost: a loop preempted after this
            # cycle's drain has the drives' heartbeats waiting in the socket, not missing.
            self._drain()
            now = self._bus_time()
        for drive in self.drives:
            if drive.hb_t is not None and now - drive.hb_t > timeout and not drive.hb_fault:
                drive.hb_fault = True
                self._fault("heartbeat_lost", f"node {drive.node}: no heartbeat for {1e3 * (now - drive.hb_t):.0f} ms")
            if self._enabled and drive.got_tpdo and drive.state is not State402.OPERATION_ENABLED:
                self._enabled_lost(drive)

    def _enabled_lost(self, drive: DriveView) -> None:
        self._enabled = False
        self._fault("drive_state", f"node {drive.node} left OPERATION ENABLED: {drive.state.name}")

    def _fault(self, code: str, message: str) -> None:
        _LOG.warning("fault %s: %s", code, message)
        self._faults.append((code, message))

    def read(self) -> CanopenReading:
        """The sensors of the current cycle."""
        wheels = self._wheels
        speeds = np.array([d.velocity for d in wheels])
        angles = np.array([d.position / d.counts_per_unit + d.velocity * (self._t - d.t_position) for d in wheels])
        mocap = self._mocap_reading
        return CanopenReading(
            t=self._t,
            imu_quat_wxyz=self._imu_quat.copy(),
            imu_gyro_body=self._imu_gyro.copy(),
            mocap_position=None if mocap is None else mocap[0],
            mocap_t=None if mocap is None else mocap[1],
            wheel_angles=angles,
            wheel_speeds=speeds,
            foot_deflection=self._foot.value / self._foot.counts_per_unit,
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
                self._mocap_armed_t = self._t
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

    def truth(self) -> None:
        """No ground truth on a bus."""
        return None

    def drive_statuses(self) -> tuple[messages.DriveStatus, ...]:
        """Each drive's CiA 402 state, statusword and last EMCY, for ``LowlevelStatus.drives``."""
        return tuple(
            messages.DriveStatus(
                node=d.node,
                state=d.state.name,
                statusword=d.statusword & 0xFFFF,
                last_emcy=d.last_emcy,
                last_emcy_t=d.last_emcy_t,
            )
            for d in self.drives
        )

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
        if self._imu is not None:
            self._imu.close()
        if self.mocap is not None:
            self.mocap.close()


def open_canopen_backend(
    robot: Robot,
    *,
    config: CanopenConfig | None = None,
    config_path: str | Path | None = None,
    overrides: tuple[str, ...] = (),
    mocap: MocapSource | None = None,
    lockstep: bool = False,
    zenoh_config: str | Path | None = None,
    robot_id: str | None = None,
    allow_sim_limits: bool = False,
) -> CanopenBackend:
    """The ``canopen`` backend of :data:`lowlevel.backends.BACKENDS`.

    ``config`` (else loaded from ``config_path`` / ``$ARCHER_CANOPEN_CONFIG`` /
    ``configs/canopen.toml`` with ``overrides``); ``mocap`` a source, else — when the config's
    ``mocap.source`` is "zenoh" — a subscriber of ``archer/<robot_id>/mocap`` on a session opened
    with ``zenoh_config`` (``deploy.zenoh_session`` resolution). ``allow_sim_limits``: run a limits
    profile other than ``hardware`` (refused otherwise, before anything is opened; :mod:`lowlevel.drive_limits`).
    """
    if not allow_sim_limits:
        check_limits_profile(robot, allow_sim_limits=False)  # before the Zenoh session (the backend warns)
    cfg = config if config is not None else load_canopen_config(config_path, overrides=overrides)
    if mocap is None and cfg.mocap.source == "zenoh":
        from core import topics
        from deploy.zenoh_session import open_session

        session = open_session(zenoh_config, role="robot")
        mocap = ZenohMocapSource(session, robot_id or topics.DEFAULT_ROBOT_ID, owns_session=True)
    return CanopenBackend(robot, config=cfg, mocap=mocap, lockstep=lockstep, allow_sim_limits=allow_sim_limits)
