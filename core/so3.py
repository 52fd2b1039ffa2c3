r"""The S³/SO(3) toolkit: unit quaternions, rotation matrices, rotation vectors.

numpy and :mod:`math` only (the low level imports it on the robot's small
computer, without Pinocchio), written for scalar use at 1 kHz: components are
unpacked into Python floats, the math is done with :mod:`math`, and one small
array is built per result.

Conventions (binding, ``docs/CONVENTIONS.md``; identical to Pinocchio's
``exp3``/``log3``/``Jexp3``/``Jlog3``):

- A quaternion is a float array of shape (4,) in **w, x, y, z** order
  (``q = w + x i + y j + z k``); names carry the order (``_wxyz``).
  Pinocchio's free-flyer uses x, y, z, w: convert with :func:`quat_wxyz_to_xyzw`
  and :func:`quat_xyzw_to_wxyz` at that boundary only.
- Hamilton product, ``i² = j² = k² = ijk = −1``:
  ``p ⊗ q = (p_w q_w − p_v·q_v,  p_w q_v + q_w p_v + p_v × q_v)``.
- ``q`` maps body → world: ``v_world = R(q) v_body = q ⊗ (0, v_body) ⊗ q*``.
- Tangent vectors are rotation vectors ``φ = θ n`` (rad; unit axis ``n``, angle
  ``θ = |φ|``) and

      exp(φ) = (cos(θ/2), sin(θ/2) φ/θ) ∈ S³,
      R(exp(φ)) = I + (sin θ/θ) [φ]× + ((1 − cos θ)/θ²) [φ]×²     (Rodrigues).

  ``log`` inverts ``exp`` on the double cover: it returns ``|φ| ≤ π`` after moving
  ``q`` to the ``w ≥ 0`` hemisphere, ``φ = 2 atan2(|q_v|, q_w) q_v/|q_v|``, so
  ``exp(log(q)) = ±q`` and ``log(exp(φ)) = φ`` for ``|φ| < π``.
- Lie–Euler on S³ with a body-frame angular velocity ``ω`` (rad/s):
  ``q⁺ = q ⊗ exp(ω dt)``.
- Right Jacobian ``Jr(φ)``: ``exp(φ + δ) ≈ exp(φ) ⊗ exp(Jr(φ) δ)``; left Jacobian
  ``Jl(φ)``: ``exp(φ + δ) ≈ exp(Jl(φ) δ) ⊗ exp(φ)``. With ``θ = |φ|``, ``K = [φ]×``:

      Jr(φ)   = I − ((1 − cos θ)/θ²) K + ((θ − sin θ)/θ³) K²
      Jl(φ)   = I + ((1 − cos θ)/θ²) K + ((θ − sin θ)/θ³) K²  = Jr(−φ) = R(φ) Jr(φ)
      Jr⁻¹(φ) = I + ½ K + (1/θ² − cot(θ/2)/(2θ)) K²
      Jl⁻¹(φ) = I − ½ K + (1/θ² − cot(θ/2)/(2θ)) K²

  (Pinocchio: ``Jexp3 = Jr``, ``Jlog3 = Jr⁻¹``). The inverses are singular at
  ``θ = 2π k`` (k ≥ 1), where ``cot(θ/2)`` diverges; for ``|φ| ≤ π`` (every
  output of ``log``) they are well conditioned.

Every ratio with a removable singularity at ``θ = 0`` switches to its Taylor
series below a small angle, so all functions are exact to rounding at ``φ = 0``.
Internally the matrix forms use ``K² = φ φᵀ − θ² I``, so every 3×3 result here is
``α I + β K + γ φ φᵀ`` for three scalars.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from core.errors import CoreError

FloatArray = npt.NDArray[np.float64]

#: Below this angle θ (rad) the ratios of θ switch to their Taylor series; the
#: first omitted term is below 1e-17 relative there.
_TAYLOR_ANGLE_RAD = 1e-2
#: Below this |q_v|/q_w the atan(x)/x ratio in ``log`` uses its Taylor series.
_TAYLOR_RATIO = 1e-4
#: Below this cos(pitch) the roll–pitch–yaw decomposition is treated as gimbal-locked.
_GIMBAL_LOCK_COS = 1e-12


class So3Error(CoreError, ValueError):
    """A quaternion or rotation argument is unusable (zero, non-finite, out of range).

    The message names the function and the offending value.
    """


def _quat(w: float, x: float, y: float, z: float) -> FloatArray:
    """Pack four components (w, x, y, z) into a new float64 array of shape (4,)."""
    return np.array((w, x, y, z), dtype=np.float64)


def _alpha_i_beta_k_gamma_ppt(alpha: float, beta: float, gamma: float, x: float, y: float, z: float) -> FloatArray:
    """The 3×3 matrix ``α I + β [φ]× + γ φ φᵀ`` for ``φ = (x, y, z)``."""
    return np.array(
        (
            (alpha + gamma * x * x, -beta * z + gamma * x * y, beta * y + gamma * x * z),
            (beta * z + gamma * x * y, alpha + gamma * y * y, -beta * x + gamma * y * z),
            (-beta * y + gamma * x * z, beta * x + gamma * y * z, alpha + gamma * z * z),
        ),
        dtype=np.float64,
    )


def _sin_over_angle(theta: float) -> float:
    """``sin θ / θ`` (dimensionless), Taylor below the small-angle threshold."""
    if theta < _TAYLOR_ANGLE_RAD:
        t2 = theta * theta
        return 1.0 - t2 / 6.0 * (1.0 - t2 / 20.0 * (1.0 - t2 / 42.0))
    return math.sin(theta) / theta


def _one_minus_cos_over_angle_sq(theta: float) -> float:
    """``(1 − cos θ) / θ²`` (dimensionless), computed as ``2 sin²(θ/2)/θ²`` (no cancellation)."""
    if theta < _TAYLOR_ANGLE_RAD:
        t2 = theta * theta
        return 0.5 - t2 / 24.0 * (1.0 - t2 / 30.0 * (1.0 - t2 / 56.0))
    s = math.sin(0.5 * theta)
    return 2.0 * s * s / (theta * theta)


def _angle_minus_sin_over_angle_cube(theta: float) -> float:
    """``(θ − sin θ) / θ³`` (dimensionless), Taylor below the small-angle threshold."""
    if theta < _TAYLOR_ANGLE_RAD:
        t2 = theta * theta
        return 1.0 / 6.0 - t2 / 120.0 * (1.0 - t2 / 42.0)
    return (theta - math.sin(theta)) / (theta * theta * theta)


def _inverse_jacobian_coefficient(theta: float) -> float:
    """``1/θ² − cot(θ/2)/(2θ)`` (dimensionless), the K² coefficient of Jr⁻¹ and Jl⁻¹.

    Taylor ``1/12 + θ²/720 + θ⁴/30240`` near 0; diverges at θ = 2π.
    """
    if theta < _TAYLOR_ANGLE_RAD:
        t2 = theta * theta
        return 1.0 / 12.0 + t2 / 720.0 * (1.0 + t2 / 42.0)
    half = 0.5 * theta
    return 1.0 / (theta * theta) - math.cos(half) / (2.0 * theta * math.sin(half))


# ----------------------------------------------------------------------------- algebra


def quat_identity_wxyz() -> FloatArray:
    """The identity rotation ``(1, 0, 0, 0)`` (w, x, y, z), a new array."""
    return _quat(1.0, 0.0, 0.0, 0.0)


def quat_mul_wxyz(p: FloatArray, q: FloatArray) -> FloatArray:
    """Hamilton product ``p ⊗ q`` (both w, x, y, z): ``R(p ⊗ q) = R(p) R(q)``."""
    pw, px, py, pz = float(p[0]), float(p[1]), float(p[2]), float(p[3])
    qw, qx, qy, qz = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    return _quat(
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def quat_conj_wxyz(q: FloatArray) -> FloatArray:
    """Conjugate ``q* = (w, −x, −y, −z)``; the inverse rotation when ``|q| = 1``."""
    return _quat(float(q[0]), -float(q[1]), -float(q[2]), -float(q[3]))


def quat_inv_wxyz(q: FloatArray) -> FloatArray:
    """Multiplicative inverse ``q⁻¹ = q* / |q|²`` of any non-zero quaternion.

    Raises:
        So3Error: ``q`` is zero or not finite.
    """
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    n2 = w * w + x * x + y * y + z * z
    if not (n2 > 0.0 and math.isfinite(n2)):
        raise So3Error(f"quat_inv_wxyz: cannot invert quaternion {[w, x, y, z]} (|q|² = {n2})")
    return _quat(w / n2, -x / n2, -y / n2, -z / n2)


def quat_normalize_wxyz(q: FloatArray) -> FloatArray:
    """``q / |q|``, a unit quaternion (same hemisphere as ``q``).

    Raises:
        So3Error: ``q`` is zero or not finite.
    """
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    n = math.hypot(w, x, y, z)
    if not (n > 0.0 and math.isfinite(n)):
        raise So3Error(f"quat_normalize_wxyz: cannot normalize quaternion {[w, x, y, z]} (|q| = {n})")
    return _quat(w / n, x / n, y / n, z / n)


def quat_im_wxyz(q: FloatArray) -> FloatArray:
    """The vector part ``Im(q) = (x, y, z)`` (a new array).

    For a unit ``q = exp(φ)`` this is ``sin(|φ|/2) φ/|φ|`` — the attitude error
    of the low-level law ``u = −Kp Im(q_d* ⊗ q_a) − Kd (ω_a − ω_d) + u_ff``.
    """
    return np.array((q[1], q[2], q[3]), dtype=np.float64)


def quat_wxyz_to_xyzw(q: FloatArray) -> FloatArray:
    """Reorder (w, x, y, z) → (x, y, z, w), Pinocchio's free-flyer order."""
    return np.array((q[1], q[2], q[3], q[0]), dtype=np.float64)


