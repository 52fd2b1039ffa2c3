r"""The exponential-coordinates chart of the MPC state (paper eq. (5)).

About a base orientation q̄ (unit quaternion, w x y z) the torso orientation is
written ``q = q̄ ⊗ exp(ξ)``, i.e. ``ξ = log(q̄⁻¹ ⊗ q)`` (rad, ``|ξ| ≤ π``). The MPC
state z ∈ R²⁰ (``docs/mpc-interface.md``)::

    z = [p (world, m), ξ (rad), θ₁..₃ (rad), ℓ (m), v_lin (body, m/s), ω (body, rad/s), θ̇₁..₃, ℓ̇]

Wheel angles come back in (−π, π] (Pinocchio stores cos θ, sin θ); the wheels are
axisymmetric, so nothing depends on their angle.

Kinematics in the chart (used by the linearization, eq. (8)/(11)): with the
right Jacobian ``Jr`` of exp (``exp(ξ + δ) ≈ exp(ξ) ⊗ exp(Jr(ξ) δ)``),
``q̇ = q ⊗ (0, ω/2)`` gives ``ω = Jr(ξ) ξ̇``, so

    ξ̇ = Jr(ξ)⁻¹ ω,      ṗ = R(q) v_lin.

A chart change ``dξ`` is the right tangent perturbation ``δ_rot = Jr(ξ) dξ`` of q;
a change ``dp`` of the world position is ``δ_lin = R(q)ᵀ dp`` in Pinocchio's
free-flyer tangent (body-frame linear part).
"""

from __future__ import annotations

import math

import numpy as np

from service import layout
from service.errors import ModelError
from service.model import FloatArray, RobotModel, quat_wxyz_to_xyzw, quat_xyzw_to_wxyz

#: Below this angle (rad) the coefficients of Jr⁻¹ and of its derivative switch to
#: their Taylor series (relative error < 1e-10 on both sides of the switch).
_SMALL_ANGLE = 0.1


