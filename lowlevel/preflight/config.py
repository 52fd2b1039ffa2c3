"""``configs/preflight.toml``: the bounds of every ``archer preflight`` check and the pulses' size."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Annotated

import msgspec

from core import config as core_config
from core.params import Robot
from lowlevel.preflight.errors import PreflightError

Positive = Annotated[float, msgspec.Meta(gt=0.0)]
Seconds = Annotated[float, msgspec.Meta(gt=0.0, le=10.0)]
Range = tuple[float, float]


class PreflightConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Bounds and pulse sizes (units in the names; ``configs/preflight.toml`` documents each)."""

    rest_s: Seconds = 1.0
    heartbeat_window_s: Seconds = 0.6
    heartbeat_tolerance: Annotated[float, msgspec.Meta(gt=0.0, lt=1.0)] = 0.3
    supply_v: Range = (40.0, 56.0)
    imu_rate_hz: Range = (600.0, 1000.0)
    gravity_max_deg: Annotated[float, msgspec.Meta(gt=0.0, le=45.0)] = 5.0
    gyro_bias_max_rad_s: Positive = 0.02
    settle_s: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 0.3
    wheel_torque_nm: Positive = 0.3
    wheel_pulse_s: Annotated[float, msgspec.Meta(gt=0.0, le=0.5)] = 0.04
    wheel_gap_s: Annotated[float, msgspec.Meta(ge=0.0, le=5.0)] = 0.3
    wheel_min_rate_rad_s: Positive = 0.05
    wheel_min_cosine: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.8
    foot_force_n: Positive = 60.0
    foot_pull_s: Annotated[float, msgspec.Meta(gt=0.0, le=2.0)] = 0.2
    foot_min_deflection_m: Positive = 0.002
    estop_bound_s: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.05
    mocap_rate_hz: Positive = 60.0
    mocap_latency_max_s: Positive = 0.05
    mocap_box_m: tuple[tuple[float, float, float], tuple[float, float, float]] = ((-3.0, -3.0, 0.2), (3.0, 3.0, 2.0))
    max_age_s: Annotated[float, msgspec.Meta(gt=0.0, le=86400.0)] = 3600.0

    def __post_init__(self) -> None:
        for name in ("supply_v", "imu_rate_hz"):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo < hi:
                raise ValueError(f"preflight.{name} must be [low, high] with 0 ≤ low < high, got [{lo}, {hi}]")
        lo3, hi3 = self.mocap_box_m
        if not all(a < b for a, b in zip(lo3, hi3, strict=True)):
            raise ValueError(
                f"preflight.mocap_box_m must be [[min x, y, z], [max x, y, z]] with min < max, got {lo3}, {hi3}"
            )

    def check_against(self, robot: Robot) -> None:
        """The pulses within the robot's limits: :class:`PreflightError` naming the key otherwise."""
        if self.wheel_torque_nm > robot.limits.wheel_torque_max:
            raise PreflightError(
                f"preflight.wheel_torque_nm {self.wheel_torque_nm:g} N·m exceeds the {robot.profile!r} limits' "
                f"wheel_torque_max {robot.limits.wheel_torque_max:g} N·m: lower it in configs/preflight.toml"
            )
        if self.foot_force_n > robot.foot.cable_force_max:
            raise PreflightError(
                f"preflight.foot_force_n {self.foot_force_n:g} N exceeds the foot's cable_force_max "
                f"{robot.foot.cable_force_max:g} N: lower it in configs/preflight.toml"
            )


class PreflightFile(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """``configs/preflight.toml`` as written: one ``[preflight]`` table."""

    preflight: PreflightConfig = PreflightConfig()


def load_preflight_config(path: Path | str | None = None, *, overrides: Iterable[str] = ()) -> PreflightConfig:
    """``configs/preflight.toml`` (or ``path``) with ``preflight.KEY=VALUE`` overrides; ConfigError naming the key."""
    path = Path(path) if path is not None else core_config.config_path("preflight.toml")
    return core_config.load(PreflightFile, path, overrides=overrides).preflight
