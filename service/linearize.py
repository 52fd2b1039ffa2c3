r"""Linearizations of the hybrid dynamics in the exponential chart (paper eqs. (8), (10), (11)).

Continuous modes. About ``(q, v, u)`` with chart state ``z₀ = z_from_qv(rm, q, v, q̄)``::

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

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from service import layout
from service.chart import (
    chart_jacobians,
    chart_xi_batch,
    rotation_batch,
    skew_batch,
    z_from_qv,
)
from service.errors import ModelError
from service.model import FLIGHT, IMPACTS, TOUCHDOWN, FloatArray, RobotModel, check_mode

_EYE4 = np.eye(4)
_EYE10 = np.eye(10)


def _tangent_to_chart(rm: RobotModel, d_dq: FloatArray, rot: FloatArray, jr: FloatArray) -> FloatArray:
    """Chart columns ``d_dq · T`` (rows unchanged) of derivatives taken in Pinocchio's tangent
    at q (Pinocchio column order), for stacks (n, rows, 10): ``[· Rᵀ | · Jr(ξ) | wheels | ℓ]``."""
    out = np.empty((d_dq.shape[0], d_dq.shape[1], layout.CONFIG.stop))
    np.matmul(d_dq[:, :, layout.V_LIN], rot.transpose(0, 2, 1), out=out[:, :, layout.P])
    np.matmul(d_dq[:, :, layout.V_OMEGA], jr, out=out[:, :, layout.XI])
    out[:, :, layout.JOINTS] = d_dq[:, :, rm.perm[layout.VEL_JOINTS]]
    return out


def _stack(x: FloatArray, shape: tuple[int, ...], name: str) -> FloatArray:
    arr = np.asarray(x, dtype=float)
    if arr.shape != shape:
        raise ModelError(f"linearize_modes: {name} must have shape {shape}, got {arr.shape}")
    return arr


def linearize_modes(
    rm: RobotModel,
    modes: Sequence[str],
    q: FloatArray,
    v: FloatArray,
    u: FloatArray,
    foot_force_n: FloatArray,
    quat_base_wxyz: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """:func:`linearize_mode` for n nodes at once: ``modes`` (n,), ``q`` (n, nq), ``v`` (n, nv),
    ``u`` (n, 3), ``foot_force_n`` (n,), ``quat_base_wxyz`` (n, 4, one chart base per node);
    returns ``A`` (n, 20, 20), ``B`` (n, 20, 3), ``f`` (n, 20). The Pinocchio calls run per
    node, the assembly of the chart model is vectorized over the nodes."""
    n = len(modes)
    for mode in modes:
        check_mode(mode, "linearize_modes")
    q = _stack(q, (n, rm.nq), "q")
    v = _stack(v, (n, rm.nv), "v")
    u = _stack(u, (n, 3), "u")
    ff = _stack(foot_force_n, (n,), "foot_force_n")
    qb = _stack(quat_base_wxyz, (n, 4), "quat_base_wxyz")
    norm2 = np.vecdot(qb, qb)
    if np.any(np.abs(norm2 - 1.0) > 2e-6):
        raise ModelError(f"linearize_modes: every quat_base_wxyz must be a unit quaternion, got {qb}")
    qb = qb / np.sqrt(norm2)[:, None]
    tau = np.zeros((n, rm.nv))
    tau[:, rm.wheel_v] = u
    tau[:, rm.foot_v] = -rm.spring_stiffness * q[:, rm.foot_q] - rm.spring_damping * v[:, rm.foot_v] + ff
    quats = q[:, layout.Q_QUAT]
    return linearize_nodes(rm, modes, q, v, tau, chart_xi_batch(quats, qb), rotation_batch(quats))


@dataclass
class NodeDerivatives:
    """Pinocchio's acceleration and its analytic derivatives at n nodes (Pinocchio's tangent
    and column order): ``acc`` (n, nv) v̇, ``da_dq``/``da_dv``/``da_dtau`` (n, nv, nv); in
    stance those of the constrained dynamics."""

    acc: FloatArray
    da_dq: FloatArray
    da_dv: FloatArray
    da_dtau: FloatArray

    @classmethod
    def empty(cls, n: int, nv: int) -> NodeDerivatives:
        return cls(np.empty((n, nv)), np.empty((n, nv, nv)), np.empty((n, nv, nv)), np.empty((n, nv, nv)))


@dataclass
class ImpactRows:
    """The impact maps of a rollout's impact steps (rows k of steps with an impact; the others
    unset): their velocity rows in the step's chart ``rows`` (n, 10, 20) and post-impact
    velocities ``v_plus`` (n, 10) (:func:`impact_velocity_rows`), and the chart coordinates
    z[0:10] of their configurations ``z_config`` (n, 10) (:func:`impact_configurations`)."""

    rows: FloatArray
    v_plus: FloatArray
    z_config: FloatArray


@dataclass
class ChartModel:
    """The continuous chart model about a rollout: per node ``A`` (n, 20, 20), ``B`` (n, 20, 3),
    ``f`` (n, 20) (:func:`assemble_nodes`), and the knots' chart states ``z`` (n+1, 20) about
    their bases and rotations R(q) ``rot`` (n+1, 3, 3) (``Mpc.charts``); ``impacts`` the impact
    maps' rows if the rollout computed them."""

    A: FloatArray
    B: FloatArray
    f: FloatArray
    z: FloatArray
    rot: FloatArray
    impacts: ImpactRows | None = None