def quat_xyzw_to_wxyz(q: FloatArray) -> FloatArray:
    """Reorder (x, y, z, w) → (w, x, y, z), this project's order."""
    return np.array((q[3], q[0], q[1], q[2]), dtype=np.float64)


def skew(v: FloatArray) -> FloatArray:
    """The cross-product matrix ``[v]×`` with ``[v]× u = v × u``."""
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return np.array(((0.0, -z, y), (z, 0.0, -x), (-y, x, 0.0)), dtype=np.float64)


def unskew(S: FloatArray) -> FloatArray:
    """The vector ``v`` of the antisymmetric part of ``S``: ``[v]× = (S − Sᵀ)/2``.

    Inverse of :func:`skew`; for a skew-symmetric ``S`` it is ``(S₂₁, S₀₂, S₁₀)``.
    """
    return np.array(
        (
            0.5 * (float(S[2, 1]) - float(S[1, 2])),
            0.5 * (float(S[0, 2]) - float(S[2, 0])),
            0.5 * (float(S[1, 0]) - float(S[0, 1])),
        ),
        dtype=np.float64,
    )


# ----------------------------------------------------------------------------- exp / log


def quat_exp_wxyz(phi: FloatArray) -> FloatArray:
    """``exp(φ) = (cos(θ/2), sin(θ/2) φ/θ)``, θ = |φ| (rad), a unit quaternion (w, x, y, z).

    ``sin(θ/2)/θ`` uses its Taylor series ``½ − θ²/48 + θ⁴/3840 − …`` near θ = 0.
    """
    x, y, z = float(phi[0]), float(phi[1]), float(phi[2])
    theta = math.hypot(x, y, z)
    half = 0.5 * theta
    s = 0.5 * _sin_over_angle(half)
    return _quat(math.cos(half), s * x, s * y, s * z)


