r"""Linearizations of the hybrid dynamics in the exponential chart (paper eqs. (8), (10), (11)).

Continuous modes. About ``(q, v, u)`` with chart state ``z₀ = z_from_qv(q, v, q̄)``::

    ż ≈ f + A (z − z₀) + B (u − u₀),   f = ż(z₀, u₀)

with the rows of ``ż = [R v_lin, Jr(ξ)⁻¹ ω, θ̇, ℓ̇, v̇]``:

- ``∂(R v_lin)/∂ξ = −R [v_lin]× Jr(ξ)`` (``R(q̄ exp(ξ + δ)) ≈ R (I + [Jr δ]×)``),
  ``∂(R v_lin)/∂v_lin = R``;
- ``∂(Jr⁻¹ ω)/∂ξ`` analytic (:func:`service.chart.dexp_inv_and_derivative`),
  ``∂(Jr⁻¹ ω)/∂ω = Jr⁻¹``;
- ``θ̇, ℓ̇``: identity on the velocity entries;
- ``v̇ = a(q, v, τ(q, v, u))``: Pinocchio's analytic derivatives — flight
  ``computeABADerivatives``; ground ``computeConstraintDynamicsDerivatives`` (the
  derivatives of the *constrained* acceleration, including its input map
  ``∂v̇/∂τ``, which differs from the unconstrained ``M⁻¹``). Pinocchio
  differentiates in the tangent space at q (right perturbation ``q ⊕ δ``, free-flyer
  linear part in the body frame); the chain rule to the chart is
  ``δ_lin = Rᵀ dp``, ``δ_rot = Jr(ξ) dξ``, ``δθ = dθ``, ``δℓ = dℓ``. The spring and
  damper add ``∂v̇/∂τ_ℓ · (−k)`` to the ℓ column and ``∂v̇/∂τ_ℓ · (−b)`` to the ℓ̇ column.

Impact maps (eq. (10)): ``z⁺ ≈ z_plus + J (z − z₀)`` with the configuration rows the
identity and the velocity rows ``[∂v⁺/∂q · T, ∂v⁺/∂v]``:

- touchdown: ``computeImpulseDynamicsDerivatives`` (its ``ddq_dv`` is ∂(v⁺ − v)/∂v);
- lift-off ``v⁺ = v − y α / s`` (``y = M⁻¹ e``, ``s = eᵀ y``, ``α = eᵀ v``): with
  ``∂y/∂q = −M⁻¹ ∂(M y)/∂q`` obtained at once as the ABA configuration derivative of
  the gravity-free model at ``(q, v = 0, τ = e)``,
  ``∂v⁺/∂q = −(α/s) ∂y/∂q + (α/s²) y ∂s/∂q`` and ``∂v⁺/∂v = I − y eᵀ / s``.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from service.chart import chart_xi, dexp_inv_and_derivative, z_from_qv
from service.errors import ModelError
from service.model import FLIGHT, IMPACTS, TOUCHDOWN, FloatArray, RobotModel, check_mode

_EYE4 = np.eye(4)
_EYE10 = np.eye(10)


def _tangent_to_chart(rm: RobotModel, d_dq: FloatArray, rot: FloatArray, jr: FloatArray) -> FloatArray:
    """Chart columns ``d_dq · T`` (rows unchanged, 10 × 10) of a derivative taken in Pinocchio's
    tangent at q (Pinocchio column order): ``[· Rᵀ | · Jr(ξ) | wheels | ℓ]``."""
    out = np.empty((d_dq.shape[0], 10))
    out[:, 0:3] = d_dq[:, 0:3] @ rot.T
    out[:, 3:6] = d_dq[:, 3:6] @ jr
    out[:, 6:10] = d_dq[:, rm.perm[6:10]]
    return out


def _rotation_xyzw(quat_xyzw: FloatArray) -> FloatArray:
    """R(q) (3×3, body → world) of a unit quaternion (x, y, z, w)."""
    x, y, z, w = float(quat_xyzw[0]), float(quat_xyzw[1]), float(quat_xyzw[2]), float(quat_xyzw[3])
    return np.array(
        [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
            [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
            [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
        ]
    )


def _check_base(quat_base_wxyz: FloatArray, where: str) -> FloatArray:
    qb = np.asarray(quat_base_wxyz, dtype=float)
    if qb.shape != (4,) or abs(float(qb @ qb) - 1.0) > 2e-6:
        raise ModelError(f"{where}: quat_base_wxyz must be a unit quaternion of shape (4,), got {qb!r}")
    return qb


def linearize_mode(
    rm: RobotModel,
    mode: str,
    q: FloatArray,
    v: FloatArray,
    u: FloatArray,
    foot_force_n: float,
    quat_base_wxyz: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Continuous-time affine model ``(A (20, 20), B (20, 3), f (20,))`` of ``mode`` at
    ``(q, v, u)`` in the chart about ``quat_base_wxyz`` (eq. (8) flight, (11) ground);
    ``f`` is ż at the linearization point, B the map of the wheel torques (N·m)."""
    check_mode(mode, "linearize_mode")
    q, v = rm.check_qv(q, v, "linearize_mode")
    qb = _check_base(quat_base_wxyz, "linearize_mode")
    u = np.asarray(u, dtype=float)
    if u.shape != (3,):
        raise ModelError(f"linearize_mode: u must have shape (3,) (wheel torques, N·m), got {u.shape}")
    tau = rm.generalized_force(q, v, u, foot_force_n)
    if mode == FLIGHT:
        da_dq, da_dv, da_dtau = pin.computeABADerivatives(rm.model, rm.data, q, v, tau)
        a = rm.data.ddq
    else:
        a = pin.constraintDynamics(rm.model, rm.data, q, v, tau, rm.contact_models, rm.contact_datas, rm.prox_settings)
        da_dq, da_dv, da_dtau = pin.computeConstraintDynamicsDerivatives(
            rm.model, rm.data, rm.contact_models, rm.contact_datas, rm.prox_settings
        )[:3]
    perm = rm.perm
    xi = chart_xi(q[3:7], qb)
    v_lin = v[0:3]
    omega = v[3:6]
    rot = _rotation_xyzw(q[3:7])
    jr = pin.Jexp3(xi)
    jinv, djinv = dexp_inv_and_derivative(xi, omega)
    tau_foot_column = da_dtau[:, rm.foot_v]

    A = np.zeros((20, 20))
    vx, vy, vz = float(v_lin[0]), float(v_lin[1]), float(v_lin[2])
    A[0:3, 3:6] = rot @ np.array([[0.0, vz, -vy], [-vz, 0.0, vx], [vy, -vx, 0.0]]) @ jr  # −R [v_lin]× Jr
    A[0:3, 10:13] = rot
    A[3:6, 3:6] = djinv
    A[3:6, 13:16] = jinv
    A[6:10, 16:20] = _EYE4
    # Velocity rows in Pinocchio's row order, permuted once at the end.
    rows = np.empty((10, 20))
    rows[:, 0:10] = _tangent_to_chart(rm, da_dq, rot, jr)
    rows[:, 9] -= rm.spring_stiffness * tau_foot_column
    rows[:, 10:20] = da_dv[:, perm]
    rows[:, 19] -= rm.spring_damping * tau_foot_column
    A[10:20] = rows[perm]

    B = np.zeros((20, 3))
    B[10:20] = da_dtau[perm][:, rm.wheel_v]

    f = np.empty(20)
    f[0:3] = rot @ v_lin
    f[3:6] = jinv @ omega
    f[6:10] = v[perm[6:10]]
    f[10:20] = a[perm]
    return A, B, f