def node_derivatives(
    rm: RobotModel, modes: Sequence[str], q: FloatArray, v: FloatArray, tau: FloatArray
) -> NodeDerivatives:
    """The Pinocchio calls of :func:`linearize_nodes`: per node ``computeABADerivatives``
    (flight) or ``constraintDynamics`` + ``computeConstraintDynamicsDerivatives`` (ground)."""
    out = NodeDerivatives.empty(len(modes), rm.nv)
    for i, mode in enumerate(modes):
        store_node_derivatives(rm, mode, q[i], v[i], tau[i], out, i)
    return out


def store_node_derivatives(
    rm: RobotModel, mode: str, q: FloatArray, v: FloatArray, tau: FloatArray, out: NodeDerivatives, i: int
) -> FloatArray:
    """One node of :func:`node_derivatives`, written into row ``i`` of ``out``; returns v̇ (a
    view). The MPC's rollout calls it for the nodes it steps, so a rollout's accelerations
    and the next linearization's derivatives come from the same Pinocchio pass."""
    model, data = rm.model, rm.data
    if mode == FLIGHT:
        out.da_dq[i], out.da_dv[i], out.da_dtau[i] = pin.computeABADerivatives(model, data, q, v, tau)
        out.acc[i] = data.ddq
    else:
        out.acc[i] = pin.constraintDynamics(
            model, data, q, v, tau, rm.contact_models, rm.contact_datas, rm.prox_settings
        )
        out.da_dq[i], out.da_dv[i], out.da_dtau[i] = pin.computeConstraintDynamicsDerivatives(
            model, data, rm.contact_models, rm.contact_datas, rm.prox_settings
        )[:3]
    return out.acc[i]


