"""Sensor models of the twin: IMU, motion capture, wheel encoders, foot encoder.

Pure numpy (seeded :class:`numpy.random.Generator`), fed with the twin's true
state once per physics step:

- **IMU** (VN-100): orientation ``q_meas = q_true ⊗ exp(n_q)`` with
  ``n_q ~ N(0, σ_q² I)`` rad (a small body-frame rotation), wxyz, normalized;
  rate ``ω_meas = ω_body + b + n_g`` rad/s, ``n_g ~ N(0, σ_g² I)`` white, ``b`` a
  constant bias drawn once per seed from ``N(0, σ_b² I)``.
- **Mocap** (OptiTrack): the marker site ``p_marker = p + R(q) r_marker`` (world,
  m) sampled at ``mocap_rate_hz`` (at the first physics step at or after each
  sample instant), plus ``N(0, σ_m² I)`` m noise, delivered through a delay line
  ``mocap_latency`` s later. A reading carries the sample and the time it was
  taken (``mocap_t``) on the step it is delivered, ``None`` otherwise (stale).
- **Wheel encoders**: ``θ_meas = Δθ · round(θ / Δθ)``, ``Δθ = 2π / counts_per_rev``;
  speeds either from the difference of consecutive quantized angles
  (``(θ_meas,k − θ_meas,k−1) / dt``, ``"difference"``; the drive's report on the
  first step after a reset) or the drive's velocity report quantized to one
  count per second (``"drive"``).
- **Foot encoder**: ``ℓ_meas = Δℓ · round(ℓ / Δℓ)``, ``Δℓ = 1 mm / counts_per_mm``.

Quantization can be switched off (``quantize = false``) for idealized runs.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Annotated, Literal

import msgspec
import numpy as np
import numpy.typing as npt

from core.params import Robot
from core.so3 import quat_exp_wxyz, quat_mul_wxyz, quat_normalize_wxyz, quat_rotate_wxyz
from sim.errors import TwinError

FloatArray = npt.NDArray[np.float64]
NonNegative = Annotated[float, msgspec.Meta(ge=0.0)]

#: Ways a wheel speed is measured: encoder difference or the drive's own velocity.
WheelSpeedSource = Literal["difference", "drive"]


class SensorConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Sensor noise, latency and sampling. The defaults are ideal: no noise, no latency.

    Units: ``imu_gyro_noise`` / ``imu_gyro_bias`` rad/s (standard deviations of the
    white noise and of the constant bias draw), ``imu_quat_noise`` rad (std of the
    orientation error per axis), ``mocap_noise`` m (std per axis), ``mocap_latency``
    s, ``mocap_rate_hz`` Hz. ``quantize`` applies the encoders' resolution.
    """

    imu_gyro_noise: NonNegative = 0.0
    imu_gyro_bias: NonNegative = 0.0
    imu_quat_noise: NonNegative = 0.0
    mocap_noise: NonNegative = 0.0
    mocap_latency: NonNegative = 0.0
    mocap_rate_hz: Annotated[float, msgspec.Meta(gt=0.0)] = 120.0
    wheel_speed_source: WheelSpeedSource = "difference"
    quantize: bool = True


@dataclass(frozen=True, slots=True)
class SensorReading:
    """What the robot's sensors report at robot time ``t`` (s).

    ``imu_quat_wxyz`` torso orientation (body → world, wxyz); ``imu_gyro_body``
    rad/s body frame; ``mocap_position`` marker position world m, or ``None`` when
    no new sample arrived on this step; ``mocap_t`` the time (s) that sample was
    taken (``None`` with it); ``wheel_angles`` rad and ``wheel_speeds`` rad/s
    (relative to the torso, wheel_1..3); ``foot_deflection`` ℓ m (compression
    positive).
    """

    t: float
    imu_quat_wxyz: FloatArray
    imu_gyro_body: FloatArray
    mocap_position: FloatArray | None
    mocap_t: float | None
    wheel_angles: FloatArray
    wheel_speeds: FloatArray
    foot_deflection: float

    @property
    def mocap_fresh(self) -> bool:
        """True when this reading delivers a new mocap sample."""
        return self.mocap_position is not None


def quantize(value: FloatArray | float, step: float) -> FloatArray:
    """``step · round(value / step)``: the reading of an encoder of resolution ``step``."""
    return step * np.rint(np.asarray(value, dtype=np.float64) / step)  # np.round(x) is np.rint(x), half to even


def quantize_float(value: float, step: float) -> float:
    """:func:`quantize` of one finite float in Python floats (same bits: ``round`` is half to even and
    exact, ``copysign`` keeps the sign ``np.rint`` gives a zero); NumPy's for a non-finite one."""
    scaled = value / step
    if not math.isfinite(scaled):
        return float(quantize(value, step))
    return step * math.copysign(float(round(scaled)), scaled)