def quat_log_wxyz(q: FloatArray) -> FloatArray:
    """``log(q)``: the rotation vector φ (rad) with ``|φ| ≤ π`` and ``exp(φ) = ±q/|q|``.

    ``q`` need not be unit (it is normalized) and may lie in either hemisphere
    (it is moved to ``w ≥ 0``): ``φ = 2 atan2(|q_v|, q_w) q_v/|q_v|``. The
    ``atan2`` form stays accurate both near the identity (where the ratio uses
    ``(2/q_w)(1 − r²/3 + r⁴/5)``, ``r = |q_v|/q_w``) and near θ = π (q_w ≈ 0).

    Raises:
        So3Error: ``q`` is zero or not finite.
    """
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    norm = math.hypot(w, x, y, z)
    if not (norm > 0.0 and math.isfinite(norm)):
        raise So3Error(f"quat_log_wxyz: cannot take the log of quaternion {[w, x, y, z]} (|q| = {norm})")
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    vec_norm = math.hypot(x, y, z)
    if vec_norm < _TAYLOR_RATIO * w:
        r2 = (vec_norm / w) ** 2
        scale = 2.0 / w * (1.0 - r2 / 3.0 + r2 * r2 / 5.0)
    else:
        scale = 2.0 * math.atan2(vec_norm, w) / vec_norm
    return np.array((scale * x, scale * y, scale * z), dtype=np.float64)


