"""Factory setup of the simulated drives (:class:`DriveConfig`, one per node) and their EMCY codes.

The EMCY error codes follow CiA 301 table 21 and the ELMO manual; :func:`error_register_for`
maps a code to the error register 0x1001 it sets. :func:`drive_configs` derives ARCHER's four
drives (rated current / torque, torque limit, encoder resolution) from the robot's parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from core.params import Robot
from hil.od import EDS_PATH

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
    :param ambient_c: drive temperature (°C) at power on and the thermal model's sink.
    :param heating_c_per_s: temperature rise rate (°C/s) at rated current from ambient (i²t:
        dT/dt = heating·(i / i_rated)² − (T − ambient) / thermal_time_constant).
    :param thermal_time_constant: s of the drive's cooling toward ambient.
    :param following_lag: s of the position loop's lag the following error 0x60F4 models
        (following error counts = velocity counts/s × lag).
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
    ambient_c: float = 25.0
    heating_c_per_s: float = 2.0
    thermal_time_constant: float = 120.0
    following_lag: float = 1e-3

    def __post_init__(self) -> None:
        if not 1 <= self.node_id <= 127:
            raise ValueError(f"node id {self.node_id} outside 1..127")
        if self.kind not in ("wheel", "foot"):
            raise ValueError(f"drive kind {self.kind!r} must be 'wheel' or 'foot'")
        if self.rated_current_ma <= 0 or self.rated_torque_mnm <= 0 or not 0 < self.max_torque_permille <= 0xFFFF:
            raise ValueError("rated current, rated torque and max torque must be positive (max torque ≤ 65535 ‰)")
        if self.counts_per_unit <= 0 or self.torque_time_constant < 0:
            raise ValueError("counts_per_unit must be > 0 and torque_time_constant ≥ 0")
        if self.heating_c_per_s < 0 or self.thermal_time_constant <= 0 or self.following_lag < 0:
            raise ValueError("heating_c_per_s and following_lag must be ≥ 0, thermal_time_constant > 0")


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
