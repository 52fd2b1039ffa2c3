"""Configuration of the ``canopen`` lowlevel backend (``configs/canopen.toml``), frozen and validated.

The file is ``$ARCHER_CANOPEN_CONFIG`` when set, else ``configs/canopen.toml``. On the HIL
bench the CAN link is python-can's ``socketcand`` client of the simulated bus
(``interface = "socketcand"``, ``host``, ``port``, ``channel = "can0"``); on the robot only the
``[canopen.bus]`` table changes (``interface = "socketcan"``, ``channel = "can0"``).

Each ``[[canopen.drives]]`` entry is what the master *expects* of a drive: the rated current
0x6075 (mA) and rated torque 0x6076 (mN·m) are motor data commissioned into the drive with
the vendor's tool; the master reads them and refuses a drive whose values differ (it never
overwrites them: a wrong rated torque would silently rescale every torque command).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec

from core import config as core_config
from lowlevel.drivers.vn100 import parse_socket_url
from lowlevel.errors import LowlevelConfigError

#: Environment variable naming another canopen config file.
CANOPEN_CONFIG_ENV = "ARCHER_CANOPEN_CONFIG"
#: The repository root (relative paths in the config are resolved against it).
REPO_ROOT = Path(__file__).resolve().parent.parent

Positive = Annotated[float, msgspec.Meta(gt=0.0)]
NodeId = Annotated[int, msgspec.Meta(ge=1, le=127)]
Millis = Annotated[int, msgspec.Meta(ge=1, le=65535)]


class _Frozen(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Base: immutable, unknown keys rejected."""


