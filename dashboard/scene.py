"""The 3D scene: the robot (and its ground-truth ghost) as primitives, the plan, the reference, the target.

Every node is created once; per frame only poses, points and visibility are
set. The robot's tree (see :mod:`dashboard.kinematics`)::

    /<root>                 torso pose in world (frame, no axes)
    /<root>/body            torso cylinder
    /<root>/wheel_i         wheel frame (placement, spin angle)
    /<root>/wheel_i/disc    the wheel, /<root>/wheel_i/mark a spoke that shows the spin
    /<root>/foot            foot frame at (0, 0, rest_offset_z + ℓ)
    /<root>/foot/leg, /ball, /contact (shown in stance)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import viser

from dashboard.kinematics import LinkPoses, RobotGeometry, polyline_segments

ROBOT_ROOT = "/robot"
GHOST_ROOT = "/truth"
TORSO_COLOR = (217, 115, 26)
WHEEL_COLOR = (51, 51, 64)
LEG_COLOR = (178, 178, 191)
FOOT_COLOR = (26, 26, 26)
CONTACT_COLOR = (230, 40, 40)
GHOST_COLOR = (120, 200, 255)
PLAN_COLOR = (0, 170, 255)
REFERENCE_COLOR = (40, 180, 80)
TARGET_COLOR = (230, 40, 160)
TOUCHDOWN_COLOR = (255, 160, 0)
#: Largest number of touchdown marks drawn.
MAX_TOUCHDOWNS = 8


class RobotVisual:
    """The robot's nodes under ``root``; ``opacity`` < 1 and one ``color`` for the ghost."""

    def __init__(
        self,
        scene: viser.SceneApi,
        geometry: RobotGeometry,
        root: str,
        *,
        opacity: float | None = None,
        color: tuple[int, int, int] | None = None,
        visible: bool = True,
    ) -> None:
        g = geometry

        def c(default: tuple[int, int, int]) -> tuple[int, int, int]:
            return default if color is None else color

        self.frame = scene.add_frame(root, show_axes=False, visible=visible)
        scene.add_cylinder(
            f"{root}/body",
            radius=g.torso_radius,
            height=2.0 * g.torso_half_height,
            color=c(TORSO_COLOR),
            opacity=opacity,
        )
        self.wheels: list[viser.FrameHandle] = []
        for i, placement in enumerate(g.wheels, start=1):
            wheel = scene.add_frame(
                f"{root}/wheel_{i}", show_axes=False, position=placement.position, wxyz=placement.quat_wxyz
            )
            scene.add_cylinder(
                f"{root}/wheel_{i}/disc",
                radius=g.wheel_radius,
                height=g.wheel_length,
                color=c(WHEEL_COLOR),
                opacity=opacity,
            )
            scene.add_box(
                f"{root}/wheel_{i}/mark",
                dimensions=(0.8 * g.wheel_radius, 0.01, g.wheel_length * 1.2),
                position=(0.4 * g.wheel_radius, 0.0, 0.0),
                color=c((240, 240, 240)),
                opacity=opacity,
            )
            self.wheels.append(wheel)
        self.foot = scene.add_frame(f"{root}/foot", show_axes=False, position=(0.0, 0.0, g.foot_rest_z))
        scene.add_cylinder(
            f"{root}/foot/leg",
            radius=g.leg_radius,
            height=g.leg_length,
            position=(0.0, 0.0, 0.5 * g.leg_length),
            color=c(LEG_COLOR),
            opacity=opacity,
        )
        scene.add_icosphere(f"{root}/foot/ball", radius=g.foot_radius, color=c(FOOT_COLOR), opacity=opacity)
        self.contact = scene.add_icosphere(
            f"{root}/foot/contact",
            radius=1.4 * g.foot_radius,
            color=CONTACT_COLOR,
            opacity=0.6 if opacity is None else opacity,
            visible=False,
        )
        self._contact_shown = False

    def update(self, poses: LinkPoses, contact: bool) -> None:
        """Set the link poses (a handful of small messages)."""
        self.frame.position = poses.torso_position
        self.frame.wxyz = poses.torso_quat_wxyz
        for wheel, q in zip(self.wheels, poses.wheel_quats_wxyz, strict=True):
            wheel.wxyz = q
        self.foot.position = poses.foot_position
        if contact != self._contact_shown:
            self.contact.visible = contact
            self._contact_shown = contact


class PlanVisual:
    """The MPC horizon: a line through the knots, the end pose, touchdown marks."""

    def __init__(self, scene: viser.SceneApi) -> None:
        self.line = scene.add_line_segments(
            "/plan/line",
            np.zeros((1, 2, 3), np.float32),
            PLAN_COLOR,
            thickness=3.0,
            thickness_units="screen",
            visible=False,
        )
        self.end = scene.add_frame("/plan/end", axes_length=0.12, axes_radius=0.006, visible=False)
        self.touchdowns = [
            scene.add_icosphere(f"/plan/touchdown_{i}", radius=0.025, color=TOUCHDOWN_COLOR, visible=False)
            for i in range(MAX_TOUCHDOWNS)
        ]

    def update(
        self,
        positions: np.ndarray,
        end_quat_wxyz: Sequence[float],
        touchdown_positions: Sequence[Sequence[float]],
    ) -> None:
        self.line.points = polyline_segments(positions)
        self.line.visible = True
        self.end.position = np.asarray(positions[-1], dtype=float)
        self.end.wxyz = np.asarray(end_quat_wxyz, dtype=float)
        self.end.visible = True
        for i, mark in enumerate(self.touchdowns):
            if i < len(touchdown_positions):
                mark.position = np.asarray(touchdown_positions[i], dtype=float)
                mark.visible = True
            elif mark.visible:
                mark.visible = False


class ReferenceVisual:
    """The reference trajectory on the floor, the reference now, and the target marker."""

    def __init__(self, scene: viser.SceneApi) -> None:
        self.line = scene.add_line_segments(
            "/reference/line",
            np.zeros((1, 2, 3), np.float32),
            REFERENCE_COLOR,
            thickness=3.0,
            thickness_units="screen",
            visible=False,
        )
        self.now = scene.add_icosphere("/reference/now", radius=0.03, color=REFERENCE_COLOR, visible=False)
        self.target = scene.add_cylinder(
            "/target", radius=0.06, height=0.004, color=TARGET_COLOR, position=(0.0, 0.0, 0.002), visible=False
        )

    def update(self, target_xy: Sequence[float], path_xy: np.ndarray | None, now_xy: Sequence[float] | None) -> None:
        self.target.position = (float(target_xy[0]), float(target_xy[1]), 0.002)
        self.target.visible = True
        if path_xy is not None and len(path_xy) >= 2:
            pts = np.column_stack((path_xy, np.full(len(path_xy), 0.006)))
            self.line.points = polyline_segments(pts)
            self.line.visible = True
        elif self.line.visible:
            self.line.visible = False
        if now_xy is not None:
            self.now.position = (float(now_xy[0]), float(now_xy[1]), 0.03)
            self.now.visible = True
        elif self.now.visible:
            self.now.visible = False


def add_floor(scene: viser.SceneApi) -> None:
    """The floor grid at z = 0 (1 m sections, 0.25 m cells)."""
    scene.add_grid(
        "/floor",
        width=10.0,
        height=10.0,
        plane="xy",
        cell_size=0.25,
        section_size=1.0,
        cell_color=(200, 200, 200),
        section_color=(140, 140, 150),
    )
