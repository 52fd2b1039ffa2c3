"""Reference trajectories: pure functions from a setpoint to reference values at given times.

All times are absolute robot times (s); positions and velocities are world
frame xy (m, m/s); quaternions are ``w, x, y, z`` (body → world); angular
velocities are body frame (rad/s). Every function takes a 1-D array of times
(a scalar is treated as one time) and returns one row per time.

A :class:`~core.messages.Setpoint` without a trajectory holds its ``position``.
With a :class:`~core.messages.Trajectory`, with ``τ = t − t0`` and centre ``c``:

- ``hold``: constant ``c``.
- ``square``: the corners ``c + (±size, ±size)`` traversed counter-clockwise
  (seen from above, +z) at constant speed ``8·size/period``, starting at the
  corner ``c + (size, size)`` at ``τ = 0``: corner k of
  ``(+,+) → (−,+) → (−,−) → (+,−)`` is reached at ``τ = k·period/4``
  (mod ``period``, so the path is periodic for every ``τ``, including ``τ < 0``).
  The velocity is piecewise constant; at a corner it is the outgoing edge's.
  The first move from wherever the robot is to the starting corner is not
  smoothed.
- ``lissajous``: ``x = cx + size·sin(2π τ/period)``, ``y = cy + size·sin(4π τ/period)``
  (1:2 figure-eight through the centre, which it leaves at ``τ = 0``).
- ``flip``: position held at ``c``; the torso makes one full turn about its
  body y axis (``axis = "pitch"``) or x axis (``"roll"``) over
  :data:`FLIP_DURATION_S`, starting at ``τ = at``, with a minimum-jerk angle
  profile ``θ(s) = 2π (10 s³ − 15 s⁴ + 6 s⁵)``, ``s = (τ − at)/FLIP_DURATION_S``
  clipped to [0, 1] (zero rate and acceleration at both ends).

Every kind except ``flip`` keeps the torso upright (identity quaternion). The
flip's quaternion is the *continuous* path ``(cos θ/2, sin θ/2 · axis)``: it
reaches ``(−1, 0, 0, 0)`` at θ = 2π and stays there. That is the identity
rotation, but the MPC works on S³ and needs a reference without a jump from
−1 to +1; callers comparing attitudes must treat ``q`` and ``−q`` as equal.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.messages import Setpoint, Trajectory

#: Duration of a flip's full turn, s (about ARCHER's flight time on a strong hop).
FLIP_DURATION_S = 0.4
#: Total flip angle, rad.
FLIP_ANGLE_RAD = 2.0 * math.pi

_AXIS_INDEX = {"roll": 0, "pitch": 1}
_SQUARE_CORNERS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0], [1.0, 1.0]])


def _times(times: ArrayLike) -> NDArray[np.float64]:
    t = np.asarray(times, dtype=float)
    if t.ndim == 0:
        t = t.reshape(1)
    if t.ndim != 1:
        raise ValueError(f"times: must be a 1-D array of robot times (s), got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("times: must be finite")
    return t


def _center(traj: Trajectory, n: int) -> NDArray[np.float64]:
    return np.tile(np.asarray(traj.center, dtype=float), (n, 1))


def _flip_phase(traj: Trajectory, t: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.clip((t - traj.t0 - traj.at) / FLIP_DURATION_S, 0.0, 1.0)


def flip_angle(traj: Trajectory, times: ArrayLike) -> NDArray[np.float64]:
    """The flip angle θ(t), rad, in [0, 2π] (n,): 0 before the flip, 2π after; minimum-jerk in between."""
    s = _flip_phase(traj, _times(times))
    return FLIP_ANGLE_RAD * s**3 * (10.0 - 15.0 * s + 6.0 * s**2)


def flip_angle_rate(traj: Trajectory, times: ArrayLike) -> NDArray[np.float64]:
    """dθ/dt, rad/s (n,): the analytic derivative of :func:`flip_angle`."""
    s = _flip_phase(traj, _times(times))
    return FLIP_ANGLE_RAD * 30.0 * s**2 * (1.0 - s) ** 2 / FLIP_DURATION_S


def trajectory_positions(traj: Trajectory, times: ArrayLike) -> NDArray[np.float64]:
    """Reference xy positions, world m, shape (n, 2)."""
    t = _times(times)
    c = _center(traj, t.size)
    tau = t - traj.t0
    if traj.kind == "square":
        s = 4.0 * np.mod(tau, traj.period) / traj.period
        edge = np.minimum(np.floor(s), 3.0).astype(int)
        frac = (s - edge)[:, None]
        a, b = _SQUARE_CORNERS[edge], _SQUARE_CORNERS[edge + 1]
        return c + traj.size * (a + frac * (b - a))
    if traj.kind == "lissajous":
        w = 2.0 * math.pi / traj.period
        return c + traj.size * np.column_stack((np.sin(w * tau), np.sin(2.0 * w * tau)))
    return c


def trajectory_velocities_xy(traj: Trajectory, times: ArrayLike) -> NDArray[np.float64]:
    """Reference xy velocities, world m/s, shape (n, 2): the analytic time derivative of the positions."""
    t = _times(times)
    tau = t - traj.t0
    if traj.kind == "square":
        s = 4.0 * np.mod(tau, traj.period) / traj.period
        edge = np.minimum(np.floor(s), 3.0).astype(int)
        direction = _SQUARE_CORNERS[edge + 1] - _SQUARE_CORNERS[edge]
        return direction * (4.0 * traj.size / traj.period)
    if traj.kind == "lissajous":
        w = 2.0 * math.pi / traj.period
        return traj.size * w * np.column_stack((np.cos(w * tau), 2.0 * np.cos(2.0 * w * tau)))
    return np.zeros((t.size, 2))


def trajectory_quats_wxyz(traj: Trajectory, times: ArrayLike) -> NDArray[np.float64]:
    """Reference torso orientations (w, x, y, z), body → world, shape (n, 4); continuous through the flip."""
    t = _times(times)
    q = np.zeros((t.size, 4))
    if traj.kind != "flip":
        q[:, 0] = 1.0
        return q
    half = 0.5 * flip_angle(traj, t)
    q[:, 0] = np.cos(half)
    q[:, 1 + _AXIS_INDEX[traj.axis]] = np.sin(half)
    return q


def trajectory_angular_velocities_body(traj: Trajectory, times: ArrayLike) -> NDArray[np.float64]:
    """Reference torso angular velocities, body rad/s, shape (n, 3) (non-zero only during a flip)."""
    t = _times(times)
    omega = np.zeros((t.size, 3))
    if traj.kind == "flip":
        omega[:, _AXIS_INDEX[traj.axis]] = flip_angle_rate(traj, t)
    return omega


def _hold(setpoint: Setpoint) -> Trajectory:
    return Trajectory(kind="hold", center=setpoint.position)


def _of(setpoint: Setpoint) -> Trajectory:
    return setpoint.trajectory if setpoint.trajectory is not None else _hold(setpoint)


def reference_positions(setpoint: Setpoint, times: ArrayLike) -> NDArray[np.float64]:
    """Reference xy positions, world m, (n, 2): the setpoint's trajectory, or its ``position`` held."""
    return trajectory_positions(_of(setpoint), times)


def reference_velocities_xy(setpoint: Setpoint, times: ArrayLike) -> NDArray[np.float64]:
    """Reference xy velocities, world m/s, (n, 2)."""
    return trajectory_velocities_xy(_of(setpoint), times)


def reference_quats_wxyz(setpoint: Setpoint, times: ArrayLike) -> NDArray[np.float64]:
    """Reference torso orientations (w, x, y, z), (n, 4): identity except during and after a flip."""
    return trajectory_quats_wxyz(_of(setpoint), times)


def reference_angular_velocities_body(setpoint: Setpoint, times: ArrayLike) -> NDArray[np.float64]:
    """Reference torso angular velocities, body rad/s, (n, 3)."""
    return trajectory_angular_velocities_body(_of(setpoint), times)