def quat_mul_wxyz(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton product a ⊗ b of two quaternions (w, x, y, z)."""
    aw, ax, ay, az = float(a[0]), float(a[1]), float(a[2]), float(a[3])
    bw, bx, by, bz = float(b[0]), float(b[1]), float(b[2]), float(b[3])
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_conj_wxyz(a: FloatArray) -> FloatArray:
    """Conjugate (the inverse of a unit quaternion), w x y z."""
    return np.array([a[0], -a[1], -a[2], -a[3]], dtype=float)


def quat_exp_wxyz(phi: FloatArray) -> FloatArray:
    """exp(φ) = (cos(|φ|/2), sin(|φ|/2) φ/|φ|) for a rotation vector φ (rad)."""
    x, y, z = float(phi[0]), float(phi[1]), float(phi[2])
    theta = math.sqrt(x * x + y * y + z * z)
    half = 0.5 * theta
    # sin(θ/2)/θ with its Taylor series near 0 (exact to rounding below 1e-4).
    s = 0.5 - theta * theta / 48.0 if theta < 1e-4 else math.sin(half) / theta
    return np.array([math.cos(half), s * x, s * y, s * z])


def quat_log_wxyz(a: FloatArray) -> FloatArray:
    """log of a unit quaternion (w, x, y, z): the rotation vector with |φ| ≤ π
    (``a`` is first moved to the w ≥ 0 hemisphere)."""
    w, x, y, z = float(a[0]), float(a[1]), float(a[2]), float(a[3])
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    # φ = 2 atan2(|v|, w) v/|v|; near |v| = 0 the factor is 2/w (1 − |v|²/(3 w²)).
    k = 2.0 / w * (1.0 - n * n / (3.0 * w * w)) if n < 1e-6 else 2.0 * math.atan2(n, w) / n
    return np.array([k * x, k * y, k * z])


def _base(quat_base_wxyz: FloatArray, where: str) -> FloatArray:
    qb = np.asarray(quat_base_wxyz, dtype=float)
    if qb.shape != (4,):
        raise ModelError(f"{where}: quat_base_wxyz must have shape (4,), got {qb.shape}")
    norm = float(np.linalg.norm(qb))
    if abs(norm - 1.0) > 1e-6:
        raise ModelError(f"{where}: quat_base_wxyz {qb} is not a unit quaternion (|q| = {norm:.9g})")
    return qb / norm


def dexp_inv(xi: FloatArray) -> FloatArray:
    """Jr(ξ)⁻¹ = I + ½ K + c(θ) K², K = [ξ]×, θ = |ξ|, c(θ) = 1/θ² − cot(θ/2)/(2θ) (3×3)."""
    xi = np.asarray(xi, dtype=float)
    c, _ = _c_and_dc_over_theta(float(np.linalg.norm(xi)))
    k = _skew(xi)
    return np.eye(3) + 0.5 * k + c * (k @ k)


def _c_and_dc_over_theta(theta: float) -> tuple[float, float]:
    """c(θ) = 1/θ² − cot(θ/2)/(2θ) and c'(θ)/θ, with
    c'(θ) = −2/θ³ + 1/(4θ sin²(θ/2)) + cot(θ/2)/(2θ²); series below ``_SMALL_ANGLE``:
    c = 1/12 + θ²/720 + θ⁴/30240 + …,  c'/θ = 1/360 + θ²/7560 + θ⁴/201600 + …"""
    if theta < _SMALL_ANGLE:
        t2 = theta * theta
        return 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0, 1.0 / 360.0 + t2 / 7560.0 + t2 * t2 / 201600.0
    half = 0.5 * theta
    cot = math.cos(half) / math.sin(half)
    s2 = math.sin(half) ** 2
    c = 1.0 / theta**2 - cot / (2.0 * theta)
    dc = -2.0 / theta**3 + 1.0 / (4.0 * theta * s2) + cot / (2.0 * theta**2)
    return c, dc / theta


def _skew(w: FloatArray) -> FloatArray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _c_and_dc_over_theta_batch(theta: FloatArray) -> tuple[FloatArray, FloatArray]:
    """:func:`_c_and_dc_over_theta` for an array of angles (same formulas and switch)."""
    small = theta < _SMALL_ANGLE
    if small.all():  # the common case (orientations near their chart's base): the series only
        t2 = theta * theta
        return 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0, 1.0 / 360.0 + t2 / 7560.0 + t2 * t2 / 201600.0
    t = np.where(small, 1.0, theta)
    inv_t = 1.0 / t
    inv_t2 = inv_t * inv_t
    sin_half = np.sin(0.5 * t)
    half_cot_over_t = 0.5 * np.cos(0.5 * t) / sin_half * inv_t
    c = inv_t2 - half_cot_over_t
    dc = (-2.0 * inv_t2 + 0.25 / (sin_half * sin_half) + half_cot_over_t) * inv_t2
    if small.any():
        t2 = theta[small] ** 2
        c[small] = 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0
        dc[small] = 1.0 / 360.0 + t2 / 7560.0 + t2 * t2 / 201600.0
    return c, dc


#: vec([e_k]×) for k = 0, 1, 2: ``[w]× = (w @ _SKEW_BASIS).reshape(3, 3)``.
_SKEW_BASIS = np.array(
    [
        [0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0],
        [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    ]
)


def skew_batch(w: FloatArray) -> FloatArray:
    """[w]× for a stack of vectors (n, 3) → (n, 3, 3)."""
    return (w @ _SKEW_BASIS).reshape(-1, 3, 3)


def dexp_inv_and_derivative(xi: FloatArray, omega: FloatArray) -> tuple[FloatArray, FloatArray]:
    r"""``(Jr(ξ)⁻¹, D)`` with D = ∂(Jr(ξ)⁻¹ ω)/∂ξ (ω held fixed), for stacks ξ, ω of shape
    (n, 3); returns two (n, 3, 3) stacks.

    From ``Jr⁻¹ ω = ω + ½ ξ×ω + c(θ) ξ×(ξ×ω)`` and ``ξ×(ξ×ω) = ξ (ξ·ω) − θ² ω =: g``::

        Jr⁻¹ = (1 − c θ²) I + ½ [ξ]× + c ξ ξᵀ,
        D = c (ξ·ω) I − ½ [ω]× + c ξ ωᵀ + (c'(θ)/θ g − 2 c ω) ξᵀ,

    with ``c(θ) = 1/θ² − cot(θ/2)/(2θ)``. Valid for |ξ| < 2π (Jr is singular at 2π).
    """
    xi = np.asarray(xi, dtype=float)
    omega = np.asarray(omega, dtype=float)
    n = xi.shape[0]
    t2 = np.vecdot(xi, xi)
    xw = np.vecdot(xi, omega)
    c, dc = _c_and_dc_over_theta_batch(np.sqrt(t2))
    cxi = c[:, None] * xi
    h = dc[:, None] * (xi * xw[:, None] - omega * t2[:, None]) - 2.0 * c[:, None] * omega
    jinv = cxi[:, :, None] * xi[:, None, :]
    d = cxi[:, :, None] * omega[:, None, :] + h[:, :, None] * xi[:, None, :]
    skews = (np.concatenate([0.5 * xi, -0.5 * omega]).reshape(2 * n, 3) @ _SKEW_BASIS).reshape(2, n, 3, 3)
    jinv += skews[0]
    d += skews[1]
    # diagonals through strided views (both stacks are fresh, contiguous arrays)
    jinv.reshape(n, 9)[:, ::4] += (1.0 - c * t2)[:, None]
    d.reshape(n, 9)[:, ::4] += (c * xw)[:, None]
    return jinv, d


def chart_jacobians(xi: FloatArray, omega: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    r"""``(Jr(ξ), Jr(ξ)⁻¹, D)`` for stacks ξ, ω (n, 3): Jr (Pinocchio's ``Jexp3`` per row) and
    :func:`dexp_inv_and_derivative` in one pass over shared θ, ``[ξ]×`` and ``ξ ξᵀ`` (the
    linearization's hot path; tests check equality with both)::

        Jr = (1 − b θ²) I − a [ξ]× + b ξ ξᵀ,   a = (1 − cos θ)/θ²,  b = (θ − sin θ)/θ³

    (Taylor series below 1e-3 rad), Jr⁻¹ and D as in :func:`dexp_inv_and_derivative`.
    """
    n = xi.shape[0]
    t2 = np.vecdot(xi, xi)
    xw = np.vecdot(xi, omega)
    theta = np.sqrt(t2)
    small = theta < 1e-3
    t = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(t)) / (t * t))
    b = np.where(small, 1.0 / 6.0 - t2 / 120.0, (t - np.sin(t)) / (t * t * t))
    c, dc = _c_and_dc_over_theta_batch(theta)
    outer = xi[:, :, None] * xi[:, None, :]
    skews = (np.concatenate([xi, omega]) @ _SKEW_BASIS).reshape(2, n, 3, 3)  # [ξ]×, [ω]×
    jr = b[:, None, None] * outer - a[:, None, None] * skews[0]
    jinv = c[:, None, None] * outer + 0.5 * skews[0]
    h = dc[:, None] * (xi * xw[:, None] - omega * t2[:, None]) - 2.0 * c[:, None] * omega
    d = (c[:, None] * xi)[:, :, None] * omega[:, None, :] + h[:, :, None] * xi[:, None, :] - 0.5 * skews[1]
    # diagonals through strided views (fresh, contiguous stacks)
    jr.reshape(n, 9)[:, ::4] += (1.0 - b * t2)[:, None]
    jinv.reshape(n, 9)[:, ::4] += (1.0 - c * t2)[:, None]
    d.reshape(n, 9)[:, ::4] += (c * xw)[:, None]
    return jr, jinv, d


def _conj_base_product_tensor() -> FloatArray:
    """T (16, 4) with ``vec(b ⊗ qᵀ) @ T = conj(b) ⊗ q`` for b in (w, x, y, z) and q in
    Pinocchio's (x, y, z, w) order (the result in w, x, y, z)."""
    t = np.zeros((4, 4, 4))
    basis = np.eye(4)
    for j in range(4):
        for k in range(4):
            q_wxyz = np.roll(basis[k], 1)  # q's (x, y, z, w) slot k as a (w, x, y, z) vector
            t[j, k] = quat_mul_wxyz(quat_conj_wxyz(basis[j]), q_wxyz)
    return t.reshape(16, 4)


_CONJ_BASE_PRODUCT = _conj_base_product_tensor()


def chart_xi_batch(quat_xyzw: FloatArray, quat_base_wxyz: FloatArray) -> FloatArray:
    """ξ = log(q̄⁻¹ ⊗ q) (rad, |ξ| ≤ π) for stacks of Pinocchio quaternions (n, 4; x y z w)
    and bases (n, 4; w x y z) → (n, 3)."""
    n = quat_xyzw.shape[0]
    rel = (quat_base_wxyz[:, :, None] * quat_xyzw[:, None, :]).reshape(n, 16) @ _CONJ_BASE_PRODUCT
    rel *= np.where(rel[:, :1] < 0.0, -1.0, 1.0)  # w ≥ 0 hemisphere
    w = rel[:, 0]
    vec = rel[:, 1:4]
    norm = np.sqrt(np.vecdot(vec, vec))
    k = 2.0 * np.arctan2(norm, w) / np.where(norm < 1e-6, 1.0, norm)
    tiny = norm < 1e-6
    if tiny.any():
        wt, nt = w[tiny], norm[tiny]
        k[tiny] = 2.0 / wt * (1.0 - nt * nt / (3.0 * wt * wt))
    return vec * k[:, None]


def rotation_batch(quat_xyzw: FloatArray) -> FloatArray:
    """R(q) (n, 3, 3), body → world, of a stack of unit quaternions (n, 4; x y z w):
    ``R = (w² − |v|²) I + 2 v vᵀ + 2 w [v]×``."""
    vec = quat_xyzw[:, 0:3]
    w = quat_xyzw[:, 3]
    out = 2.0 * vec[:, :, None] * vec[:, None, :]
    out += ((2.0 * w)[:, None] * vec @ _SKEW_BASIS).reshape(-1, 3, 3)
    out.reshape(-1, 9)[:, ::4] += (w * w - np.vecdot(vec, vec))[:, None]  # the diagonal (a view)
    return out


def chart_xi(quat_xyzw: FloatArray, quat_base_wxyz: FloatArray) -> FloatArray:
    """ξ = log(q̄⁻¹ ⊗ q) (rad, |ξ| ≤ π) of a Pinocchio quaternion (x, y, z, w) about q̄ (w, x, y, z)."""
    return quat_log_wxyz(quat_mul_wxyz(quat_conj_wxyz(quat_base_wxyz), quat_xyzw_to_wxyz(quat_xyzw)))


def z_from_qv(rm: RobotModel, q: FloatArray, v: FloatArray, quat_base_wxyz: FloatArray) -> FloatArray:
    """The chart state z (20,) of the Pinocchio state ``(q, v)`` about the base q̄:
    ``ξ = log(q̄⁻¹ ⊗ q)``, velocities reordered by ``rm.perm``."""
    q, v = rm.check_qv(q, v, "z_from_qv")
    qb = _base(quat_base_wxyz, "z_from_qv")
    z = np.empty(layout.NZ)
    z[layout.P] = q[layout.Q_POS]
    z[layout.XI] = chart_xi(q[layout.Q_QUAT], qb)
    z[layout.THETA] = np.arctan2(q[rm.wheel_q + 1], q[rm.wheel_q])
    z[layout.ELL] = q[rm.foot_q]
    z[layout.VEL] = v[rm.perm]
    return z


def qv_from_z(rm: RobotModel, z: FloatArray, quat_base_wxyz: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The Pinocchio state ``(q (nq,), v (nv,))`` of the chart state z about q̄:
    ``q_torso = q̄ ⊗ exp(ξ)`` (any ξ, also |ξ| > π)."""
    z = np.asarray(z, dtype=float)
    if z.shape != (layout.NZ,):
        raise ModelError(f"qv_from_z: z must have shape ({layout.NZ},), got {z.shape}")
    qb = _base(quat_base_wxyz, "qv_from_z")
    q = np.empty(rm.nq)
    q[layout.Q_POS] = z[layout.P]
    q[layout.Q_QUAT] = quat_wxyz_to_xyzw(quat_mul_wxyz(qb, quat_exp_wxyz(z[layout.XI])))
    q[rm.wheel_q] = np.cos(z[layout.THETA])
    q[rm.wheel_q + 1] = np.sin(z[layout.THETA])
    q[rm.foot_q] = z[layout.ELL]
    v = np.empty(rm.nv)
    v[rm.perm] = z[layout.VEL]
    return q, v


def rebase(z: FloatArray, old_base_wxyz: FloatArray, new_base_wxyz: FloatArray) -> FloatArray:
    """The same physical state in the chart about ``new_base``:
    ``ξ' = log(q̄'⁻¹ ⊗ q̄ ⊗ exp(ξ))``; every other entry (including the body-frame
    velocities) is unchanged."""
    z = np.asarray(z, dtype=float)
    if z.shape != (layout.NZ,):
        raise ModelError(f"rebase: z must have shape ({layout.NZ},), got {z.shape}")
    q_old = _base(old_base_wxyz, "rebase")
    q_new = _base(new_base_wxyz, "rebase")
    out = z.copy()
    quat = quat_mul_wxyz(q_old, quat_exp_wxyz(z[layout.XI]))
    out[layout.XI] = quat_log_wxyz(quat_mul_wxyz(quat_conj_wxyz(q_new), quat))
    return out
