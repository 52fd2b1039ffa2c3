r"""Hybrid dynamics of the hopper (paper Sect. II): two continuous modes, two guards,
two impact maps, and integrators.

Continuous dynamics, ``M(q) v̇ + C(q, v) = τ(q, v, u, f)`` (τ in :mod:`service.model`):

- **flight**: the free tree, ``v̇ = ABA(q, v, τ)``;
- **ground**: the foot contact point pinned by a 3D contact,
  ``[M Jᵀ; J 0] [v̇; −λ] = [τ − C; −J̇ v]`` (Pinocchio ``constraintDynamics``; J the
  contact point's world-aligned translation Jacobian; no Baumgarte stabilization).

Guards (zero sets, crossed in the stated direction):

- S_f (flight → ground): foot contact height ``h(q) = 0`` while descending (ḣ < 0);
- S_g (ground → flight): foot deflection ``ℓ = 0`` while extending (ℓ̇ < 0): the foot
  meets its hard stop.

Impact maps (the configuration is continuous, only v jumps):

- Δ_{f→g} (touchdown): impulse dynamics with the foot pinned and zero restitution,
  ``[M Jᵀ; J 0] [v⁺; −Λ] = [M v; 0]`` (Pinocchio ``impulseDynamics``, r = 0), so the
  contact point's velocity after impact is zero;
- Δ_{g→f} (lift-off): the foot–torso hard stop is a plastic impact on the ℓ joint:
  ``M (v⁺ − v) = e λ``, ``eᵀ v⁺ = 0`` (e selects ℓ̇), i.e.
  ``v⁺ = v − M⁻¹e (eᵀ M⁻¹ e)⁻¹ eᵀ v``; the impulse is internal, so the total linear
  momentum is conserved.

Integration: the Lie–Euler scheme on S³ × Rⁿ (semi-implicit: v first),
``v⁺ = v + v̇ dt``, ``p⁺ = p + R(q) v_lin⁺ dt``, ``q_torso⁺ = q_torso ⊗ exp(ω⁺ dt)``,
joints ``θ⁺ = θ + θ̇⁺ dt``, ``ℓ⁺ = ℓ + ℓ̇⁺ dt``. :func:`simulate` strings steps
together with the guards and impacts; :func:`flow` integrates one mode in a chart
with classical RK4 (the accurate reference used to check the discretization).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pinocchio as pin

from service import layout
from service.chart import dexp_inv, qv_from_z
from service.errors import ModelError
from service.model import FLIGHT, GROUND, LIFTOFF, TOUCHDOWN, FloatArray, RobotModel, check_mode

#: Name of the event when the foot meets its hard stop in flight (same map as lift-off).
HARD_STOP = "hard_stop"


def _check_u(u: FloatArray, where: str) -> FloatArray:
    arr = np.asarray(u, dtype=float)
    if arr.shape != (3,):
        raise ModelError(f"{where}: u must have shape (3,) (wheel torques, N·m), got {arr.shape}")
    return arr


def acceleration(
    rm: RobotModel, mode: str, q: FloatArray, v: FloatArray, u: FloatArray, foot_force_n: float
) -> FloatArray:
    """Generalized acceleration v̇ (nv,) in ``mode`` (flight: ABA; ground: constrained
    dynamics with the foot pinned); spring, damper and cable force inside τ."""
    check_mode(mode, "acceleration")
    q, v = rm.check_qv(q, v, "acceleration")
    tau = rm.generalized_force(q, v, _check_u(u, "acceleration"), foot_force_n)
    if mode == FLIGHT:
        return pin.aba(rm.model, rm.data, q, v, tau).copy()
    return pin.constraintDynamics(
        rm.model, rm.data, q, v, tau, rm.contact_models, rm.contact_datas, rm.prox_settings
    ).copy()


def contact_force(rm: RobotModel, q: FloatArray, v: FloatArray, u: FloatArray, foot_force_n: float) -> FloatArray:
    """Ground reaction force on the foot (N, world frame) in stance: Pinocchio's λ."""
    acceleration(rm, GROUND, q, v, u, foot_force_n)
    return np.asarray(rm.data.lambda_c, dtype=float).copy()


