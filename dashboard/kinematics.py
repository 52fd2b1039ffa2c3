"""What the dashboard draws, as pure functions: link poses of the robot, picking on the floor, plan features.

The robot's tree is the one :mod:`core.modelgen` generates (and the URDF
describes): the torso at the state's pose; ``wheel_i`` at its placement in the
torso, rotated by the minimal rotation taking torso ``z`` onto its spin axis,
then by its angle about that (local ``z``) axis; the foot at ``(0, 0,
rest_offset_z + ℓ)`` in the torso (ℓ compression positive, foot moving up).
Three quaternion products and a few additions per state: no per-frame FK.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core import modelgen
from core.messages import Plan
from core.params import Robot
from core.so3 import matrix_to_quat_wxyz, quat_mul_wxyz

FloatArray = NDArray[np.float64]

#: Rays closer than this to parallel with the floor never hit it.
RAY_PARALLEL_EPS = 1e-9


@dataclass(frozen=True)
class WheelPlacement:
    """A wheel in the torso frame: centre ``position`` and the quaternion of its zero-angle frame."""

    position: tuple[float, float, float]
    quat_wxyz: FloatArray


@dataclass(frozen=True)
class RobotGeometry:
    """The link placements and visual sizes of a robot, from its parameters (built once)."""

    wheels: tuple[WheelPlacement, ...]
    foot_rest_z: float
    torso_radius: float
    torso_half_height: float
    foot_radius: float
    leg_length: float
    wheel_radius: float
    wheel_length: float
    leg_radius: float
    wheel_torque_max: float
    wheel_speed_max: float

    @classmethod
    def from_robot(cls, robot: Robot) -> RobotGeometry:
        wheels = tuple(
            WheelPlacement(
                position=(float(p[0]), float(p[1]), float(p[2])),
                quat_wxyz=matrix_to_quat_wxyz(modelgen.wheel_frame_rotation(np.asarray(a, dtype=float))),
            )
            for p, a in zip(robot.wheels.positions, robot.wheels.axes, strict=True)
        )
        return cls(
            wheels=wheels,
            foot_rest_z=robot.foot.rest_offset_z,
            torso_radius=robot.torso.collision_radius,
            torso_half_height=robot.torso.collision_half_height,
            foot_radius=robot.foot.contact_radius,
            leg_length=-robot.foot.rest_offset_z - robot.torso.collision_half_height,
            wheel_radius=modelgen._WHEEL_VISUAL_RADIUS,
            wheel_length=modelgen._WHEEL_VISUAL_LENGTH,
            leg_radius=modelgen._LEG_VISUAL_RADIUS,
            wheel_torque_max=robot.limits.wheel_torque_max,
            wheel_speed_max=robot.limits.wheel_speed_max,
        )


@dataclass(frozen=True)
class LinkPoses:
    """Poses to set on the scene frames: torso in world, wheels and foot in the torso frame."""

    torso_position: tuple[float, float, float]
    torso_quat_wxyz: tuple[float, float, float, float]
    wheel_quats_wxyz: tuple[tuple[float, float, float, float], ...]
    foot_position: tuple[float, float, float]


def _spin_z(angle: float) -> FloatArray:
    return np.array([math.cos(0.5 * angle), 0.0, 0.0, math.sin(0.5 * angle)])


def link_poses(
    geometry: RobotGeometry,
    position: Sequence[float],
    quat_wxyz: Sequence[float],
    wheel_angles: Sequence[float],
    foot_deflection: float,
) -> LinkPoses:
    """The poses of every link for one state (a :class:`~core.messages.State` or ``Truth``'s fields)."""
    wheel_quats = []
    for placement, angle in zip(geometry.wheels, wheel_angles, strict=True):
        q = quat_mul_wxyz(placement.quat_wxyz, _spin_z(float(angle)))
        wheel_quats.append((float(q[0]), float(q[1]), float(q[2]), float(q[3])))
    w, x, y, z = (float(v) for v in quat_wxyz)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return LinkPoses(
        torso_position=(float(position[0]), float(position[1]), float(position[2])),
        torso_quat_wxyz=(w / n, x / n, y / n, z / n),
        wheel_quats_wxyz=tuple(wheel_quats),
        foot_position=(0.0, 0.0, geometry.foot_rest_z + float(foot_deflection)),
    )


def ray_ground_point(
    origin: Sequence[float], direction: Sequence[float], ground_z: float = 0.0
) -> tuple[float, float] | None:
    """Where a ray ``origin + s·direction`` (s > 0) meets the plane ``z = ground_z``; None if it never does."""
    oz, dz = float(origin[2]), float(direction[2])
    if abs(dz) < RAY_PARALLEL_EPS:
        return None
    s = (ground_z - oz) / dz
    if not (s > 0.0 and math.isfinite(s)):
        return None
    x = float(origin[0]) + s * float(direction[0])
    y = float(origin[1]) + s * float(direction[1])
    if not (math.isfinite(x) and math.isfinite(y)):
        return None
    return x, y


def touchdown_indices(modes: Sequence[str]) -> list[int]:
    """Knots where the plan's mode switches flight → ground (the predicted touchdowns)."""
    return [i for i in range(1, len(modes)) if modes[i - 1] == "flight" and modes[i] == "ground"]


def polyline_segments(points: NDArray[np.floating]) -> NDArray[np.float32]:
    """Line segments (n−1, 2, 3) joining consecutive rows of ``points`` (n, 3), float32 for the wire."""
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    if p.shape[0] == 0:
        p = np.zeros((1, 3), dtype=np.float32)
    if p.shape[0] == 1:
        p = np.repeat(p, 2, axis=0)
    return np.stack((p[:-1], p[1:]), axis=1)


def plan_position_at(plan: Plan, t: float) -> tuple[float, float, float] | None:
    """The plan's position interpolated at robot time ``t``; None outside the plan's time span."""
    times = plan.times
    if not times[0] <= t <= times[-1]:
        return None
    i = int(np.searchsorted(np.asarray(times), t, side="right")) - 1
    i = min(max(i, 0), len(times) - 2)
    s = (t - times[i]) / (times[i + 1] - times[i])
    a, b = plan.positions[i], plan.positions[i + 1]
    return (a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]), a[2] + s * (b[2] - a[2]))