def linearize_nodes(
    rm: RobotModel,
    modes: Sequence[str],
    q: FloatArray,
    v: FloatArray,
    tau: FloatArray,
    xi: FloatArray,
    rot: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The core of :func:`linearize_modes` without argument checks (the MPC's hot path):
    ``tau`` (n, nv) the generalized forces (spring, damper and cable in the foot entry),
    ``xi`` (n, 3) the chart coordinates of the nodes' orientations and ``rot`` (n, 3, 3)
    their rotation matrices, as the caller already has them."""
    return assemble_nodes(rm, v, xi, rot, node_derivatives(rm, modes, q, v, tau))


def assemble_nodes(
    rm: RobotModel, v: FloatArray, xi: FloatArray, rot: FloatArray, d: NodeDerivatives
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The chart model ``(A, B, f)`` of n nodes from their velocities ``v`` (n, nv), chart
    coordinates ``xi`` (n, 3), rotations ``rot`` (n, 3, 3) and Pinocchio derivatives ``d``
    (vectorized over the nodes; see the module docstring)."""
    n = len(v)
    acc, da_dq, da_dv, da_dtau = d.acc, d.da_dq, d.da_dv, d.da_dtau
    perm = rm.perm
    v_lin = v[:, layout.V_LIN]
    omega = v[:, layout.V_OMEGA]
    jr, jinv, djinv = chart_jacobians(xi, omega)
    tau_foot_column = da_dtau[:, :, rm.foot_v]

    P, XI, VEL, NZ = layout.P, layout.XI, layout.VEL, layout.NZ
    A = np.zeros((n, NZ, NZ))
    A[:, P, XI] = -(rot @ skew_batch(v_lin) @ jr)
    A[:, P, layout.LIN_VEL] = rot
    A[:, XI, XI] = djinv
    A[:, XI, layout.OMEGA] = jinv
    A[:, layout.JOINTS, layout.CONFIG_RATES] = _EYE4
    # Velocity rows in Pinocchio's row order, permuted once at the end.
    rows = np.empty((n, VEL.stop - VEL.start, NZ))
    rows[:, :, layout.CONFIG] = _tangent_to_chart(rm, da_dq, rot, jr)
    rows[:, :, layout.ELL] -= rm.spring_stiffness * tau_foot_column
    rows[:, :, VEL] = da_dv[:, :, perm]
    rows[:, :, layout.ELL_DOT] -= rm.spring_damping * tau_foot_column
    A[:, VEL] = rows[:, perm]

    B = np.zeros((n, NZ, 3))
    B[:, VEL] = da_dtau[:, perm][:, :, rm.wheel_v]

    f = np.empty((n, NZ))
    f[:, P] = np.matvec(rot, v_lin)
    f[:, XI] = np.matvec(jinv, omega)
    f[:, layout.JOINTS] = v[:, perm[layout.VEL_JOINTS]]
    f[:, VEL] = acc[:, perm]
    return A, B, f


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
    A, B, f = linearize_modes(
        rm,
        (mode,),
        q[None],
        v[None],
        np.asarray(u, dtype=float)[None],
        np.array([float(foot_force_n)]),
        np.asarray(quat_base_wxyz, dtype=float)[None],
    )
    return A[0], B[0], f[0]


def linearize_impact(
    rm: RobotModel, kind: str, q: FloatArray, v: FloatArray, quat_base_wxyz: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Impact map ``z⁺ ≈ z_plus + J (z − z₀)`` (eq. (10)) for ``kind`` ``"touchdown"``
    (Δ_{f→g}) or ``"liftoff"`` (Δ_{g→f}) at ``(q, v)`` in the chart about ``quat_base_wxyz``;
    ``J`` (20, 20), ``z_plus`` (20,)."""
    J, z_plus, _ = linearize_impact_at(rm, kind, q, v, quat_base_wxyz)
    return J, z_plus


def linearize_impact_at(
    rm: RobotModel, kind: str, q: FloatArray, v: FloatArray, quat_base_wxyz: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """:func:`linearize_impact` and its linearization point: ``(J, z_plus, z₀)`` with
    ``z₀ = z_from_qv(rm, q, v, quat_base_wxyz)``."""
    if kind not in IMPACTS:
        raise ModelError(f"linearize_impact: unknown impact kind {kind!r}; expected one of {IMPACTS}")
    z0 = z_from_qv(rm, q, v, quat_base_wxyz)  # validates q, v and the base
    q, v = rm.check_qv(q, v, "linearize_impact")
    base = np.asarray(quat_base_wxyz, dtype=float)
    J, z_plus, _ = linearize_impacts(rm, (kind,), q[None], v[None], (base / np.linalg.norm(base))[None])
    return J[0], z_plus[0], z0


def linearize_impacts(
    rm: RobotModel, kinds: Sequence[str], q: FloatArray, v: FloatArray, quat_base_wxyz: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """:func:`linearize_impact_at` for n impacts at once without argument checks (the MPC's
    hot path): ``kinds`` (n,), pre-impact ``q`` (n, nq), ``v`` (n, nv), unit chart bases
    (n, 4); returns ``J`` (n, 20, 20), ``z_plus`` (n, 20), ``z₀`` (n, 20). The Pinocchio
    calls run per impact, the chart algebra is batched."""
    z_config, rot = impact_configurations(rm, q, quat_base_wxyz)
    return impact_maps(rm, kinds, q, v, z_config, rot)


def impact_configurations(rm: RobotModel, q: FloatArray, quat_base_wxyz: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The chart coordinates z[0:10] (n, 10) of configurations ``q`` (n, nq) about unit bases
    (n, 4) and their rotations R(q) (n, 3, 3)."""
    z_config = np.empty((len(q), layout.CONFIG.stop))
    z_config[:, layout.P] = q[:, layout.Q_POS]
    z_config[:, layout.XI] = chart_xi_batch(q[:, layout.Q_QUAT], quat_base_wxyz)
    z_config[:, layout.THETA] = np.arctan2(q[:, rm.wheel_q + 1], q[:, rm.wheel_q])
    z_config[:, layout.ELL] = q[:, rm.foot_q]
    return z_config, rotation_batch(q[:, layout.Q_QUAT])


def impact_maps(
    rm: RobotModel, kinds: Sequence[str], q: FloatArray, v: FloatArray, z_config: FloatArray, rot: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """:func:`linearize_impacts` given the chart coordinates of the impacts' configurations
    ``z_config`` (n, 10; z[0:10] of ``q`` in the chart) and their rotations ``rot`` (n, 3, 3),
    which the MPC already has from the knots (an impact changes only the velocity): ``J`` is
    the identity on the configuration rows and :func:`impact_velocity_rows` below them."""
    n = len(kinds)
    rows, v_plus = impact_velocity_rows(rm, kinds, q, v, z_config, rot)
    NZ, VEL = layout.NZ, layout.VEL
    J = np.zeros((n, NZ, NZ))
    J.reshape(n, NZ * NZ)[:, : layout.CONFIG.stop * NZ : NZ + 1] = 1.0  # the configuration rows: identity
    J[:, VEL] = rows
    z0 = np.empty((n, NZ))
    z0[:, layout.CONFIG] = z_config
    z0[:, VEL] = v[:, rm.perm]
    z_plus = z0.copy()
    z_plus[:, VEL] = v_plus
    return J, z_plus, z0


def impact_velocity_rows(
    rm: RobotModel, kinds: Sequence[str], q: FloatArray, v: FloatArray, z_config: FloatArray, rot: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The velocity rows of the impact maps, ``∂z⁺[10:20]/∂z`` (n, 10, 20), and the post-impact
    velocities z⁺[10:20] (n, 10) (arguments as for :func:`impact_maps`). The Pinocchio calls
    and Jr(ξ) (``pin.Jexp3``) per impact, the chart columns batched (:func:`_tangent_to_chart`)."""
    n = len(kinds)
    perm, foot_v = rm.perm, rm.foot_v
    dvp_dq = np.empty((n, 10, 10))
    dvp_dv = np.empty((n, 10, 10))
    v_plus = np.empty((n, 10))
    jr = np.empty((n, 3, 3))
    for i, kind in enumerate(kinds):
        if kind == TOUCHDOWN:
            v_plus[i] = pin.impulseDynamics(
                rm.model, rm.data, q[i], v[i], rm.contact_models, rm.contact_datas, 0.0, rm.prox_settings
            )
            pin.computeImpulseDynamicsDerivatives(
                rm.model, rm.data, rm.contact_models, rm.contact_datas, 0.0, rm.prox_settings
            )
            dvp_dq[i] = rm.data.ddq_dq
            dvp_dv[i] = rm.data.ddq_dv + _EYE10
        else:  # LIFTOFF
            dy_dq = pin.computeABADerivatives(
                rm.model_zero_gravity, rm.data_zero_gravity, q[i], np.zeros(rm.nv), _foot_unit(rm)
            )[0]
            y = rm.data_zero_gravity.ddq
            y_over_s = y / y[foot_v]
            alpha = v[i, foot_v]
            v_plus[i] = v[i] - alpha * y_over_s
            dvp_dq[i] = alpha * (y_over_s[:, None] * dy_dq[foot_v] - dy_dq) / y[foot_v]
            dvp_dv[i] = _EYE10
            dvp_dv[i, :, foot_v] -= y_over_s
        jr[i] = pin.Jexp3(z_config[i, layout.XI])
    rows = np.empty((n, layout.VEL.stop - layout.VEL.start, layout.NZ))  # in z's order
    rows[:, :, layout.CONFIG] = _tangent_to_chart(rm, dvp_dq, rot, jr)[:, perm]
    rows[:, :, layout.VEL] = dvp_dv[:, perm][:, :, perm]
    return rows, v_plus[:, perm]


def _foot_unit(rm: RobotModel) -> FloatArray:
    """The unit generalized force on the foot joint (nv,)."""
    e = np.zeros(rm.nv)
    e[rm.foot_v] = 1.0
    return e
