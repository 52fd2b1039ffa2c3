"""References the MPC tracks: per-node target positions, velocities and orientations.

A reference is anything with ``sample(times) -> (positions, velocities,
quats_wxyz)``: ``times`` (n,) absolute robot times (s); positions (n, 3) world
(m), velocities (n, 3) world (m/s), orientations (n, 4) torso → world (w, x, y, z).
The z components are targets like the others, but the MPC weighs them with the
separate (default zero) vertical weights: the hop height is not the wheels' to
control.

Target body angular velocities are not sampled: the MPC derives them from
consecutive orientations (``ω_k = log(q_k⁻¹ ⊗ q_{k+1}) / Δt``).

A reference may also watch the measured states (:meth:`SetpointReference.observe`): a
flip setpoint turns at the robot's lift-off (:class:`core.trajectory.FlipTimer`), not at a
clock time, so its reference must see every state it is planned from. That timer is the
flip's one owner: every plan carries its phase and next trigger
(:meth:`SetpointReference.plan_fields`), which the lowlevel fires on its own contact edges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from core import messages, so3, trajectory
from service.schedule import StateLike


class ReferenceLike(Protocol):
    """A target trajectory sampled at node times (see the module docstring)."""

    def sample(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


def clamp_horizontal(positions: np.ndarray, position: np.ndarray, max_m: float) -> np.ndarray:
    """``positions`` (n, 3) world targets (m) with each one's horizontal offset from ``position``
    (3,) (the measured torso position) scaled to at most ``max_m`` m along the same direction
    (z untouched); ``max_m`` = 0: unchanged. A saturated position error: far from its target the
    MPC is pulled as if the target were ``max_m`` away, so the lean it asks for to return stays
    that of a ``max_m`` step while a velocity error is braked as before."""
    if max_m <= 0.0:
        return positions
    if not len(positions):
        return positions.copy()
    first = positions[0]
    if positions.tobytes() == first.tobytes() * len(positions):  # one target (a hold): its arithmetic once
        x, y, z = first.tolist()
        px, py = position[:2].tolist()
        dx, dy = x - px, y - py
        norm = math.sqrt(dx * dx + dy * dy)
        if norm > max_m:
            scale = min(1.0, max_m / max(norm, 1e-12))
            dx, dy = dx * scale, dy * scale
        out = np.empty(positions.shape)
        out[:] = (px + dx, py + dy, z)
        return out
    out = positions.copy()
    offset = positions[:, :2] - position[:2]
    square = offset * offset
    norm = np.sqrt(square[:, 0] + square[:, 1])  # |offset| per row, as np.linalg.norm(offset, axis=1) sums it
    if norm.max() > max_m:  # else every scale is 1 (offset * 1 = offset)
        offset *= np.minimum(1.0, max_m / np.maximum(norm, 1e-12))[:, None]
    np.add(position[:2], offset, out=out[:, :2])
    return out


def _yaw_quat_wxyz(yaw: float) -> np.ndarray:
    """Rotation by ``yaw`` (rad) about world z, (w, x, y, z)."""
    return np.array([math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)])


@dataclass(frozen=True)
class HoldReference:
    """Stand (hop) in place at ``xy`` (m, world), upright, heading ``yaw`` (rad); ``z`` (m) nominal height."""

    xy: tuple[float, float]
    yaw: float = 0.0
    z: float = 0.5

    def sample(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = len(times)
        positions = np.empty((n, 3))
        positions[:] = (self.xy[0], self.xy[1], self.z)
        quats = np.empty((n, 4))
        quats[:] = (math.cos(0.5 * self.yaw), 0.0, 0.0, math.sin(0.5 * self.yaw))  # _yaw_quat_wxyz(yaw)
        return positions, np.zeros((n, 3)), quats


@dataclass(frozen=True)
class FlipReference:
    """Hold at ``xy`` and turn once (2π) about a body ``axis`` between ``t_start`` and ``t_start + duration``.

    The angle follows the one flip profile of :func:`core.trajectory.flip_profile`
    (minimum jerk, zero rate and acceleration at both ends); ``q(t) = q_yaw ⊗ exp(θ(t) axis)``
    (for ``yaw = 0`` the axis is also the world axis), continuous on S³ (it ends at −q_yaw).
    """

    xy: tuple[float, float]
    t_start: float
    duration: float = trajectory.FLIP_DURATION_S
    axis: tuple[float, float, float] = (0.0, 1.0, 0.0)
    yaw: float = 0.0
    z: float = 0.5

    def angle(self, times: np.ndarray) -> np.ndarray:
        """Flip angle θ(t) (rad), 0 before the flip and 2π after it."""
        return trajectory.flip_profile(times, self.t_start, self.duration)[0]

    def sample(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = len(times)
        axis = np.asarray(self.axis, dtype=float)
        axis = axis / np.linalg.norm(axis)
        half = 0.5 * self.angle(times)
        turn = np.column_stack((np.cos(half), np.sin(half)[:, None] * axis))
        quats = np.array([so3.quat_mul_wxyz(_yaw_quat_wxyz(self.yaw), q) for q in turn]).reshape(n, 4)
        positions = np.tile(np.array([self.xy[0], self.xy[1], self.z]), (n, 1))
        return positions, np.zeros((n, 3)), quats


class SetpointReference:
    """The reference of a wire :class:`core.messages.Setpoint` (held position or its trajectory).

    Positions and velocities in xy come from :mod:`core.trajectory`; ``z`` (m) is the
    nominal height (weighted zero by default) with zero vertical velocity;
    orientations are upright except during a flip (:func:`core.trajectory.reference_quats_wxyz`,
    continuous on S³). A flip turns at the lift-off its :class:`core.trajectory.FlipTimer`
    sees, so keep one reference per setpoint and :meth:`observe` every state before
    sampling; without observations the flip never starts (upright).
    """

    def __init__(self, setpoint: messages.Setpoint, z: float = 0.5) -> None:
        self.setpoint = setpoint
        self.z = z
        traj = setpoint.trajectory
        self.flip: trajectory.FlipTimer | None = (
            trajectory.FlipTimer(traj) if traj is not None and traj.kind == "flip" else None
        )

    def observe(self, state: StateLike) -> None:
        """Fold in a measured state (its time and contact flag) for the flip timing."""
        if self.flip is not None:
            self.flip.observe(float(state.t), bool(state.contact))

    def plan_fields(self, t: float) -> dict[str, Any]:
        """The flip fields of the plan made from the state at robot time ``t`` (s): none without a flip
        (the :class:`~core.messages.Plan` defaults), else :meth:`core.trajectory.FlipTimer.plan_fields`."""
        return {} if self.flip is None else self.flip.plan_fields(t)

    def sample(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = len(times)
        positions = np.empty((n, 3))
        positions[:, :2] = trajectory.reference_positions(self.setpoint, times)  # (checks the times)
        positions[:, 2] = self.z
        velocities = np.zeros((n, 3))
        if self.setpoint.trajectory is None:  # a held position: zero velocity, upright (core.trajectory's)
            quats = np.zeros((n, 4))
            quats[:, 0] = 1.0
            return positions, velocities, quats
        velocities[:, :2] = trajectory.reference_velocities_xy(self.setpoint, times)
        start = None if self.flip is None else self.flip.start
        return positions, velocities, trajectory.reference_quats_wxyz(self.setpoint, times, start)