def quantize_vector(values: FloatArray, step: float) -> FloatArray:
    """:func:`quantize` of a 1-D float array, per element by :func:`quantize_float` (same bits)."""
    return np.array([quantize_float(v, step) for v in values.tolist()], dtype=np.float64)


class SensorModel:
    """The sensors of one robot: call :meth:`measure` once per physics step of ``dt`` s."""

    def __init__(self, robot: Robot, config: SensorConfig, *, dt: float, seed: int = 0) -> None:
        if not (dt > 0.0 and math.isfinite(dt)):
            raise TwinError(f"SensorModel: dt must be a positive time step in s, got {dt!r}")
        self.config = config
        self.dt = dt
        self.seed = seed
        self.marker_offset_body = np.asarray(robot.sensors.mocap_marker_offset, dtype=np.float64)
        self.wheel_step_rad = 2.0 * math.pi / robot.actuators.wheel_encoder_counts_per_rev
        self.foot_step_m = 1e-3 / robot.foot.encoder_counts_per_mm
        self._rng = np.random.default_rng(seed)
        self.gyro_bias_body = np.zeros(3)
        self._mocap_queue: deque[tuple[float, FloatArray]] = deque()
        self._next_mocap_t = 0.0
        self._prev_wheel_angles: FloatArray | None = None
        self.reset()

    def reset(self) -> None:
        """Restart the noise stream from the seed, redraw the bias, empty the mocap delay line."""
        self._rng = np.random.default_rng(self.seed)
        self.gyro_bias_body = self._rng.normal(0.0, 1.0, 3) * self.config.imu_gyro_bias
        self._mocap_queue.clear()
        self._next_mocap_t = -math.inf
        self._prev_wheel_angles = None

    def marker_position(self, position: FloatArray, quat_wxyz: FloatArray) -> FloatArray:
        """World position (m) of the mocap marker: ``p + R(q) r_marker``."""
        return np.asarray(position, dtype=np.float64) + quat_rotate_wxyz(quat_wxyz, self.marker_offset_body)

    def measure(
        self,
        t: float,
        position: FloatArray,
        quat_wxyz: FloatArray,
        angular_velocity_body: FloatArray,
        wheel_angles: FloatArray,
        wheel_speeds: FloatArray,
        foot_deflection: float,
    ) -> SensorReading:
        """The reading at time ``t`` (s) of the true state given (world m, wxyz, body rad/s, rad, rad/s, m)."""
        cfg = self.config
        q_meas = np.asarray(quat_wxyz, dtype=np.float64)
        if cfg.imu_quat_noise > 0.0:
            q_meas = quat_mul_wxyz(q_meas, quat_exp_wxyz(self._rng.normal(0.0, cfg.imu_quat_noise, 3)))
        q_meas = quat_normalize_wxyz(q_meas)
        gyro = np.asarray(angular_velocity_body, dtype=np.float64) + self.gyro_bias_body
        if cfg.imu_gyro_noise > 0.0:
            gyro = gyro + self._rng.normal(0.0, cfg.imu_gyro_noise, 3)

        if t >= self._next_mocap_t - 1e-9:
            sample = self.marker_position(position, quat_wxyz)
            if cfg.mocap_noise > 0.0:
                sample = sample + self._rng.normal(0.0, cfg.mocap_noise, 3)
            self._mocap_queue.append((t, sample))
            period = 1.0 / cfg.mocap_rate_hz
            base = t if self._next_mocap_t == -math.inf else self._next_mocap_t
            self._next_mocap_t = base + period
        mocap_position: FloatArray | None = None
        mocap_t: float | None = None
        while self._mocap_queue and self._mocap_queue[0][0] + cfg.mocap_latency <= t + 1e-9:
            mocap_t, mocap_position = self._mocap_queue.popleft()

        angles = np.asarray(wheel_angles, dtype=np.float64)
        if cfg.quantize:
            angles = quantize_vector(angles, self.wheel_step_rad)
        if cfg.wheel_speed_source == "difference" and self._prev_wheel_angles is not None:
            speeds = (angles - self._prev_wheel_angles) / self.dt
        else:
            speeds = np.asarray(wheel_speeds, dtype=np.float64)
            if cfg.quantize:
                speeds = quantize_vector(speeds, self.wheel_step_rad)
        self._prev_wheel_angles = angles
        foot = float(foot_deflection)
        deflection = quantize_float(foot, self.foot_step_m) if cfg.quantize else foot
        return SensorReading(
            t=float(t),
            imu_quat_wxyz=q_meas,
            imu_gyro_body=gyro,
            mocap_position=mocap_position,
            mocap_t=mocap_t,
            wheel_angles=angles,
            wheel_speeds=speeds,
            foot_deflection=deflection,
        )
