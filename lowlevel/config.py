"""The lowlevel loop's configuration (``configs/lowlevel.toml``), frozen and validated.

Load with :func:`load_lowlevel_config` (``core.config.load`` with an optional
profile overlay and ``KEY=VALUE`` overrides). Units are SI throughout (m, s, N,
N/m, N·s/m, N·m/rad, N·m·s/rad); each field's comment in the TOML file says it
again.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Annotated, Any

import msgspec

from core import config as core_config

Positive = Annotated[float, msgspec.Meta(gt=0.0)]
NonNegative = Annotated[float, msgspec.Meta(ge=0.0)]
Vec3 = tuple[float, float, float]


class _Frozen(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Base: immutable, unknown keys rejected."""


class AttitudeConfig(_Frozen, frozen=True, forbid_unknown_fields=True):
    """Gains of ``u_body = −Kp Im(q_d* ⊗ q_a) − Kd (ω_a − ω_d)`` (paper Table I).

    ``kp_*`` in N·m per unit of ``Im(q)`` (≈ N·m per half-radian), ``kd_*`` in
    N·m·s/rad; roll/pitch act on body x and y, yaw on body z.
    """

    kp_roll_pitch: Positive = 120.0
    kd_roll_pitch: Positive = 4.0
    kp_yaw: Positive = 15.0
    kd_yaw: Positive = 1.0


class FootConfig(_Frozen, frozen=True, forbid_unknown_fields=True):
    """Foot compression regulation (see :mod:`lowlevel.foot`).

    ``target_compression`` ℓ* m pre-loaded in flight; ``kp`` N/m and ``kd`` N·s/m
    the PD on compression (the data sheet's 0.4 / 0.04 per mm); ``compress_time``
    s of the smooth ramp of the compression reference from its lift-off value to
    ℓ*; ``compress_delay`` s after lift-off before the ramp starts; ``release_delay``
    s after touchdown before the cable lets go; ``release_time`` s of the linear
    ramp of the cable force to zero (0: at once).
    """

    target_compression: Annotated[float, msgspec.Meta(ge=0.0, le=0.08)] = 0.03
    kp: NonNegative = 400.0
    kd: NonNegative = 40.0
    compress_time: Positive = 0.08
    compress_delay: NonNegative = 0.0
    release_delay: NonNegative = 0.0
    release_time: NonNegative = 0.0


class EstimatorConfig(_Frozen, frozen=True, forbid_unknown_fields=True):
    """State estimation (see :mod:`lowlevel.estimator`).

    ``gyro_bias_body`` rad/s subtracted from the gyro; ``contact_on`` /
    ``contact_off`` m: thresholds (with hysteresis, on > off) on the excess foot
    deflection (the part of ℓ the spring, damper and cable do not explain);
    ``contact_min_flight`` s after a lift-off before a new contact may be declared;
    ``foot_velocity_tau`` s: time constant of the low-pass on the differenced
    deflection; ``mocap_alpha`` / ``mocap_beta`` the position / velocity gains of
    the α-β filter on mocap (dimensionless, per sample); ``mocap_period`` s the
    nominal time between mocap samples (every backend stamps each sample with the
    time it was taken, :class:`~lowlevel.backends.base.MocapFix`); ``mocap_timeout`` s
    after which the position is flagged stale; ``stance_velocity_tau`` s the time constant pulling the velocity towards
    the leg kinematics in stance (0 disables it); ``history`` s of past estimates
    kept for latency compensation.
    """

    gyro_bias_body: Vec3 = (0.0, 0.0, 0.0)
    contact_on: Positive = 0.003
    contact_off: Positive = 0.001
    contact_min_flight: NonNegative = 0.03
    foot_velocity_tau: NonNegative = 0.002
    mocap_alpha: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.4
    mocap_beta: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.1
    mocap_period: Positive = 1.0 / 120.0
    # ≤ 0.5 s: the position is propagated without mocap meanwhile (≈ 1.2 m of free-fall error at
    # 0.5 s); beyond that the supervisor would let the robot track plans made from a guess.
    mocap_timeout: Annotated[float, msgspec.Meta(gt=0.0, le=0.5)] = 0.1
    stance_velocity_tau: NonNegative = 0.01
    history: Positive = 0.2

    def __post_init__(self) -> None:
        if self.contact_off >= self.contact_on:
            raise ValueError(
                f"contact_off ({self.contact_off} m) must be below contact_on ({self.contact_on} m): hysteresis"
            )


class LowlevelConfig(_Frozen, frozen=True, forbid_unknown_fields=True):
    """The lowlevel process: loop rate, publishing, plan handling, gains.

    ``rate_hz`` loop rate Hz; ``state_decimation`` loop cycles per published
    ``state`` (1000 / 5 = 200 Hz); ``plan_deadline`` s: the largest plan age
    (τ − plan.t) tracked, whatever the plan's own deadline; ``safe_timeout`` s in
    SAFE before disarming; ``overrun_factor``: a loop period above this many
    nominal periods counts as an overrun; ``stats_window`` periods kept for the
    loop statistics.
    """

    rate_hz: Annotated[float, msgspec.Meta(gt=0.0, le=5000.0)] = 1000.0
    state_decimation: Annotated[int, msgspec.Meta(ge=1)] = 5
    # ≤ 0.2 s: older, a plan starts from a state more than half a hop's flight away (a flight is
    # ≈ 0.3 s); the lowlevel would track a trajectory for a robot that is elsewhere.
    plan_deadline: Annotated[float, msgspec.Meta(gt=0.0, le=0.2)] = 0.03
    # ≤ 10 s: in SAFE the attitude hold has no position control and the robot drifts; ten
    # seconds is ample for a service restart, after that it must disarm.
    safe_timeout: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 1.0
    overrun_factor: Annotated[float, msgspec.Meta(gt=1.0)] = 1.5
    stats_window: Annotated[int, msgspec.Meta(ge=10)] = 5000
    attitude: AttitudeConfig = AttitudeConfig()
    foot: FootConfig = FootConfig()
    estimator: EstimatorConfig = EstimatorConfig()

    @property
    def dt(self) -> float:
        """Nominal loop period, s."""
        return 1.0 / self.rate_hz

    @property
    def state_rate_hz(self) -> float:
        """Rate of the published ``state``, Hz."""
        return self.rate_hz / self.state_decimation


class LowlevelFile(_Frozen, frozen=True, forbid_unknown_fields=True):
    """``configs/lowlevel.toml`` as written: one ``[lowlevel]`` table."""

    lowlevel: LowlevelConfig


def load_lowlevel_config(
    path: Path | str | None = None,
    *,
    overlay: Mapping[str, Any] | None = None,
    overrides: Iterable[str] = (),
) -> LowlevelConfig:
    """Load ``configs/lowlevel.toml`` (or ``path``), merging ``overlay`` then ``overrides``.

    Raises:
        ConfigError: the file is missing or invalid (the message names the key path).
    """
    path = Path(path) if path is not None else core_config.config_path("lowlevel.toml")
    return core_config.load(LowlevelFile, path, overlay=overlay, overrides=overrides).lowlevel