def so3_exp(phi: FloatArray) -> FloatArray:
    """Rodrigues: ``R = exp([φ]×) = cos θ I + (sin θ/θ) [φ]× + ((1 − cos θ)/θ²) φ φᵀ``, θ = |φ| (rad)."""
    x, y, z = float(phi[0]), float(phi[1]), float(phi[2])
    theta = math.hypot(x, y, z)
    return _alpha_i_beta_k_gamma_ppt(
        math.cos(theta), _sin_over_angle(theta), _one_minus_cos_over_angle_sq(theta), x, y, z
    )


def so3_log(R: FloatArray) -> FloatArray:
    """The rotation vector φ (rad, ``|φ| ≤ π``) with ``so3_exp(φ) = R``.

    Goes through :func:`matrix_to_quat_wxyz` (Shepperd) and :func:`quat_log_wxyz`,
    which stays accurate near θ = π where the trace formula ``acos((tr R − 1)/2)``
    and the antisymmetric part ``(R − Rᵀ)/2`` both lose the axis.
    """
    return quat_log_wxyz(matrix_to_quat_wxyz(R))


# ----------------------------------------------------------------------------- Jacobians


def right_jacobian(phi: FloatArray) -> FloatArray:
    """``Jr(φ) = I − ((1 − cos θ)/θ²) [φ]× + ((θ − sin θ)/θ³) [φ]×²`` (Pinocchio's ``Jexp3``).

    ``exp(φ + δ) ≈ exp(φ) ⊗ exp(Jr(φ) δ)``; equivalently the body angular
    velocity of ``exp(φ(t))`` is ``Jr(φ) φ̇``.
    """
    x, y, z = float(phi[0]), float(phi[1]), float(phi[2])
    theta = math.hypot(x, y, z)
    c = _angle_minus_sin_over_angle_cube(theta)
    return _alpha_i_beta_k_gamma_ppt(1.0 - c * theta * theta, -_one_minus_cos_over_angle_sq(theta), c, x, y, z)


def left_jacobian(phi: FloatArray) -> FloatArray:
    """``Jl(φ) = I + ((1 − cos θ)/θ²) [φ]× + ((θ − sin θ)/θ³) [φ]×² = Jr(−φ) = R(φ) Jr(φ)``.

    ``exp(φ + δ) ≈ exp(Jl(φ) δ) ⊗ exp(φ)``; the world angular velocity of
    ``exp(φ(t))`` is ``Jl(φ) φ̇``.
    """
    x, y, z = float(phi[0]), float(phi[1]), float(phi[2])
    theta = math.hypot(x, y, z)
    c = _angle_minus_sin_over_angle_cube(theta)
    return _alpha_i_beta_k_gamma_ppt(1.0 - c * theta * theta, _one_minus_cos_over_angle_sq(theta), c, x, y, z)


def right_jacobian_inv(phi: FloatArray) -> FloatArray:
    """``Jr⁻¹(φ) = I + ½ [φ]× + (1/θ² − cot(θ/2)/(2θ)) [φ]×²`` (Pinocchio's ``Jlog3``).

    ``log(exp(φ) ⊗ exp(δ)) ≈ φ + Jr⁻¹(φ) δ``. Singular at ``|φ| = 2π k`` (k ≥ 1):
    ``cot(θ/2)`` diverges there and the result is meaningless (inf/nan) at and
    near those angles; well conditioned for ``|φ| ≤ π``.
    """
    x, y, z = float(phi[0]), float(phi[1]), float(phi[2])
    theta = math.hypot(x, y, z)
    c = _inverse_jacobian_coefficient(theta)
    return _alpha_i_beta_k_gamma_ppt(1.0 - c * theta * theta, 0.5, c, x, y, z)


