"""ARCHER's physical parameters, loaded from ``configs/robot.toml``.

Frozen, typed structures; every value is validated on load (unknown or missing
keys, negative masses, non-positive-definite inertias, non-unit or
non-orthogonal wheel axes) and the error names the key path.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import msgspec
import numpy as np

from core import config

Positive = Annotated[float, msgspec.Meta(gt=0.0)]
NonNegative = Annotated[float, msgspec.Meta(ge=0.0)]
Vec3 = tuple[float, float, float]

#: Names of the limits profiles every robot.toml must define.
LIMITS_PROFILES = ("sim", "hardware")


class _Frozen(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Base: immutable, unknown keys rejected."""


def _check_inertia(diag: Vec3) -> None:
    """A diagonal inertia is physical iff positive and satisfying the triangle inequality."""
    a, b, c = diag
    if min(diag) <= 0.0:
        raise ValueError(f"inertia_diag {diag} must be positive definite (all entries > 0)")
    if a + b < c or b + c < a or a + c < b:
        raise ValueError(f"inertia_diag {diag} violates the triangle inequality")


class RobotInfo(_Frozen, frozen=True, forbid_unknown_fields=True):
    id: str
    gravity: Positive


class Torso(_Frozen, frozen=True, forbid_unknown_fields=True):
    mass: Positive
    inertia_diag: Vec3
    collision_radius: Positive
    collision_half_height: Positive

    def __post_init__(self) -> None:
        _check_inertia(self.inertia_diag)


class Wheels(_Frozen, frozen=True, forbid_unknown_fields=True):
    mass: Positive
    inertia_diag: Vec3
    positions: tuple[Vec3, Vec3, Vec3]
    axes: tuple[Vec3, Vec3, Vec3]

    def __post_init__(self) -> None:
        _check_inertia(self.inertia_diag)
        axes = np.asarray(self.axes)
        for i, axis in enumerate(axes):
            if abs(np.linalg.norm(axis) - 1.0) > 1e-9:
                shown = tuple(float(x) for x in axis)
                raise ValueError(f"axes[{i}] = {shown} is not a unit vector (|a| = {np.linalg.norm(axis):.6g})")
        gram = axes @ axes.T
        if np.max(np.abs(gram - np.eye(3))) > 1.5e-3:
            raise ValueError("axes must form an orthogonal triad (|dot| <= 0.0015)")
        if np.linalg.det(axes) <= 0.0:
            raise ValueError("axes must form a right-handed triad")

    @property
    def axes_matrix(self) -> np.ndarray:
        """3×3 matrix whose columns are the wheel spin axes in the torso frame."""
        return np.asarray(self.axes, dtype=float).T


class Foot(_Frozen, frozen=True, forbid_unknown_fields=True):
    mass: Positive
    inertia_diag: Vec3
    rest_offset_z: float
    contact_radius: Positive
    travel: tuple[float, float]
    spring_damping: NonNegative
    pulley_radius: Positive
    gear_ratio: Positive
    motor_torque_constant: Positive
    motor_torque_max: Positive
    cable_stretch_factor: Positive
    encoder_counts_per_mm: Positive

    def __post_init__(self) -> None:
        _check_inertia(self.inertia_diag)
        lo, hi = self.travel
        if not (lo == 0.0 and hi > lo):
            raise ValueError(f"travel {self.travel} must be [0, max] with max > 0 (ℓ = 0 is the hard stop)")
        if self.rest_offset_z >= 0.0:
            raise ValueError(f"rest_offset_z {self.rest_offset_z} must be below the torso (< 0)")

    @property
    def cable_force_max(self) -> float:
        """Largest cable pull on the foot, N (motor torque × gear / pulley radius)."""
        return self.motor_torque_max * self.gear_ratio / self.pulley_radius


class Actuators(_Frozen, frozen=True, forbid_unknown_fields=True):
    wheel_torque_constant: Positive
    wheel_current_max: Positive
    wheel_encoder_counts_per_rev: Annotated[int, msgspec.Meta(gt=0)]


class Sensors(_Frozen, frozen=True, forbid_unknown_fields=True):
    mocap_marker_offset: Vec3


class Limits(_Frozen, frozen=True, forbid_unknown_fields=True):
    wheel_torque_max: Positive
    wheel_speed_max: Positive
    spring_stiffness: Positive


class LimitsProfiles(_Frozen, frozen=True, forbid_unknown_fields=True):
    """The ``[limits.*]`` tables: one per name in :data:`LIMITS_PROFILES`."""

    sim: Limits
    hardware: Limits


class RobotFile(_Frozen, frozen=True, forbid_unknown_fields=True):
    """The file as written: all limits profiles."""

    robot: RobotInfo
    torso: Torso
    wheels: Wheels
    foot: Foot
    actuators: Actuators
    sensors: Sensors
    limits: LimitsProfiles


class Robot(_Frozen, frozen=True, forbid_unknown_fields=True):
    """The robot with one limits profile selected."""

    robot: RobotInfo
    torso: Torso
    wheels: Wheels
    foot: Foot
    actuators: Actuators
    sensors: Sensors
    limits: Limits
    profile: str

    @property
    def total_mass(self) -> float:
        return self.torso.mass + 3 * self.wheels.mass + self.foot.mass

    @property
    def gravity(self) -> float:
        return self.robot.gravity


def robot_from_table(table: dict[str, Any], profile: str = "sim", *, source: str = "robot.toml") -> Robot:
    """Validate a robot table and select the limits ``profile``."""
    rf = config.convert(table, RobotFile, source=source)
    if profile not in LIMITS_PROFILES:
        raise config.ConfigError(f"{source}: unknown limits profile {profile!r}; have {list(LIMITS_PROFILES)}")
    return Robot(
        robot=rf.robot,
        torso=rf.torso,
        wheels=rf.wheels,
        foot=rf.foot,
        actuators=rf.actuators,
        sensors=rf.sensors,
        limits=getattr(rf.limits, profile),
        profile=profile,
    )


def load_robot(
    profile: str = "sim",
    path: Path | str | None = None,
    *,
    overrides: tuple[str, ...] = (),
) -> Robot:
    """Load ``configs/robot.toml`` (or ``path``) with limits ``profile`` and overrides applied."""
    path = Path(path) if path is not None else config.config_path("robot.toml")
    table = config.apply_overrides(config.read_toml(path), overrides)
    return robot_from_table(table, profile, source=str(path))
