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

from service.errors import ModelError
from service.model import FloatArray, RobotModel, quat_wxyz_to_xyzw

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


def dexp_inv_and_derivative(xi: FloatArray, omega: FloatArray) -> tuple[FloatArray, FloatArray]:
    r"""``(Jr(ξ)⁻¹, D)`` with D = ∂(Jr(ξ)⁻¹ ω)/∂ξ (3×3 each, ω held fixed).

    From ``Jr⁻¹ ω = ω + ½ ξ×ω + c(θ) ξ×(ξ×ω)`` and ``ξ×(ξ×ω) = ξ (ξ·ω) − θ² ω =: g``::

        Jr⁻¹ = I + ½ [ξ]× + c(θ) (ξ ξᵀ − θ² I),
        D = −½ [ω]× + c(θ) ((ξ·ω) I + ξ ωᵀ − 2 ω ξᵀ) + (c'(θ)/θ) g ξᵀ.

    Valid for |ξ| < 2π (Jr is singular at 2π). Scalar arithmetic: ~3 µs.
    """
    x0, x1, x2 = float(xi[0]), float(xi[1]), float(xi[2])
    w0, w1, w2 = float(omega[0]), float(omega[1]), float(omega[2])
    t2 = x0 * x0 + x1 * x1 + x2 * x2
    c, dc = _c_and_dc_over_theta(math.sqrt(t2))
    xw = x0 * w0 + x1 * w1 + x2 * w2
    g0, g1, g2 = x0 * xw - t2 * w0, x1 * xw - t2 * w1, x2 * xw - t2 * w2
    diag = 1.0 - c * t2
    jinv = np.array(
        [
            [diag + c * x0 * x0, -0.5 * x2 + c * x0 * x1, 0.5 * x1 + c * x0 * x2],
            [0.5 * x2 + c * x1 * x0, diag + c * x1 * x1, -0.5 * x0 + c * x1 * x2],
            [-0.5 * x1 + c * x2 * x0, 0.5 * x0 + c * x2 * x1, diag + c * x2 * x2],
        ]
    )
    cxw = c * xw
    d = np.array(
        [
            [
                cxw + c * (x0 * w0 - 2.0 * w0 * x0) + dc * g0 * x0,
                0.5 * w2 + c * (x0 * w1 - 2.0 * w0 * x1) + dc * g0 * x1,
                -0.5 * w1 + c * (x0 * w2 - 2.0 * w0 * x2) + dc * g0 * x2,
            ],
            [
                -0.5 * w2 + c * (x1 * w0 - 2.0 * w1 * x0) + dc * g1 * x0,
                cxw + c * (x1 * w1 - 2.0 * w1 * x1) + dc * g1 * x1,
                0.5 * w0 + c * (x1 * w2 - 2.0 * w1 * x2) + dc * g1 * x2,
            ],
            [
                0.5 * w1 + c * (x2 * w0 - 2.0 * w2 * x0) + dc * g2 * x0,
                -0.5 * w0 + c * (x2 * w1 - 2.0 * w2 * x1) + dc * g2 * x1,
                cxw + c * (x2 * w2 - 2.0 * w2 * x2) + dc * g2 * x2,
            ],
        ]
    )
    return jinv, d


def chart_xi(quat_xyzw: FloatArray, quat_base_wxyz: FloatArray) -> FloatArray:
    """ξ = log(q̄⁻¹ ⊗ q) (rad, |ξ| ≤ π) of a Pinocchio quaternion (x, y, z, w) about q̄ (w, x, y, z)."""
    bw, bx, by, bz = (
        float(quat_base_wxyz[0]),
        float(quat_base_wxyz[1]),
        float(quat_base_wxyz[2]),
        float(quat_base_wxyz[3]),
    )
    qx, qy, qz, qw = float(quat_xyzw[0]), float(quat_xyzw[1]), float(quat_xyzw[2]), float(quat_xyzw[3])
    # conj(b) ⊗ q
    rel = np.array(
        [
            bw * qw + bx * qx + by * qy + bz * qz,
            bw * qx - bx * qw - by * qz + bz * qy,
            bw * qy + bx * qz - by * qw - bz * qx,
            bw * qz - bx * qy + by * qx - bz * qw,
        ]
    )
    return quat_log_wxyz(rel)


def z_from_qv(rm: RobotModel, q: FloatArray, v: FloatArray, quat_base_wxyz: FloatArray) -> FloatArray:
    """The chart state z (20,) of the Pinocchio state ``(q, v)`` about the base q̄:
    ``ξ = log(q̄⁻¹ ⊗ q)``, velocities reordered by ``rm.perm``."""
    q, v = rm.check_qv(q, v, "z_from_qv")
    qb = _base(quat_base_wxyz, "z_from_qv")
    z = np.empty(20)
    z[0:3] = q[0:3]
    z[3:6] = chart_xi(q[3:7], qb)
    z[6:9] = np.arctan2(q[rm.wheel_q + 1], q[rm.wheel_q])
    z[9] = q[rm.foot_q]
    z[10:20] = v[rm.perm]
    return z


def qv_from_z(rm: RobotModel, z: FloatArray, quat_base_wxyz: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The Pinocchio state ``(q (nq,), v (nv,))`` of the chart state z about q̄:
    ``q_torso = q̄ ⊗ exp(ξ)`` (any ξ, also |ξ| > π)."""
    z = np.asarray(z, dtype=float)
    if z.shape != (20,):
        raise ModelError(f"qv_from_z: z must have shape (20,), got {z.shape}")
    qb = _base(quat_base_wxyz, "qv_from_z")
    q = np.empty(rm.nq)
    q[0:3] = z[0:3]
    q[3:7] = quat_wxyz_to_xyzw(quat_mul_wxyz(qb, quat_exp_wxyz(z[3:6])))
    q[rm.wheel_q] = np.cos(z[6:9])
    q[rm.wheel_q + 1] = np.sin(z[6:9])
    q[rm.foot_q] = z[9]
    v = np.empty(rm.nv)
    v[rm.perm] = z[10:20]
    return q, v


def rebase(z: FloatArray, old_base_wxyz: FloatArray, new_base_wxyz: FloatArray) -> FloatArray:
    """The same physical state in the chart about ``new_base``:
    ``ξ' = log(q̄'⁻¹ ⊗ q̄ ⊗ exp(ξ))``; every other entry (including the body-frame
    velocities) is unchanged."""
    z = np.asarray(z, dtype=float)
    if z.shape != (20,):
        raise ModelError(f"rebase: z must have shape (20,), got {z.shape}")
    q_old = _base(old_base_wxyz, "rebase")
    q_new = _base(new_base_wxyz, "rebase")
    out = z.copy()
    quat = quat_mul_wxyz(q_old, quat_exp_wxyz(z[3:6]))
    out[3:6] = quat_log_wxyz(quat_mul_wxyz(quat_conj_wxyz(q_new), quat))
    return out
