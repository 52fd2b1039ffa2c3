r"""The attitude law of the paper (Sect. III-C) and the wheel-torque limits.

Body torque on the torso (N·m, body frame):

    u_body = −Kp e − Kd (ω_a − ω_d),    e = σ Im(q_d* ⊗ q_a),   σ = sign(Re(q_d* ⊗ q_a))

with ``Kp = diag(kp_rp, kp_rp, kp_yaw)``, ``Kd = diag(kd_rp, kd_rp, kd_yaw)``,
quaternions wxyz (body → world), ``ω`` body rad/s. For ``q_d* ⊗ q_a = exp(φ)``,
``e = sin(|φ|/2) φ/|φ|`` ≈ φ/2: a restoring torque about the error axis. The
sign ``σ`` picks the hemisphere of the error quaternion so the torso is always
turned the short way (without it ``q`` and ``−q``, the same attitude, would get
opposite torques).

Body torque → wheel torques: wheel i's motor torque ``τ_i`` acts on the wheel
about its spin axis ``a_i`` and on the torso as ``−τ_i a_i``, so the torso gets
``−A τ`` (``A`` = ``robot.wheels.axes_matrix``, orthonormal columns ``a_i``).
Asking ``−A τ = u_body`` gives

    τ = −Aᵀ u_body.

(The reference simulator used ``+Aᵀ``, which turns the PD into positive feedback;
``tests/test_attitude_twin.py`` proves the sign in the MuJoCo twin.) The plan's
feed-forward ``u_ff`` is already in wheel torques and is added to ``τ``.

Limits, applied in this order:

1. **saturation keeping direction**: ``τ ← s τ`` with
   ``s = min(1, τ_max / max_i |τ_i|)``, so no wheel exceeds ``τ_max`` and the
   body torque keeps its direction (only its magnitude shrinks — a per-wheel clamp
   would rotate the torque and couple the axes);
2. **wheel-speed limit**: a wheel at or beyond ``ω_max`` (rad/s, relative to the
   torso) gets no torque that would spin it faster (``τ_i θ̇_i > 0`` → 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from lowlevel.config import AttitudeConfig

FloatArray = npt.NDArray[np.float64]


def body_torque_to_wheel_torques(u_body: FloatArray, axes_matrix: FloatArray) -> FloatArray:
    """Wheel torques (N·m) producing the torso body torque ``u_body`` (N·m): ``τ = −Aᵀ u_body``."""
    return -(np.asarray(axes_matrix).T @ np.asarray(u_body, dtype=np.float64))


def wheel_torques_to_body_torque(wheel_torques_nm: FloatArray, axes_matrix: FloatArray) -> FloatArray:
    """Torso body torque (N·m) of wheel torques ``τ`` (N·m): ``u_body = −A τ``."""
    return -(np.asarray(axes_matrix) @ np.asarray(wheel_torques_nm, dtype=np.float64))


def saturate_keep_direction(wheel_torques_nm: FloatArray, torque_max_nm: float) -> tuple[FloatArray, bool]:
    """Scale ``τ`` by ``min(1, τ_max / max|τ_i|)``; returns the torques and whether they were scaled."""
    tau = np.asarray(wheel_torques_nm, dtype=np.float64)
    values = tau.reshape(-1).tolist()  # in floats: the max of the same |τ_i|, NaN propagated as np.max does
    peak = max(map(abs, values))
    if math.isnan(peak) or any(map(math.isnan, values)):
        peak = math.nan
    if peak <= torque_max_nm:
        return tau.copy(), False
    return tau * (torque_max_nm / peak), True


def limit_wheel_speed(
    wheel_torques_nm: FloatArray, wheel_speeds_rad_s: FloatArray, speed_max_rad_s: float
) -> tuple[FloatArray, bool]:
    """Zero every torque that would accelerate a wheel already at or beyond ``speed_max`` (rad/s)."""
    tau = np.asarray(wheel_torques_nm, dtype=np.float64)
    speeds = np.asarray(wheel_speeds_rad_s, dtype=np.float64)
    if tau.shape == speeds.shape == (3,):  # per wheel in floats: the comparisons below, without array temporaries
        if not any(
            abs(w) >= speed_max_rad_s and u * w > 0.0 for u, w in zip(tau.tolist(), speeds.tolist(), strict=True)
        ):
            return tau.copy(), False
    over = (np.abs(speeds) >= speed_max_rad_s) & (tau * speeds > 0.0)
    if not over.any():
        return tau.copy(), False
    return np.where(over, 0.0, tau), True


@dataclass(frozen=True, slots=True)
class WheelCommand:
    """Limited wheel torques (N·m) and which limits acted."""

    wheel_torques_nm: FloatArray
    body_torque_nm: FloatArray
    saturated: bool
    speed_limited: bool


class AttitudeController:
    """The quaternion PD plus feed-forward, mapped to the wheels and limited.

    ``axes_matrix`` 3×3 wheel spin axes as columns (torso frame); ``torque_max``
    N·m per wheel; ``speed_max`` rad/s per wheel.
    """

    def __init__(self, gains: AttitudeConfig, axes_matrix: FloatArray, torque_max: float, speed_max: float) -> None:
        self.kp = np.array([gains.kp_roll_pitch, gains.kp_roll_pitch, gains.kp_yaw])
        self.kd = np.array([gains.kd_roll_pitch, gains.kd_roll_pitch, gains.kd_yaw])
        self._kp: tuple[float, ...] = tuple(self.kp.tolist())
        self._kd: tuple[float, ...] = tuple(self.kd.tolist())
        self.axes_matrix = np.asarray(axes_matrix, dtype=np.float64)
        self.torque_max = float(torque_max)
        self.speed_max = float(speed_max)

    def body_torque(
        self,
        quat_desired_wxyz: FloatArray,
        angular_velocity_desired_body: FloatArray,
        quat_actual_wxyz: FloatArray,
        angular_velocity_actual_body: FloatArray,
    ) -> FloatArray:
        """``u_body = −Kp e − Kd (ω_a − ω_d)`` N·m, body frame, with ``e = σ Im(q_d* ⊗ q_a)``
        (dimensionless, body frame of ``q_a``; ``σ`` makes ``Re ≥ 0``: the short way). Per component in
        floats, the products in the order of :func:`core.so3.quat_mul_wxyz` of
        :func:`core.so3.quat_conj_wxyz` (so their bits), without a dozen 3- and 4-element arrays."""
        dw, dx, dy, dz = np.asarray(quat_desired_wxyz, dtype=np.float64).tolist()
        pw, px, py, pz = dw, -dx, -dy, -dz
        qw, qx, qy, qz = np.asarray(quat_actual_wxyz, dtype=np.float64).tolist()
        ew = pw * qw - px * qx - py * qy - pz * qz
        sign = -1.0 if ew < 0.0 else 1.0
        error = (
            sign * (pw * qx + px * qw + py * qz - pz * qy),
            sign * (pw * qy - px * qz + py * qw + pz * qx),
            sign * (pw * qz + px * qy - py * qx + pz * qw),
        )
        actual = np.asarray(angular_velocity_actual_body).tolist()
        desired = np.asarray(angular_velocity_desired_body).tolist()
        return np.array(
            [
                -kp * e - kd * (a - d)
                for kp, kd, e, a, d in zip(self._kp, self._kd, error, actual, desired, strict=True)
            ],
            dtype=np.float64,
        )

    def command(
        self,
        quat_desired_wxyz: FloatArray,
        angular_velocity_desired_body: FloatArray,
        quat_actual_wxyz: FloatArray,
        angular_velocity_actual_body: FloatArray,
        wheel_speeds_rad_s: FloatArray,
        feedforward_wheel_torques_nm: FloatArray | None = None,
    ) -> WheelCommand:
        """``τ = sat(−Aᵀ u_body + u_ff)`` then the wheel-speed limit."""
        u_body = self.body_torque(
            quat_desired_wxyz, angular_velocity_desired_body, quat_actual_wxyz, angular_velocity_actual_body
        )
        tau = body_torque_to_wheel_torques(u_body, self.axes_matrix)
        if feedforward_wheel_torques_nm is not None:
            tau = tau + np.asarray(feedforward_wheel_torques_nm, dtype=np.float64)
        tau, saturated = saturate_keep_direction(tau, self.torque_max)
        tau, speed_limited = limit_wheel_speed(tau, wheel_speeds_rad_s, self.speed_max)
        return WheelCommand(
            wheel_torques_nm=tau,
            body_torque_nm=wheel_torques_to_body_torque(tau, self.axes_matrix),
            saturated=saturated,
            speed_limited=speed_limited,
        )