class BusConfig(_Frozen, frozen=True, forbid_unknown_fields=True):
    """The python-can bus: ``interface`` and its arguments; ``bitrate`` bit/s for the load figures;
    ``tcp_tune`` (socketcand) sets TCP_NODELAY / TCP_QUICKACK on the client socket — without it
    Nagle's algorithm holds a SYNC behind the RPDOs until the server's delayed ACK (up to 40 ms)."""

    interface: Literal["socketcand", "socketcan", "virtual"] = "socketcand"
    channel: str = "can0"
    host: str = "127.0.0.1"
    port: Annotated[int, msgspec.Meta(ge=1, le=65535)] = 29536
    bitrate: Annotated[int, msgspec.Meta(ge=10_000, le=1_000_000)] = 1_000_000
    tcp_tune: bool = True

    def bus_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``can.Bus`` for this link."""
        if self.interface == "socketcand":
            return {
                "interface": "socketcand",
                "channel": self.channel,
                "host": self.host,
                "port": self.port,
                "tcp_tune": self.tcp_tune,
            }
        return {"interface": self.interface, "channel": self.channel}


class DriveEntry(_Frozen, frozen=True, forbid_unknown_fields=True):
    """One drive: CANopen ``node``, ``kind`` ("wheel" with its ``wheel`` index 0..2, or "foot"),
    the rated current (mA) and rated torque (mN·m) it must report."""

    node: NodeId
    kind: Literal["wheel", "foot"]
    rated_current_ma: Annotated[int, msgspec.Meta(ge=1, le=0xFFFFFFFF)]
    rated_torque_mnm: Annotated[int, msgspec.Meta(ge=1, le=0xFFFFFFFF)]
    wheel: Annotated[int, msgspec.Meta(ge=0, le=2)] = 0


class ImuConfig(_Frozen, frozen=True, forbid_unknown_fields=True):
    """The VN-100 serial link: ``path`` a serial device (the robot's UART, the HIL's pty symlink) or
    a serial-over-TCP server ``socket://HOST:PORT`` (the HIL's ``tcp`` transport, a ser2net);
    ``baudrate`` (ignored over TCP); ``timeout`` s without a packet → fault ``imu_lost``; ``wait`` s
    allowed at start for the port to exist (the server to accept) and the first packet to arrive."""

    path: Annotated[str, msgspec.Meta(min_length=1)] = "/tmp/archer-imu"
    baudrate: Annotated[int, msgspec.Meta(gt=0)] = 921600
    # ≤ 1 s: the attitude loop runs on the last orientation until then, and a second of a
    # stale one is a fall; 1 s still lets the parser resynchronise after a burst of garbage.
    timeout: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.02
    wait: Positive = 10.0

    def __post_init__(self) -> None:
        if "://" in self.path:
            parse_socket_url(self.path)  # Vn100Error (a ValueError) naming the expected form


class MocapConfig(_Frozen, frozen=True, forbid_unknown_fields=True):
    """Motion capture: ``source`` "zenoh" (the ``mocap`` topic) or "none"; ``fault_timeout`` s
    without a sample (since the last one, or since the drives were enabled) → fault
    ``mocap_lost`` (0 disables the check); ``wait`` s the backend waits, when it opens, for a first
    sample (0: not at all — a mocap that comes up later is a warning until arming; > 0: no sample
    by then is an error, as for the VN-100: for a lowlevel that arms at start, ``--autostart``)."""

    source: Literal["zenoh", "none"] = "zenoh"
    wait: Annotated[float, msgspec.Meta(ge=0.0, le=600.0)] = 0.0
    # ≤ 1 s: the position is extrapolated ballistically meanwhile (g t²/2 ≈ 5 m of error at 1 s
    # in free fall), longer is not a position at all.
    fault_timeout: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.25


class CanopenConfig(_Frozen, frozen=True, forbid_unknown_fields=True):
    """The master: cycle, heartbeats, timeouts, encoder scaling, drives.

    ``rate_hz`` cycle (SYNC) rate; ``master_node_id`` the id of the master's heartbeat
    (0x700 + id); ``master_heartbeat_ms`` its period; ``drive_heartbeat_ms`` the drives'
    producer period 0x1017; ``consumer_timeout_ms`` the drives' consumer 0x1016 on the master
    (a dead master stops the motors after this); ``drive_heartbeat_timeout_ms`` the master's
    consumer of each drive; ``abort_connection_option`` 0x6007 (1 fault, 2 disable voltage,
    3 quick stop); ``tpdo_timeout_ms`` wait for the TPDOs after a SYNC; ``missed_cycles_fault``
    consecutive cycles without a drive's TPDO → fault ``tpdo_timeout``; ``enable_timeout`` s
    for the CiA 402 bring-up; ``sdo_timeout`` s per SDO; ``boot_timeout`` s for boot-ups and
    NMT state changes; ``wheel_position_every`` SYNCs between wheel position TPDOs (TPDO3);
    ``telemetry_every`` SYNCs between a drive's telemetry TPDOs (TPDO4: current, DC link, temperature);
    ``wheel_counts_per_rev`` and ``foot_counts_per_mm`` encoder scaling; ``vendor_id``
    expected in 0x1018:1 (ELMO 0x9A); ``eds`` the drives' EDS (relative to the repository);
    ``record_can`` every frame the master sends and receives is kept for the ``lowlevel/can``
    topic (:mod:`lowlevel.can_tap`; the session recorder writes it); ``peak_torque_ratio`` the
    largest max torque 0x6072 commissioned, as a multiple of a drive's rated torque 0x6076 (the
    drive's peak / continuous current): limits asking more are refused at commissioning
    (docs/decisions.md, "peak torque ratio").
    """

    rate_hz: Annotated[float, msgspec.Meta(gt=0.0, le=2000.0)] = 500.0
    master_node_id: NodeId = 127
    master_heartbeat_ms: Millis = 20
    drive_heartbeat_ms: Millis = 50
    # ≤ 500 ms: a dead or hung master leaves the drives on their last torque this long (at the
    # hardware 1.5 N·m a wheel reaches its speed limit well within it); 500 ms is still ≥ 7× the
    # 30–70 ms scheduling stalls of a loaded host.
    consumer_timeout_ms: Annotated[int, msgspec.Meta(ge=1, le=500)] = 100
    # ≤ 1000 ms: a drive that died unnoticed longer than a hop's flight leaves the loop
    # commanding a wheel that does not turn; the drive's own consumer covers the master side.
    drive_heartbeat_timeout_ms: Annotated[int, msgspec.Meta(ge=1, le=1000)] = 150
    abort_connection_option: Annotated[int, msgspec.Meta(ge=1, le=3)] = 1
    # Below the cycle period (checked with rate_hz in __post_init__): the wait must end before
    # the next SYNC is due.
    tpdo_timeout_ms: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] = 1.5
    # ≤ 500 cycles (1 s at 500 Hz): longer, the loop controls a wheel whose feedback is gone.
    missed_cycles_fault: Annotated[int, msgspec.Meta(ge=1, le=500)] = 25
    enable_timeout: Positive = 0.5
    sdo_timeout: Positive = 0.3
    boot_timeout: Positive = 3.0
    wheel_position_every: Annotated[int, msgspec.Meta(ge=1, le=240)] = 10
    telemetry_every: Annotated[int, msgspec.Meta(ge=1, le=240)] = 50
    wheel_counts_per_rev: Annotated[int, msgspec.Meta(gt=0)] = 102400
    foot_counts_per_mm: Positive = 512.0
    vendor_id: Annotated[int, msgspec.Meta(ge=0, le=0xFFFFFFFF)] = 0x9A
    eds: str = "hil/eds/elmo_gold_twitter.eds"
    record_can: bool = True
    peak_torque_ratio: Annotated[float, msgspec.Meta(ge=1.0, le=4.0)] = 2.0
    bus: BusConfig = BusConfig()
    imu: ImuConfig = ImuConfig()
    mocap: MocapConfig = MocapConfig()
    drives: tuple[DriveEntry, ...] = ()

    def __post_init__(self) -> None:
        nodes = [d.node for d in self.drives]
        if len(set(nodes)) != len(nodes) or self.master_node_id in nodes:
            raise ValueError(
                f"drive node ids {nodes} must be distinct and differ from the master {self.master_node_id}"
            )
        wheels = sorted(d.wheel for d in self.drives if d.kind == "wheel")
        feet = [d for d in self.drives if d.kind == "foot"]
        if wheels != [0, 1, 2] or len(feet) != 1:
            raise ValueError(f"need three wheel drives (wheel 0, 1, 2) and one foot drive, got wheels {wheels}")
        if self.consumer_timeout_ms <= self.master_heartbeat_ms:
            raise ValueError("consumer_timeout_ms must exceed master_heartbeat_ms")
        if self.drive_heartbeat_timeout_ms <= self.drive_heartbeat_ms:
            raise ValueError("drive_heartbeat_timeout_ms must exceed drive_heartbeat_ms")
        if self.tpdo_timeout_ms * 1e-3 >= 1.0 / self.rate_hz:
            raise ValueError(
                f"tpdo_timeout_ms {self.tpdo_timeout_ms} must be shorter than the cycle"
                f" ({1e3 / self.rate_hz:g} ms at rate_hz {self.rate_hz:g})"
            )

    @property
    def period_s(self) -> float:
        """Cycle period, s."""
        return 1.0 / self.rate_hz

    @property
    def eds_path(self) -> Path:
        """The EDS file, resolved."""
        path = Path(self.eds)
        return path if path.is_absolute() else REPO_ROOT / path


class CanopenFile(_Frozen, frozen=True, forbid_unknown_fields=True):
    """``configs/canopen.toml`` as written: one ``[canopen]`` table."""

    canopen: CanopenConfig


def default_config_path() -> Path:
    """``$ARCHER_CANOPEN_CONFIG`` or ``configs/canopen.toml``."""
    env = os.environ.get(CANOPEN_CONFIG_ENV)
    return Path(env) if env else core_config.config_path("canopen.toml")


def load_canopen_config(path: Path | str | None = None, *, overrides: Iterable[str] = ()) -> CanopenConfig:
    """Load the canopen config (see :func:`default_config_path`) with ``KEY=VALUE`` overrides.

    Raises:
        ConfigError: missing file, unknown key, wrong type or range (naming the key).
        LowlevelConfigError: the EDS file does not exist.
    """
    path = Path(path) if path is not None else default_config_path()
    config = core_config.load(CanopenFile, path, overrides=overrides).canopen
    if not config.eds_path.is_file():
        raise LowlevelConfigError(f"{path}: canopen.eds {config.eds_path} does not exist")
    return config
