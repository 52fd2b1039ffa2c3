r"""The MPC's stage cost over the QP state x (:mod:`service.layout`), knots 1..N (terminal V = Q).

``Σ_k (x_k − r_k)ᵀ Q_k (x_k − r_k) + u_kᵀ R u_k`` with (Table I, plus the wheel rates and the
angular momentum):

- diagonal weights of p (x, y and z separately), ξ, ω, θ̇, ℓ̇ (targets: the reference position,
  ξ = 0 in the per-node chart or the reference's chart coordinate in ``"single"``, the
  reference body rates, 0);
- the linear-velocity error weighed in the world frame, ``(v − v_ref)ᵀ W_v (v − v_ref)`` with
  ``v = R v_body``, i.e. the body-frame block ``R̄ᵀ W_v R̄`` about the rollout's orientation R̄
  (target ``R̄ᵀ v_ref``), with a separate vertical weight;
- the angular momentum about the centre of mass, ``w_H ‖K z[VEL]‖²`` (target 0), K the
  centroidal map in the body frame at the measured state (:func:`momentum_map`; only its
  rate columns ω, θ̇, ℓ̇ are nonzero);
- R = w_u I on the wheel torques.

Everything but the velocity block is fixed for one update (:meth:`StageCost.static`); the
velocity block follows the rollout (:meth:`StageCost.about`).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from service import chart, layout
from service.config import Weights
from service.model import RobotModel

#: Structural nonzeros of a stage weight Q over the QP state: the diagonal of p, ξ, ω, θ̇, ℓ̇,
#: the body-frame velocity block and the rate block ω, θ̇, ℓ̇ of the momentum term (ℓ carries
#: no weight).
Q_MASK = np.zeros((layout.NX, layout.NX), dtype=bool)
Q_MASK[np.arange(layout.QP_XI.stop), np.arange(layout.QP_XI.stop)] = True
Q_MASK[layout.QP_LIN_VEL, layout.QP_LIN_VEL] = True
Q_MASK[layout.QP_RATES, layout.QP_RATES] = True


def momentum_map(rm: RobotModel, q: np.ndarray, *, rot: np.ndarray | None = None) -> np.ndarray:
    """K (3, 10): the angular momentum about the centre of mass in the body frame (N·m·s) is
    ``K @ z[VEL]`` (Pinocchio's centroidal map at ``q``, rotated into the body frame; its
    linear-velocity columns are zero). ``rot``: R(q) (3, 3) if the caller has it."""
    ag = pin.computeCentroidalMap(rm.model, rm.data, q)
    angular = ag[3:6]  # rows 3:6 of the centroidal map
    return ((rm.rotation(q) if rot is None else rot).T @ angular).take(rm.perm, axis=1)


def with_momentum_cost(
    q: np.ndarray, z_ref: np.ndarray, k: np.ndarray, weight: float, *, rate_targets: bool = True
) -> np.ndarray:
    """The stage costs ``q`` (N, 17, 17; unchanged) plus ``weight ‖K z[RATES]‖²`` (angular momentum
    about the CoM, target 0; ``k`` (3, 7) the rate columns of K; the QP state's rates ω, θ̇, ℓ̇ at
    ``QP_RATES``), a new array; the targets ``z_ref`` are updated in place. The QP takes one target
    per knot, so the rate block's target becomes r' with ``(Q_b + Q_H) r' = Q_b r`` (Q_b the block
    without the momentum term, Q_H = weight KᵀK):
    ``(z − r')ᵀ(Q_b + Q_H)(z − r') = (z − r)ᵀ Q_b (z − r) + weight ‖K z‖² + const``
    (exact: the range of Q_b lies in that of Q_b + Q_H). Only knots with a nonzero target
    (flips: ω_ref ≠ 0) need the solve; ``rate_targets`` False: the caller knows all are zero. Q_H
    enters as one (17, 17) term added to every knot, zero outside the rate block (``x + 0 = x`` there)."""
    rates = layout.QP_RATES
    qh = np.zeros(q.shape[1:])
    qh[rates, rates] = weight * (k.T @ k)
    out = q + qh
    rv = z_ref[:, rates]
    if rate_targets and rv.any():
        moving = np.flatnonzero(rv.any(axis=1))
        rhs = np.matvec(q[moving, rates, rates], rv[moving])
        z_ref[moving, rates] = np.matvec(np.linalg.pinv(out[moving, rates, rates]), rhs)
    return out


class StageCost:
    """The stage cost of one weight set over a horizon of ``horizon`` knots (see the module docstring).

    ``chart``: ``"per_node"`` (ξ targets 0) or ``"single"`` (ξ targets the reference's coordinate
    in the one chart)."""

    def __init__(self, weights: Weights, horizon: int, chart_kind: str):
        self.n = horizon
        self.chart_kind = chart_kind
        self.weights = weights
        #: R (3, 3)
        self.r = np.eye(3) * weights.input
        self.w_vel = np.diag([weights.velocity, weights.velocity, weights.velocity_z])
        diagonal = np.zeros(layout.NX)
        diagonal[layout.QP_P] = [weights.position, weights.position, weights.position_z]
        diagonal[layout.QP_XI] = weights.orientation
        diagonal[layout.QP_OMEGA] = weights.angular_velocity
        diagonal[layout.QP_THETA_DOT] = weights.wheel_speed
        diagonal[layout.QP_ELL_DOT] = weights.foot_velocity
        #: the diagonal stage weights of p, ξ, ω, θ̇, ℓ̇ (N, 17, 17), the same every update
        self.q_diagonal = np.tile(np.diag(diagonal), (horizon, 1, 1))

    def static(
        self,
        pos_ref: np.ndarray,
        quat_ref: np.ndarray,
        omega_ref: np.ndarray,
        bases: np.ndarray,
        k: np.ndarray,
        *,
        omega_zero: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The parts of the stage weights Q (N, 17, 17) and targets (N, 17) of knots 1..N that do
        not depend on the rollout (all but the linear-velocity block), once per update: references
        per knot (N+1) ``pos_ref`` (m), ``quat_ref`` (wxyz), ``omega_ref`` (rad/s, body), chart
        ``bases`` (N+1, 4), ``k`` the momentum map (3, 10); ``omega_zero``: the caller knows
        ``omega_ref`` is zero (a constant reference orientation)."""
        z_ref = np.zeros((self.n, layout.NX))
        if self.chart_kind == "single":
            z_ref[:, layout.QP_XI] = chart.chart_xi_batch(quat_ref[1:, [1, 2, 3, 0]], bases[1:])
        z_ref[:, layout.QP_P] = pos_ref[1:]
        if not omega_zero:
            z_ref[:, layout.QP_OMEGA] = omega_ref[1:]
        weight = self.weights.angular_momentum
        if weight > 0.0:
            k_rates = k[:, layout.VEL_RATES]
            return with_momentum_cost(self.q_diagonal, z_ref, k_rates, weight, rate_targets=not omega_zero), z_ref
        return self.q_diagonal.copy(), z_ref

    def about(
        self, rots: np.ndarray, cost_q: np.ndarray, cost_ref: np.ndarray, vel_ref: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Stage weights Q (N, 17, 17) and targets (N, 17) for knots 1..N: the static parts
        ``cost_q``, ``cost_ref`` plus the world-frame velocity block about the rollout's R(q̄_k)
        ``rots`` (N+1, 3, 3), target the world velocities ``vel_ref`` (N+1, 3) m/s."""
        Q = cost_q.copy()
        z_ref = cost_ref.copy()
        r = rots[1:]
        rt = r.transpose(0, 2, 1)
        Q[:, layout.QP_LIN_VEL, layout.QP_LIN_VEL] = rt @ self.w_vel @ r
        z_ref[:, layout.QP_LIN_VEL] = np.matvec(rt, vel_ref[1:])
        return Q, z_ref