def left_jacobian_inv(phi: FloatArray) -> FloatArray:
    """``Jl⁻¹(φ) = I − ½ [φ]× + (1/θ² − cot(θ/2)/(2θ)) [φ]×² = Jr⁻¹(−φ)``.

    ``log(exp(δ) ⊗ exp(φ)) ≈ φ + Jl⁻¹(φ) δ``. Singular at ``|φ| = 2π k`` (k ≥ 1),
    like :func:`right_jacobian_inv`.
    """
    x, y, z = float(phi[0]), float(phi[1]), float(phi[2])
    theta = math.hypot(x, y, z)
    c = _inverse_jacobian_coefficient(theta)
    return _alpha_i_beta_k_gamma_ppt(1.0 - c * theta * theta, -0.5, c, x, y, z)


# ----------------------------------------------------------------------------- matrices, vectors


def quat_to_matrix_wxyz(q: FloatArray) -> FloatArray:
    """The rotation matrix ``R(q)`` (body → world) of ``q/|q|``.

    With ``s = 2/|q|²``: ``R = I + s (w [q_v]× + [q_v]×²)``, i.e. ``R₀₀ = 1 − s(y² + z²)``,
    ``R₀₁ = s(xy − wz)``, … A non-unit ``q`` gives the rotation of ``q/|q|``.

    Raises:
        So3Error: ``q`` is zero or not finite.
    """
    return np.array(quat_to_matrix_rows_wxyz(float(q[0]), float(q[1]), float(q[2]), float(q[3])), dtype=np.float64)


def quat_to_matrix_rows_wxyz(
    w: float, x: float, y: float, z: float
) -> tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]:
    """The rows of :func:`quat_to_matrix_wxyz` of (w, x, y, z), as Python floats (the same arithmetic).

    Raises:
        So3Error: the quaternion is zero or not finite.
    """
    n2 = w * w + x * x + y * y + z * z
    if not (n2 > 0.0 and math.isfinite(n2)):
        raise So3Error(f"quat_to_matrix_wxyz: quaternion {[w, x, y, z]} has no rotation (|q|² = {n2})")
    s = 2.0 / n2
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz = s * x * y, s * x * z, s * y * z
    wx, wy, wz = s * w * x, s * w * y, s * w * z
    return (
        (1.0 - yy - zz, xy - wz, xz + wy),
        (xy + wz, 1.0 - xx - zz, yz - wx),
        (xz - wy, yz + wx, 1.0 - xx - yy),
    )


def matrix_to_quat_wxyz(R: FloatArray) -> FloatArray:
    """The unit quaternion (w, x, y, z), ``w ≥ 0``, of a rotation matrix (Shepperd's method).

    Picks the largest of ``4w² − 1 = tr R`` and ``4x² − 1``, ``4y² − 1``, ``4z² − 1``
    (``= 2R_ii − tr R``), takes that component from a square root and the others from
    sums/differences of off-diagonal pairs divided by it — never dividing by a small
    number. The result is normalized, so a slightly non-orthogonal ``R`` still gives
    a unit quaternion.

    Raises:
        So3Error: ``R`` has non-finite entries.
    """
    r00, r01, r02 = float(R[0, 0]), float(R[0, 1]), float(R[0, 2])
    r10, r11, r12 = float(R[1, 0]), float(R[1, 1]), float(R[1, 2])
    r20, r21, r22 = float(R[2, 0]), float(R[2, 1]), float(R[2, 2])
    trace = r00 + r11 + r22
    if not math.isfinite(trace + r01 + r02 + r10 + r12 + r20 + r21):
        raise So3Error(f"matrix_to_quat_wxyz: rotation matrix has non-finite entries: {np.asarray(R).tolist()}")
    if trace >= r00 and trace >= r11 and trace >= r22:
        t = 2.0 * math.sqrt(max(1.0 + trace, 0.0))
        w, x, y, z = 0.25 * t, (r21 - r12) / t, (r02 - r20) / t, (r10 - r01) / t
    elif r00 >= r11 and r00 >= r22:
        t = 2.0 * math.sqrt(max(1.0 + r00 - r11 - r22, 0.0))
        w, x, y, z = (r21 - r12) / t, 0.25 * t, (r01 + r10) / t, (r02 + r20) / t
    elif r11 >= r22:
        t = 2.0 * math.sqrt(max(1.0 - r00 + r11 - r22, 0.0))
        w, x, y, z = (r02 - r20) / t, (r01 + r10) / t, 0.25 * t, (r12 + r21) / t
    else:
        t = 2.0 * math.sqrt(max(1.0 - r00 - r11 + r22, 0.0))
        w, x, y, z = (r10 - r01) / t, (r02 + r20) / t, (r12 + r21) / t, 0.25 * t
    n = math.hypot(w, x, y, z)
    if w < 0.0:
        n = -n
    return _quat(w / n, x / n, y / n, z / n)


