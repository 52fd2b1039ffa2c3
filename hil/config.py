"""Configuration of the simulated motor bus (``configs/hil.toml``), frozen and validated.

Load with :func:`load_hil_config` (``core.config.load`` with ``KEY=VALUE`` overrides). The
sensor models are :class:`sim.sensors.SensorConfig` (IMU noise, mocap rate / latency / noise,
encoder quantization of the twin's own readings; the drives quantize their encoders
themselves). Units SI.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Literal

import msgspec

from core import config as core_config
from core.params import LIMITS_PROFILES
from sim.sensors import SensorConfig

Positive = Annotated[float, msgspec.Meta(gt=0.0)]


class _Frozen(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Base: immutable, unknown keys rejected."""


class BusSettings(_Frozen, frozen=True, forbid_unknown_fields=True):
    """The socketcand server and the drives' thread: ``host``, ``port`` (0 = ephemeral),
    ``channel``, ``bitrate`` bit/s (bus-load statistics), ``tick_hz`` drive tick rate,
    ``log`` a python-can log of every frame (suffix picks the format; "" = none)."""

    host: str = "127.0.0.1"
    port: Annotated[int, msgspec.Meta(ge=0, le=65535)] = 29536
    channel: str = "can0"
    bitrate: Annotated[int, msgspec.Meta(ge=10_000, le=1_000_000)] = 1_000_000
    tick_hz: Annotated[float, msgspec.Meta(gt=0.0, le=10_000.0)] = 1000.0
    log: str = ""


class ImuSettings(_Frozen, frozen=True, forbid_unknown_fields=True):
    """The VN-100: packets at ``rate_hz`` through ``transport`` (:mod:`hil.imu`).

    ``"pty"``: a pseudo-terminal; ``link`` a symlink to its slave that the lowlevel opens
    (``configs/canopen.toml`` imu.path), "" for none. ``"tcp"``: a serial-over-TCP server on
    127.0.0.1:``port`` (one client at a time), which the lowlevel opens as
    ``socket://127.0.0.1:PORT``; ``link`` is not used. ``port`` is fixed (1..65535), not
    ephemeral: the lowlevel, another process, has to know it."""

    rate_hz: Annotated[float, msgspec.Meta(gt=0.0, le=800.0)] = 800.0
    transport: Literal["pty", "tcp"] = "pty"
    link: str = "/tmp/archer-imu"
    port: Annotated[int, msgspec.Meta(ge=1, le=65535)] = 29537


class PlantSettings(_Frozen, frozen=True, forbid_unknown_fields=True):
    """The twin: ``initial_position`` world m (upright, at rest); ``stand`` "until_commanded" holds
    the torso (the robot on its stand) until every drive is enabled and a drive produces torque or
    they have all been enabled for ``release_after`` s of simulated time (0: only torque releases;
    see :mod:`hil.plant`), "always" never lets go (bus tests), "gimbal" holds its position only, never
    letting go (the torso turns freely about its origin: the stand ``archer preflight`` needs), "none"
    drops it at once; ``max_catchup`` physics steps run per wake-up of the real-time loop after a stall
    (beyond, the plant loses time: realtime factor < 1);
    ``truth_rate_hz`` of the ``truth`` topic; ``lockstep_steps_per_sync`` physics steps per SYNC in
    lockstep (2 for a 500 Hz master)."""

    initial_position: tuple[float, float, float] = (0.0, 0.0, 0.55)
    stand: Literal["until_commanded", "always", "gimbal", "none"] = "until_commanded"
    release_after: Annotated[float, msgspec.Meta(ge=0.0, le=3600.0)] = 1.0
    max_catchup: Annotated[int, msgspec.Meta(ge=1, le=1000)] = 50
    truth_rate_hz: Annotated[float, msgspec.Meta(gt=0.0, le=1000.0)] = 200.0
    lockstep_steps_per_sync: Annotated[int, msgspec.Meta(ge=1, le=100)] = 2


class MocapSettings(_Frozen, frozen=True, forbid_unknown_fields=True):
    """The mocap system on its real wire (:mod:`hil.natnet`): an OptiTrack NatNet 3.1 server.

    ``enabled`` serves it (``protocol`` "natnet", the only one); the command socket on
    ``host``:``command_port`` answers NAT_CONNECT / NAT_REQUEST_MODELDEF (0 = ephemeral, tests);
    frames go to ``data_port`` of every client that connected (``transport`` "unicast") or to
    ``multicast_group``:``data_port`` on ``host``'s interface ("multicast"). One rigid body
    ``rigid_body_name`` / ``rigid_body_id``, sampled at ``rate_hz`` of simulated time, sent
    ``latency_s`` after its exposure (stamped in the frame), position noise ``position_noise_m``
    std per axis. Its position is the marker-set pivot, ``marker_offset_m`` (torso frame) from the
    torso origin — the plant's physical marker placement, which the bridge's body-to-torso offset
    undoes; the pose is published in a world with ``up_axis`` up ("y": OptiTrack's default,
    ``(x, z, −y)`` of archer's Z-up world; "z": archer's own axes). ``zenoh_topic``: the plant also puts its
    sensor model's marker samples on the ``mocap`` Zenoh topic (:mod:`hil.mocap`); false where
    ``archer mocap`` reads this server and is that topic's only publisher (the ``hil`` profile)."""

    enabled: bool = True
    zenoh_topic: bool = True
    protocol: Literal["natnet"] = "natnet"
    host: str = "127.0.0.1"
    command_port: Annotated[int, msgspec.Meta(ge=0, le=65535)] = 1510
    data_port: Annotated[int, msgspec.Meta(ge=1, le=65535)] = 1511
    transport: Literal["unicast", "multicast"] = "unicast"
    multicast_group: str = "239.255.42.99"
    rate_hz: Annotated[float, msgspec.Meta(gt=0.0, le=1000.0)] = 120.0
    latency_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.005
    position_noise_m: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.0
    rigid_body_name: Annotated[str, msgspec.Meta(min_length=1, max_length=255)] = "archer"
    rigid_body_id: Annotated[int, msgspec.Meta(ge=0, le=2**31 - 1)] = 1
    up_axis: Literal["y", "z"] = "y"
    marker_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.1016)

    def __post_init__(self) -> None:
        if self.command_port != 0 and self.command_port == self.data_port:
            raise ValueError(f"mocap.data_port {self.data_port} is mocap.command_port: choose another")
        if "\0" in self.rigid_body_name or not self.rigid_body_name.isprintable():
            raise ValueError(f"mocap.rigid_body_name {self.rigid_body_name!r} must be printable (a NatNet C string)")


