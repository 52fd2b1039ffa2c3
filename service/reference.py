"""References the MPC tracks: per-node target positions, velocities and orientations.

A reference is anything with ``sample(times) -> (positions, velocities,
quats_wxyz)``: ``times`` (n,) absolute robot times (s); positions (n, 3) world
(m), velocities (n, 3) world (m/s), orientations (n, 4) torso → world (w, x, y, z).
The z components are targets like the others, but the MPC weighs them with the
separate (default zero) vertical weights: the hop height is not the wheels' to
control.

Target body angular velocities are not sampled: the MPC derives them from
consecutive orientations (``ω_k = log(q_k⁻¹ ⊗ q_{k+1}) / Δt``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from core import messages, so3, trajectory


class ReferenceLike(Protocol):
    """A target trajectory sampled at node times (see the module docstring)."""

    def sample(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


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
        positions = np.tile(np.array([self.xy[0], self.xy[1], self.z]), (n, 1))
        velocities = np.zeros((n, 3))
        quats = np.tile(_yaw_quat_wxyz(self.yaw), (n, 1))
        return positions, velocities, quats


@dataclass(frozen=True)
class FlipReference:
    """Hold at ``xy`` and turn once (2π) about a world ``axis`` between ``t_start`` and ``t_start + duration``.

    The angle follows the smooth profile ``θ(s) = 2π (s − sin(2π s)/(2π))`` with
    ``s = (t − t_start)/duration`` ∈ [0, 1] (zero rate at both ends);
    ``q(t) = exp(θ(t) axis) ⊗ q_yaw``.
    """

    xy: tuple[float, float]
    t_start: float
    duration: float
    axis: tuple[float, float, float] = (0.0, 1.0, 0.0)
    yaw: float = 0.0
    z: float = 0.5

    def angle(self, times: np.ndarray) -> np.ndarray:
        """Flip angle θ(t) (rad), 0 before the flip and 2π after it."""
        s = np.clip((np.asarray(times, dtype=float) - self.t_start) / self.duration, 0.0, 1.0)
        return 2.0 * np.pi * (s - np.sin(2.0 * np.pi * s) / (2.0 * np.pi))

    def sample(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = len(times)
        axis = np.asarray(self.axis, dtype=float)
        axis = axis / np.linalg.norm(axis)
        q_yaw = _yaw_quat_wxyz(self.yaw)
        quats = np.empty((n, 4))
        previous: np.ndarray | None = None
        for i, theta in enumerate(self.angle(times)):
            q = so3.quat_mul_wxyz(
                np.concatenate(([math.cos(0.5 * theta)], math.sin(0.5 * theta) * axis)),
                q_yaw,
            )
            if previous is not None and float(q @ previous) < 0.0:
                q = -q  # keep the sampled path continuous on S³
            quats[i] = q
            previous = q
        positions = np.tile(np.array([self.xy[0], self.xy[1], self.z]), (n, 1))
        return positions, np.zeros((n, 3)), quats


@dataclass(frozen=True)
class SetpointReference:
    """The reference of a wire :class:`core.messages.Setpoint` (held position or its trajectory).

    Positions and velocities in xy come from :mod:`core.trajectory`; ``z`` (m) is the
    nominal height (weighted zero by default) with zero vertical velocity;
    orientations are upright except during a flip (:func:`core.trajectory.reference_quats_wxyz`,
    continuous on S³).
    """

    setpoint: messages.Setpoint
    z: float = 0.5

    def sample(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = len(times)
        positions = np.empty((n, 3))
        positions[:, :2] = trajectory.reference_positions(self.setpoint, times)
        positions[:, 2] = self.z
        velocities = np.zeros((n, 3))
        velocities[:, :2] = trajectory.reference_velocities_xy(self.setpoint, times)
        return positions, velocities, trajectory.reference_quats_wxyz(self.setpoint, times)