def quat_rotate_wxyz(q: FloatArray, v: FloatArray) -> FloatArray:
    """``R(q) v`` without forming R: ``v + s (w (q_v × v) + q_v × (q_v × v))``, ``s = 2/|q|²``.

    Raises:
        So3Error: ``q`` is zero or not finite.
    """
    return np.array(quat_rotate_floats_wxyz(q, float(v[0]), float(v[1]), float(v[2])), dtype=np.float64)


def quat_rotate_floats_wxyz(q: FloatArray, vx: float, vy: float, vz: float) -> tuple[float, float, float]:
    """:func:`quat_rotate_wxyz` of the vector ``(vx, vy, vz)`` as three floats (no arrays, same bits).

    Raises:
        So3Error: ``q`` is zero or not finite.
    """
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    n2 = w * w + x * x + y * y + z * z
    if not (n2 > 0.0 and math.isfinite(n2)):
        raise So3Error(f"quat_rotate_wxyz: quaternion {[w, x, y, z]} has no rotation (|q|² = {n2})")
    s = 2.0 / n2
    cx, cy, cz = y * vz - z * vy, z * vx - x * vz, x * vy - y * vx
    ccx, ccy, ccz = y * cz - z * cy, z * cx - x * cz, x * cy - y * cx
    return vx + s * (w * cx + ccx), vy + s * (w * cy + ccy), vz + s * (w * cz + ccz)


# ----------------------------------------------------------------------------- motion


def quat_integrate_wxyz(q: FloatArray, omega_body: FloatArray, dt: float) -> FloatArray:
    """Lie–Euler step ``q⁺ = q ⊗ exp(ω_body dt)``, normalized.

    ``omega_body`` is the body-frame angular velocity (rad/s), ``dt`` the step (s).
    Exact for ``ω_body`` constant over the step; the final normalization only
    removes rounding drift (and the scale of a non-unit ``q``).

    Raises:
        So3Error: the product is zero or not finite.
    """
    return quat_normalize_wxyz(
        quat_mul_wxyz(q, quat_exp_wxyz(np.array((omega_body[0] * dt, omega_body[1] * dt, omega_body[2] * dt))))
    )


def quat_slerp_wxyz(q0: FloatArray, q1: FloatArray, s: float) -> FloatArray:
    """Shortest-path spherical interpolation ``q0 ⊗ exp(s · log(q0⁻¹ ⊗ q1))``, ``s ∈ [0, 1]``.

    ``log`` picks the ``w ≥ 0`` hemisphere of ``q0⁻¹ ⊗ q1``, so the path is the
    geodesic of angle ``≤ π`` whichever sign ``q1`` has; the angular speed is
    constant in ``s``. The result is continuous from ``q0`` (same hemisphere): at
    ``s = 1`` it equals ``±q1/|q1|``. The log form needs no special case for nearly
    equal quaternions (its small-angle series takes over). Inputs are normalized.

    Raises:
        So3Error: ``s`` is outside [0, 1] or a quaternion is zero or not finite.
    """
    if not 0.0 <= s <= 1.0:
        raise So3Error(f"quat_slerp_wxyz: interpolation parameter s = {s} is outside [0, 1]")
    return quat_slerp_at_wxyz(quat_slerp_arc_wxyz(q0, q1), s)