def integrate_configuration(rm: RobotModel, q: FloatArray, v: FloatArray, dt: float) -> FloatArray:
    """Lie–Euler configuration update: ``p + R(q) v_lin dt``, ``q_torso ⊗ exp(ω dt)``,
    joints advanced by their rates × dt."""
    q_next = pin.integrate(rm.model, q, v * dt)
    q_next[layout.Q_POS] = q[layout.Q_POS] + rm.rotation(q) @ v[layout.V_LIN] * dt
    return q_next


def step(
    rm: RobotModel, mode: str, q: FloatArray, v: FloatArray, u: FloatArray, foot_force_n: float, dt: float
) -> tuple[FloatArray, FloatArray]:
    """One semi-implicit Lie–Euler step of ``dt`` seconds in ``mode`` (no guards checked)."""
    if not dt > 0.0:
        raise ModelError(f"step: dt must be > 0 s, got {dt}")
    return advance(rm, q, v, acceleration(rm, mode, q, v, u, foot_force_n), dt)


def advance(rm: RobotModel, q: FloatArray, v: FloatArray, a: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    """The Lie–Euler update of :func:`step` given the acceleration ``a`` (nv,): ``v⁺ = v + a dt``,
    then :func:`integrate_configuration` with v⁺ (for callers that computed ``a`` themselves, e.g.
    with its derivatives)."""
    v_next = v + a * dt
    return integrate_configuration(rm, q, v_next, dt), v_next


def touchdown(rm: RobotModel, q: FloatArray, v: FloatArray) -> FloatArray:
    """Δ_{f→g}: velocity after the foot lands (impulse dynamics, foot pinned, zero restitution)."""
    q, v = rm.check_qv(q, v, "touchdown")
    return pin.impulseDynamics(
        rm.model, rm.data, q, v, rm.contact_models, rm.contact_datas, 0.0, rm.prox_settings
    ).copy()


def minv_column_foot(rm: RobotModel, q: FloatArray) -> FloatArray:
    """y = M(q)⁻¹ e (nv,), e the unit vector of ℓ̇: ABA of the gravity-free model at v = 0, τ = e."""
    e = np.zeros(rm.nv)
    e[rm.foot_v] = 1.0
    return pin.aba(rm.model_zero_gravity, rm.data_zero_gravity, q, np.zeros(rm.nv), e).copy()


def liftoff(rm: RobotModel, q: FloatArray, v: FloatArray) -> FloatArray:
    """Δ_{g→f}: velocity after the foot meets its hard stop,
    ``v⁺ = v − y ℓ̇ / yₗ`` with ``y = M⁻¹ e`` (so ℓ̇⁺ = 0, momentum conserved)."""
    q, v = rm.check_qv(q, v, "liftoff")
    y = minv_column_foot(rm, q)
    return v - y * (v[rm.foot_v] / y[rm.foot_v])


def guard_touchdown(rm: RobotModel, q: FloatArray, v: FloatArray) -> float:
    """S_f: the foot contact point's height (m, world z); touchdown when it reaches 0
    while the contact point descends."""
    return float(rm.foot_contact_position(q)[2])


def guard_liftoff(rm: RobotModel, q: FloatArray, v: FloatArray) -> float:
    """S_g: the foot deflection ℓ (m); lift-off when it reaches 0 while extending (ℓ̇ < 0)."""
    q, v = rm.check_qv(q, v, "guard_liftoff")
    return float(q[rm.foot_q])


def vector_field(
    rm: RobotModel,
    mode: str,
    z: FloatArray,
    u: FloatArray,
    foot_force_n: float,
    quat_base_wxyz: FloatArray,
) -> FloatArray:
    """ż (20,) in the chart about q̄ (eq. (8)/(11) before linearization):
    ``[R(q) v_lin, Jr(ξ)⁻¹ ω, θ̇, ℓ̇, v̇]`` with v̇ from :func:`acceleration`."""
    q, v = qv_from_z(rm, z, quat_base_wxyz)
    a = acceleration(rm, mode, q, v, u, foot_force_n)
    zdot = np.empty(layout.NZ)
    zdot[layout.P] = rm.rotation(q) @ v[layout.V_LIN]
    zdot[layout.XI] = dexp_inv(z[layout.XI]) @ v[layout.V_OMEGA]
    zdot[layout.JOINTS] = z[layout.CONFIG_RATES]
    zdot[layout.VEL] = a[rm.perm]
    return zdot


def flow(
    rm: RobotModel,
    mode: str,
    z: FloatArray,
    u: FloatArray,
    foot_force_n: float,
    quat_base_wxyz: FloatArray,
    duration: float,
    substeps: int,
) -> FloatArray:
    """z after ``duration`` s of ``mode`` (no guards), classical RK4 with ``substeps``
    steps of the chart vector field (global error O((duration/substeps)⁴))."""
    if substeps < 1 or not duration > 0.0:
        raise ModelError(f"flow: need duration > 0 and substeps >= 1, got {duration}, {substeps}")
    h = duration / substeps
    z = np.asarray(z, dtype=float).copy()
    for _ in range(substeps):
        k1 = vector_field(rm, mode, z, u, foot_force_n, quat_base_wxyz)
        k2 = vector_field(rm, mode, z + 0.5 * h * k1, u, foot_force_n, quat_base_wxyz)
        k3 = vector_field(rm, mode, z + 0.5 * h * k2, u, foot_force_n, quat_base_wxyz)
        k4 = vector_field(rm, mode, z + h * k3, u, foot_force_n, quat_base_wxyz)
        z = z + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return z


class HybridState(NamedTuple):
    """Result of :func:`simulate`: final mode and state, and the events ``(t, kind)`` seen."""

    mode: str
    q: FloatArray
    v: FloatArray
    events: list[tuple[float, str]]


def simulate(
    rm: RobotModel,
    mode: str,
    q: FloatArray,
    v: FloatArray,
    u: FloatArray,
    foot_force_n: float,
    duration: float,
    dt: float,
) -> HybridState:
    """Hybrid rollout with constant inputs: Lie–Euler steps of ``dt`` (the last one
    shortened to end at ``duration``), guards checked after every step.

    - flight: S_f crossed (contact height ≤ 0, contact point descending) → Δ_{f→g},
      mode ground; the foot reaching ℓ ≤ 0 while extending hits the hard stop:
      ℓ = 0 and the same map as Δ_{g→f} (event ``"hard_stop"``);
    - ground: S_g crossed (ℓ ≤ 0 with ℓ̇ < 0) → ℓ = 0, Δ_{g→f}, mode flight.

    Guard crossings are located to within one step. As in the MPC's hybrid model, the
    stance contact is bilateral (the foot leaves the ground only at S_g; the sign of the
    normal force and the friction cone are not checked).
    """
    check_mode(mode, "simulate")
    if not (duration > 0.0 and dt > 0.0):
        raise ModelError(f"simulate: duration and dt must be > 0 s, got {duration}, {dt}")
    q, v = rm.check_qv(q, v, "simulate")
    events: list[tuple[float, str]] = []
    t = 0.0
    while t < duration - 1e-12:
        h = min(dt, duration - t)
        q, v = step(rm, mode, q, v, u, foot_force_n, h)
        t += h
        if mode == FLIGHT:
            if guard_touchdown(rm, q, v) <= 0.0 and rm.foot_contact_velocity(q, v)[2] < 0.0:
                v = touchdown(rm, q, v)
                mode = GROUND
                events.append((t, TOUCHDOWN))
            elif q[rm.foot_q] < 0.0:
                q = q.copy()
                q[rm.foot_q] = 0.0
                if v[rm.foot_v] < 0.0:
                    v = liftoff(rm, q, v)
                    events.append((t, HARD_STOP))
        elif q[rm.foot_q] <= 0.0 and v[rm.foot_v] < 0.0:
            q = q.copy()
            q[rm.foot_q] = 0.0
            v = liftoff(rm, q, v)
            mode = FLIGHT
            events.append((t, LIFTOFF))
    return HybridState(mode, q, v, events)
