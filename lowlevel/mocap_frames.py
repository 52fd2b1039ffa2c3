r"""Pure frame transforms of the mocap bridge: mocap world → archer world, rigid body → torso.

Frames: M the mocap system's world, W archer's world (z up), B the rigid body as the system
defines it, T the torso. Quaternions w, x, y, z (Hamilton, ``q_XY`` maps Y → X).

- **Alignment** ``R_WM = R_z(ψ) R_up``: ``R_up`` is the identity for a Z-up system and
  ``R_x(+90°)`` for a Y-up one (``(x, y, z)_M → (x, −z, y)_W``: the mocap +y becomes up, the
  frame stays right-handed); ``ψ`` the yaw offset about W's z. Positions:
  ``p_W = R_WM p_M + o`` with ``o`` the mocap origin in W.
- **Body → torso** ``R_BT``: the identity when the body's axes are the torso's; ``R_WMᵀ`` when
  they are the mocap world's axes taken with the robot upright and facing W's +x (then the body
  reads the identity exactly when the torso is level and facing +x), so ``R_WT = R_WM R_MB R_BT``.
- **Torso origin** from the body's pivot ``r`` (torso frame, m): ``p_T = p_W − R_WT r``.
- **Wire point**: the lowlevel's ``mocap`` key carries the marker point of ``robot.toml``
  (``sensors.mocap_marker_offset`` m, torso frame) in W, ``p_T + R_WT r_marker``; it converts
  back to the torso origin itself (:mod:`lowlevel.estimator`).
- **Gravity disagreement** between two orientations: the angle between the world's up as each
  sees it in the body, ``∠(R_aᵀ e_z, R_bᵀ e_z)`` rad: yaw-free (an IMU's heading is arbitrary),
  what an accelerometer at rest measures. **Tilt** of one orientation: ``∠(R e_z, e_z)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from core.so3 import quat_conj_wxyz, quat_mul_wxyz, quat_normalize_wxyz, quat_rotate_wxyz

FloatArray = npt.NDArray[np.float64]

_E_Z = np.array([0.0, 0.0, 1.0])


def axis_angle_quat_wxyz(axis: Sequence[float], angle_rad: float) -> FloatArray:
    """The rotation by ``angle_rad`` about the unit ``axis``."""
    a = np.asarray(axis, dtype=np.float64)
    half = 0.5 * angle_rad
    return np.concatenate(([math.cos(half)], math.sin(half) * a / np.linalg.norm(a)))


def up_axis_quat_wxyz(up_axis: str) -> FloatArray:
    """``R_up`` as a quaternion: identity for "z", ``R_x(+90°)`` for "y"."""
    if up_axis == "z":
        return np.array([1.0, 0.0, 0.0, 0.0])
    if up_axis == "y":
        return axis_angle_quat_wxyz((1.0, 0.0, 0.0), math.pi / 2.0)
    raise ValueError(f"up_axis {up_axis!r}: expected 'z' or 'y'")


def tilt_rad(quat_wxyz: FloatArray) -> float:
    """Angle between the body's z axis and the world's up, rad in [0, π]."""
    z_world = quat_rotate_wxyz(quat_normalize_wxyz(np.asarray(quat_wxyz, dtype=np.float64)), _E_Z)
    return math.acos(max(-1.0, min(1.0, float(z_world[2]))))


def gravity_disagreement_rad(quat_a_wxyz: FloatArray, quat_b_wxyz: FloatArray) -> float:
    """``∠(R_aᵀ e_z, R_bᵀ e_z)`` rad in [0, π]: how far apart the two orientations put the up direction
    in the body (independent of a yaw of either about the world's z)."""
    up_a = quat_rotate_wxyz(quat_conj_wxyz(quat_normalize_wxyz(np.asarray(quat_a_wxyz, dtype=np.float64))), _E_Z)
    up_b = quat_rotate_wxyz(quat_conj_wxyz(quat_normalize_wxyz(np.asarray(quat_b_wxyz, dtype=np.float64))), _E_Z)
    return math.acos(max(-1.0, min(1.0, float(np.dot(up_a, up_b)))))


def heading_rad(quat_wxyz: FloatArray) -> float:
    """Yaw of the body's x axis projected on the world's horizontal plane, rad in (−π, π]."""
    x_world = quat_rotate_wxyz(np.asarray(quat_wxyz, dtype=np.float64), np.array([1.0, 0.0, 0.0]))
    return math.atan2(float(x_world[1]), float(x_world[0]))


@dataclass(frozen=True)
class FrameAlignment:
    """The transform of one configuration (see the module docstring); build with :meth:`create`.

    ``q_wm`` ``R_WM``; ``origin_m`` ``o`` (W, m); ``q_bt`` ``R_BT``; ``pivot_torso_m`` ``r`` (T, m).
    """

    q_wm: FloatArray
    origin_m: FloatArray
    q_bt: FloatArray
    pivot_torso_m: FloatArray

    @classmethod
    def create(
        cls,
        *,
        up_axis: str = "z",
        yaw_offset_deg: float = 0.0,
        origin_offset_m: Sequence[float] = (0.0, 0.0, 0.0),
        body_axes: str = "torso",
        pivot_offset_torso_m: Sequence[float] = (0.0, 0.0, 0.0),
    ) -> FrameAlignment:
        q_yaw = axis_angle_quat_wxyz((0.0, 0.0, 1.0), math.radians(yaw_offset_deg))
        q_wm = quat_mul_wxyz(q_yaw, up_axis_quat_wxyz(up_axis))
        if body_axes == "torso":
            q_bt = np.array([1.0, 0.0, 0.0, 0.0])
        elif body_axes == "mocap_world":
            q_bt = quat_conj_wxyz(q_wm)
        else:
            raise ValueError(f"body_axes {body_axes!r}: expected 'torso' or 'mocap_world'")
        return cls(
            q_wm=q_wm,
            origin_m=np.asarray(origin_offset_m, dtype=np.float64),
            q_bt=q_bt,
            pivot_torso_m=np.asarray(pivot_offset_torso_m, dtype=np.float64),
        )

    def torso_pose(self, position_mocap_m: FloatArray, quat_mocap_wxyz: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The body's pivot position (M, m) and orientation ``q_MB`` → the torso origin (W, m) and ``q_WT``."""
        q_wt = quat_normalize_wxyz(
            quat_mul_wxyz(quat_mul_wxyz(self.q_wm, np.asarray(quat_mocap_wxyz, dtype=np.float64)), self.q_bt)
        )
        pivot_world = quat_rotate_wxyz(self.q_wm, np.asarray(position_mocap_m, dtype=np.float64)) + self.origin_m
        return pivot_world - quat_rotate_wxyz(q_wt, self.pivot_torso_m), q_wt

    def mocap_pose(self, position_torso_m: FloatArray, quat_torso_wxyz: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The inverse of :meth:`torso_pose`: what the system reports for a torso pose in W."""
        q_wt = np.asarray(quat_torso_wxyz, dtype=np.float64)
        q_mb = quat_mul_wxyz(quat_mul_wxyz(quat_conj_wxyz(self.q_wm), q_wt), quat_conj_wxyz(self.q_bt))
        pivot_world = np.asarray(position_torso_m, dtype=np.float64) + quat_rotate_wxyz(q_wt, self.pivot_torso_m)
        return quat_rotate_wxyz(quat_conj_wxyz(self.q_wm), pivot_world - self.origin_m), q_mb


def marker_point(
    position_torso_m: FloatArray, quat_torso_wxyz: FloatArray, marker_offset_torso_m: FloatArray
) -> FloatArray:
    """The wire's marker point ``p_T + R_WT r_marker`` (W, m)."""
    return np.asarray(position_torso_m, dtype=np.float64) + quat_rotate_wxyz(
        np.asarray(quat_torso_wxyz, dtype=np.float64), np.asarray(marker_offset_torso_m, dtype=np.float64)
    )