def quat_slerp_arc_wxyz(q0: FloatArray, q1: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The arc :func:`quat_slerp_wxyz` follows from ``q0`` to ``q1``: ``(q0/|q0|, log(q0⁻¹ ⊗ q1))``
    (the start, unit wxyz, and the rotation vector of the turn, rad). It depends on the two knots only:
    one arc serves every ``s`` of :func:`quat_slerp_at_wxyz` with the bits of :func:`quat_slerp_wxyz`.

    Raises:
        So3Error: a quaternion is zero or not finite.
    """
    q0_unit = quat_normalize_wxyz(q0)
    return q0_unit, quat_log_wxyz(quat_mul_wxyz(quat_conj_wxyz(q0_unit), q1))


def quat_slerp_at_wxyz(arc: tuple[FloatArray, FloatArray], s: float) -> FloatArray:
    """The point ``q0 ⊗ exp(s · φ)`` (normalized) at ``s ∈ [0, 1]`` of an arc ``(q0, φ)`` of
    :func:`quat_slerp_arc_wxyz`; the caller keeps ``s`` in [0, 1] (:func:`quat_slerp_wxyz` checks it)."""
    q0_unit, delta = arc
    return quat_normalize_wxyz(quat_mul_wxyz(q0_unit, quat_exp_wxyz(s * delta)))


# ----------------------------------------------------------------------------- angles


def quat_from_rpy_wxyz(roll: float, pitch: float, yaw: float) -> FloatArray:
    """The quaternion of ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (rad): ``q = q_z ⊗ q_y ⊗ q_x``."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return _quat(
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def quat_to_rpy_wxyz(q: FloatArray) -> tuple[float, float, float]:
    """``(roll, pitch, yaw)`` (rad) with ``R(q) = Rz(yaw) Ry(pitch) Rx(roll)``.

    ``roll, yaw ∈ (−π, π]``, ``pitch ∈ [−π/2, π/2]``: ``pitch = atan2(−R₂₀, √(R₀₀² + R₁₀²))``,
    ``roll = atan2(R₂₁, R₂₂)``, ``yaw = atan2(R₁₀, R₀₀)``. At gimbal lock
    (``cos pitch ≈ 0``) only ``roll ∓ yaw`` is defined: yaw is set to 0 and
    ``roll = atan2(−R₁₂, R₁₁)``.

    Raises:
        So3Error: ``q`` is zero or not finite.
    """
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    n2 = w * w + x * x + y * y + z * z
    if not (n2 > 0.0 and math.isfinite(n2)):
        raise So3Error(f"quat_to_rpy_wxyz: quaternion {[w, x, y, z]} has no rotation (|q|² = {n2})")
    s = 2.0 / n2
    r00 = 1.0 - s * (y * y + z * z)
    r10 = s * (x * y + w * z)
    r20 = s * (x * z - w * y)
    cos_pitch = math.hypot(r00, r10)
    pitch = math.atan2(-r20, cos_pitch)
    if cos_pitch < _GIMBAL_LOCK_COS:
        r11 = 1.0 - s * (x * x + z * z)
        r12 = s * (y * z - w * x)
        return math.atan2(-r12, r11), pitch, 0.0
    r21 = s * (y * z + w * x)
    r22 = 1.0 - s * (x * x + y * y)
    return math.atan2(r21, r22), pitch, math.atan2(r10, r00)


def tilt_angle_wxyz(q: FloatArray) -> float:
    """Angle (rad, in [0, π]) between the body z axis and the world z axis.

    ``cos(tilt) = R₂₂ = (w² + z² − x² − y²)/|q|²`` and ``sin(tilt) = 2 |(x, y)| |(w, z)|/|q|²``,
    hence ``tilt = 2 atan2(|(x, y)|, |(w, z)|)`` — scale- and sign-invariant, accurate
    at every angle.
    """
    return 2.0 * math.atan2(math.hypot(float(q[1]), float(q[2])), math.hypot(float(q[0]), float(q[3])))


def quat_distance_wxyz(p: FloatArray, q: FloatArray) -> float:
    """Geodesic angle (rad, in [0, π]) between the rotations of ``p`` and ``q``.

    ``|log(p⁻¹ ⊗ q)| = 2 atan2(|Im(p* ⊗ q)|, |Re(p* ⊗ q)|)``: invariant to the sign
    and scale of either argument.
    """
    d = quat_mul_wxyz(quat_conj_wxyz(p), q)
    return 2.0 * math.atan2(math.hypot(float(d[1]), float(d[2]), float(d[3])), abs(float(d[0])))