def linearize_impact(
    rm: RobotModel, kind: str, q: FloatArray, v: FloatArray, quat_base_wxyz: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Impact map ``z⁺ ≈ z_plus + J (z − z₀)`` (eq. (10)) for ``kind`` ``"touchdown"``
    (Δ_{f→g}) or ``"liftoff"`` (Δ_{g→f}) at ``(q, v)`` in the chart about ``quat_base_wxyz``;
    ``J`` (20, 20), ``z_plus`` (20,)."""
    if kind not in IMPACTS:
        raise ModelError(f"linearize_impact: unknown impact kind {kind!r}; expected one of {IMPACTS}")
    z0 = z_from_qv(rm, q, v, quat_base_wxyz)
    q, v = rm.check_qv(q, v, "linearize_impact")
    if kind == TOUCHDOWN:
        v_plus = pin.impulseDynamics(
            rm.model, rm.data, q, v, rm.contact_models, rm.contact_datas, 0.0, rm.prox_settings
        ).copy()
        pin.computeImpulseDynamicsDerivatives(
            rm.model, rm.data, rm.contact_models, rm.contact_datas, 0.0, rm.prox_settings
        )
        dvp_dq = rm.data.ddq_dq
        dvp_dv = rm.data.ddq_dv + _EYE10
    else:  # LIFTOFF
        e = np.zeros(rm.nv)
        e[rm.foot_v] = 1.0
        dy_dq = pin.computeABADerivatives(rm.model_zero_gravity, rm.data_zero_gravity, q, np.zeros(rm.nv), e)[0]
        y = rm.data_zero_gravity.ddq.copy()
        s = y[rm.foot_v]
        alpha = v[rm.foot_v]
        v_plus = v - y * (alpha / s)
        dvp_dq = -(alpha / s) * dy_dq + (alpha / (s * s)) * np.outer(y, dy_dq[rm.foot_v])
        dvp_dv = _EYE10 - np.outer(y, e) / s
    perm = rm.perm
    rot = _rotation_xyzw(q[3:7])
    jr = pin.Jexp3(z0[3:6])
    J = np.eye(20)
    J[10:20, 0:10] = _tangent_to_chart(rm, dvp_dq, rot, jr)[perm]
    J[10:20, 10:20] = dvp_dv[perm][:, perm]
    z_plus = z0.copy()
    z_plus[10:20] = v_plus[perm]
    return J, z_plus