class WiringSettings(_Frozen, frozen=True, forbid_unknown_fields=True):
    """``[hil.wiring]``: the robot miswired on purpose from the start (``archer preflight`` must catch each;
    :mod:`hil.faults` ``WIRING_KINDS`` do the same at run time). Defaults: wired right.

    ``swapped_wheel_nodes``: two wheel drives' node ids whose motors are swapped (node a drives
    wheel b's motor and reads its encoder); ``reversed_wheel_nodes``: drives whose motor and
    encoder polarity is reversed; ``imu_upside_down``: the VN-100 mounted rotated 180° about the
    torso x axis; ``wrong_identity_node``: a drive reporting another product code in 0x1018:2
    (``wrong_product_code``); ``supply_mv``: every drive's DC link voltage 0x6079 (mV);
    ``mocap_up_axis_flipped``: the mocap pose (the ``mocap`` topic and NatNet) with the other up axis.
    """

    swapped_wheel_nodes: tuple[int, ...] = ()
    reversed_wheel_nodes: tuple[int, ...] = ()
    imu_upside_down: bool = False
    wrong_identity_node: Annotated[int, msgspec.Meta(ge=0, le=127)] = 0
    wrong_product_code: Annotated[int, msgspec.Meta(ge=0, le=0xFFFFFFFF)] = 0x00020000
    supply_mv: Annotated[int, msgspec.Meta(ge=0, le=0xFFFFFFFF)] = 48000
    mocap_up_axis_flipped: bool = False

    def __post_init__(self) -> None:
        if self.swapped_wheel_nodes and (
            len(self.swapped_wheel_nodes) != 2 or self.swapped_wheel_nodes[0] == self.swapped_wheel_nodes[1]
        ):
            raise ValueError(
                f"wiring.swapped_wheel_nodes must name two different nodes, got {self.swapped_wheel_nodes}"
            )


SmallAngle = Annotated[float, msgspec.Meta(ge=-0.5, le=0.5)]


class SensorErrorSettings(_Frozen, frozen=True, forbid_unknown_fields=True):
    """``[hil.sensor_errors]``: the sensors' errors ``archer calibrate`` measures back (:mod:`lowlevel.calibration`).
    Defaults: none.

    ``gyro_bias_rad_s`` added to the VN-100's rate (its own axes, rad/s); ``imu_tilt_rad`` (roll, pitch)
    the VN-100's mounting rotation from the torso, ``R_m = Ry(pitch) Rx(roll)``: it reports
    ``q_torso ⊗ q_m`` and ``R_mᵀ ω``; ``foot_offset_m`` added to the foot encoder's deflection (m)."""

    gyro_bias_rad_s: tuple[SmallAngle, SmallAngle, SmallAngle] = (0.0, 0.0, 0.0)
    imu_tilt_rad: tuple[SmallAngle, SmallAngle] = (0.0, 0.0)
    foot_offset_m: Annotated[float, msgspec.Meta(ge=-0.05, le=0.05)] = 0.0


class HilConfig(_Frozen, frozen=True, forbid_unknown_fields=True):
    """``archer hil``: the robot ``limits`` profile (``hardware``: the robot the canopen lowlevel is
    configured for; ``archer up`` passes its profile's), the noise ``seed``, bus, IMU, plant, sensors, mocap,
    wiring, sensor errors."""

    limits: str = "hardware"
    seed: int = 0
    bus: BusSettings = BusSettings()
    imu: ImuSettings = ImuSettings()
    plant: PlantSettings = PlantSettings()
    sensors: SensorConfig = SensorConfig(mocap_latency=0.005)
    mocap: MocapSettings = MocapSettings()
    wiring: WiringSettings = WiringSettings()
    sensor_errors: SensorErrorSettings = SensorErrorSettings()

    def __post_init__(self) -> None:
        if self.limits not in LIMITS_PROFILES:
            raise ValueError(f"limits {self.limits!r} must be one of {LIMITS_PROFILES}")
        if self.imu.transport == "tcp" and self.imu.port == self.bus.port:
            raise ValueError(f"imu.port {self.imu.port} is the socketcand bus's bus.port: choose another")


class HilFile(_Frozen, frozen=True, forbid_unknown_fields=True):
    """``configs/hil.toml`` as written: one ``[hil]`` table."""

    hil: HilConfig


def load_hil_config(path: Path | str | None = None, *, overrides: Iterable[str] = ()) -> HilConfig:
    """Load ``configs/hil.toml`` (or ``path``) with ``KEY=VALUE`` overrides (e.g. ``hil.bus.port=0``).

    Raises:
        ConfigError: missing file, unknown key, wrong type or range (naming the key path).
    """
    path = Path(path) if path is not None else core_config.config_path("hil.toml")
    return core_config.load(HilFile, path, overrides=overrides).hil
