"""What one MPC update fixes before its SQP (:class:`Horizon`), what an SQP pass linearized
(:class:`LinearizationPoint`), and the reference helpers: quaternions made continuous, body rates
between knots, the rotation vector on the branch nearest a given one."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service import chart
from service.schedule import Schedule


@dataclass
class LinearizationPoint:
    """What one SQP pass linearized (kept for benchmarks and diagnostics)."""

    modes: tuple[str, ...]
    qs: np.ndarray
    vs: np.ndarray
    taus: np.ndarray
    impacts: dict[int, tuple[str, np.ndarray, np.ndarray]]


@dataclass
class Horizon:
    """What one update fixes before the SQP: schedule, initial state (Pinocchio q, v), references
    per knot (positions, world velocities, orientations, body rates), chart bases (N+1, 4),
    cable forces per step (N), wheel-rate bounds (N, 3), the momentum map K (3, 10) at the
    measured state, the rollout-independent parts of the stage cost (``cost_q`` (N, 17, 17),
    ``cost_ref`` (N, 17) over the QP state; see :meth:`Mpc.stage_cost_static`), and the steps k whose charts k
    and k+1 differ (``chart_steps``, empty while the reference orientation is constant). With a
    constant reference orientation ``quat_ref``, ``omega_ref`` and the ``"per_node"`` bases are
    read-only arrays shared with other updates (:mod:`service.mpc_prepare`)."""

    sched: Schedule
    q0: np.ndarray
    v0: np.ndarray
    pos_ref: np.ndarray
    vel_ref: np.ndarray
    quat_ref: np.ndarray
    omega_ref: np.ndarray
    bases: np.ndarray
    forces: np.ndarray
    wheel_hi: np.ndarray
    momentum_map: np.ndarray
    cost_q: np.ndarray
    cost_ref: np.ndarray
    chart_steps: np.ndarray


def continuous(quats: np.ndarray) -> np.ndarray:
    """Unit quaternions with signs flipped so consecutive ones lie in the same hemisphere (q ≡ −q)."""
    out = quats / np.linalg.norm(quats, axis=1, keepdims=True)
    flips = np.einsum("ij,ij->i", out[1:], out[:-1]) < 0.0
    sign = np.concatenate(([1.0], np.cumprod(np.where(flips, -1.0, 1.0))))
    return out * sign[:, None]


def nearest_branch(xi: np.ndarray, near: np.ndarray) -> np.ndarray:
    """Per row, the rotation vector of the same rotation as ``xi`` (|ξ| ≤ π) closest to ``near``:
    ``ξ`` itself or ``ξ (1 − 2π/|ξ|)`` (the other way round, angle 2π − |ξ|)."""
    angle = np.linalg.norm(xi, axis=1, keepdims=True)
    alt = xi * (1.0 - 2.0 * np.pi / np.where(angle > 0.0, angle, 1.0))
    use_alt = np.linalg.norm(alt - near, axis=1) < np.linalg.norm(xi - near, axis=1)
    return np.where(use_alt[:, None] & (angle > 0.0), alt, xi)


def body_rates(quats: np.ndarray, dts: np.ndarray) -> np.ndarray:
    """Body angular velocity per knot (N+1, 3): ``log(q_k⁻¹ ⊗ q_{k+1}) / Δt_k``; the last repeats."""
    out = np.empty((len(quats), 3))
    out[:-1] = chart.chart_xi_batch(quats[1:, [1, 2, 3, 0]], quats[:-1]) / dts[:, None]
    out[-1] = out[-2]
    return out
