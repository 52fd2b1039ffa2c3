r"""Discretization of the affine linearizations over the horizon (paper eq. (12)), batched.

For each node k, with ``ż ≈ A z + B u + c`` and ``c = f − A z₀ − B u₀`` (u held over
the step), the exact discretization of the affine system over ``dt`` is

    exp(dt [[A, B, c], [0, 0, 0]]) = [[A_d, B_d, c_d], [0, I, 0], [0, 0, 1]],
    z_{k+1} = A_d z_k + B_d u_k + c_d,

(``nz + nu + 1``-dimensional augmented matrix: 21 for the MPC's 17-state QP model). The Euler option is
``A_d = I + A dt``, ``B_d = B dt``, ``c_d = c dt``.

The matrix exponentials of the whole horizon are computed together by
:func:`expm_batch`: scaling and squaring with the degree-16 Taylor polynomial,
evaluated Paterson–Stockmeyer style on the stacked ``(n, m, m)`` arrays (six
batched matrix products), one scaling 2ˢ for the stack, from the largest over its matrices of
``α = min(max(d₂, d₃), max(d₃, d₄))``, ``d_p = ‖Xᵖ‖_F^{1/p}`` (any consistent norm will do) (Al-Mohy & Higham,
SIAM J. Matrix Anal. Appl. 31 (2009), Thm. 4.2): the truncation error
``‖Σ_{k≥17} Xᵏ/k!‖ ≤ Σ_{k≥17} αᵏ/k! ≤ 2⁻⁵³`` once ``α/2ˢ ≤ θ₁₆ = 0.8246``. No linear
solve is needed (a batched 24×24 solve costs more than the products here).
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np

from service.errors import ModelError
from service.model import FloatArray

#: Taylor degree and its largest scaled α with Σ_{k>16} αᵏ/k! ≤ 2⁻⁵³ (unit roundoff).
TAYLOR_DEGREE: Final = 16
THETA_16: Final = 0.8246031916386087

#: c_k = 1/k!, arranged as the four Paterson–Stockmeyer blocks B_j = Σ_{i<4} c_{4j+i} Xⁱ.
_PS_COEFFS: Final = np.array([[1.0 / math.factorial(4 * j + i) for i in range(4)] for j in range(4)])
_PS_ORDERS: Final = np.array([[4.0 * j + i for i in range(4)] for j in range(4)])
_C16: Final = 1.0 / math.factorial(16)

METHODS: Final = ("expm", "euler")


def expm_batch(x: FloatArray) -> FloatArray:
    """exp(X) for every matrix of a stack ``x`` of shape (n, m, m) (scaling and squaring,
    degree-16 Taylor; relative agreement with ``scipy.linalg.expm`` ~1e-15 on the MPC's
    matrices).

    One scaling 2ˢ for the whole stack (the largest any matrix needs): squaring a matrix
    more often than its own bound asks costs ~s·u of accuracy, and a common s keeps every
    product batched. Since 2⁻ˢ is a power of two, the scaling is folded exactly into the
    polynomial's coefficients, ``exp(X/2ˢ) ≈ Σₖ (cₖ 2⁻ˢᵏ) Xᵏ``, so no power is rescaled.
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 3 or x.shape[1] != x.shape[2]:
        raise ModelError(f"expm_batch: expected a stack of square matrices (n, m, m), got {x.shape}")
    n, m, _ = x.shape
    # p[i] = X^(i+1), i = 0..3 (their norms choose the scaling).
    p = np.empty((4, n, m, m))
    p[0] = x
    np.matmul(x, x, out=p[1])
    np.matmul(p[1], x, out=p[2])
    np.matmul(p[1], p[1], out=p[3])
    flat = p.reshape(4, n, m * m)
    norms = np.sqrt(np.vecdot(flat[1:], flat[1:]))  # ‖X²‖_F, ‖X³‖_F, ‖X⁴‖_F
    d2, d3, d4 = np.sqrt(norms[0]), np.cbrt(norms[1]), np.sqrt(np.sqrt(norms[2]))
    alpha = float(np.max(np.minimum(np.maximum(d2, d3), np.maximum(d3, d4)), initial=0.0))
    s = max(0, math.ceil(math.log2(alpha / THETA_16))) if alpha > 0.0 else 0
    coeffs = _PS_COEFFS * 2.0 ** (-s * _PS_ORDERS)  # c_k 2^(−s k)
    # The blocks B_j = c'_{4j} I + Σ_{i=1..3} c'_{4j+i} Xⁱ of all matrices as one (4 × 3) · (3 × n m²) product.
    blocks = (coeffs[:, 1:] @ flat[:3].reshape(3, n * m * m)).reshape(4, n, m, m)
    blocks.reshape(4, n, m * m)[:, :, :: m + 1] += coeffs[:, :1, None]
    x4 = p[3]
    # Horner in X⁴: e = B₀ + X⁴(B₁ + X⁴(B₂ + X⁴(B₃ + c'₁₆ X⁴))).
    e = blocks[3]
    e += (_C16 * 2.0 ** (-16 * s)) * x4
    tmp = np.empty((n, m, m))
    for j in (2, 1, 0):
        np.matmul(x4, e, out=tmp)
        tmp += blocks[j]
        e, tmp = tmp, e
    for _ in range(s):
        np.matmul(e, e, out=tmp)
        e, tmp = tmp, e
    return e


def discretize(
    A: FloatArray,
    B: FloatArray,
    f: FloatArray,
    z0: FloatArray,
    u0: FloatArray,
    dt: FloatArray,
    method: str = "expm",
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Discrete affine models of n nodes: ``z_{k+1} = A_d z_k + B_d u_k + c_d``.

    Arguments are stacked over nodes: ``A`` (n, nz, nz), ``B`` (n, nz, nu), ``f``, ``z0``
    (n, nz), ``u0`` (n, nu), ``dt`` (n,) seconds (> 0). ``method`` ``"expm"`` (exact for
    the affine model, eq. (12)) or ``"euler"``. Returns ``(A_d (n, nz, nz), B_d (n, nz, nu),
    c_d (n, nz))``.
    """
    if method not in METHODS:
        raise ModelError(f"discretize: unknown method {method!r}; expected one of {METHODS}")
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    if A.ndim != 3 or A.shape[1] != A.shape[2] or B.ndim != 3 or B.shape[:2] != A.shape[:2]:
        raise ModelError(f"discretize: A must be (n, nz, nz) and B (n, nz, nu), got {A.shape}, {B.shape}")
    n, nz, _ = A.shape
    nu = B.shape[2]
    f = np.asarray(f, dtype=float)
    z0 = np.asarray(z0, dtype=float)
    u0 = np.asarray(u0, dtype=float)
    dt = np.asarray(dt, dtype=float)
    if f.shape != (n, nz) or z0.shape != (n, nz) or u0.shape != (n, nu) or dt.shape != (n,):
        raise ModelError(
            f"discretize: expected f, z0 ({n}, {nz}), u0 ({n}, {nu}), dt ({n},); "
            f"got {f.shape}, {z0.shape}, {u0.shape}, {dt.shape}"
        )
    if not np.all(dt > 0.0):
        raise ModelError(f"discretize: every dt must be > 0 s, got {dt}")
    if method == "euler":
        c = f - np.matvec(A, z0) - np.matvec(B, u0)
        h = dt[:, None, None]
        return np.eye(nz) + A * h, B * h, c * dt[:, None]
    Ad, Bd, cd = discretize_expm(A, B, f, z0, u0, dt)
    return Ad.copy(), Bd.copy(), cd.copy()


def discretize_expm(
    A: FloatArray, B: FloatArray, f: FloatArray, z0: FloatArray, u0: FloatArray, dt: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The ``"expm"`` core of :func:`discretize` without argument checks (the MPC's hot path):
    float arrays of the documented shapes; ``(A_d, B_d, c_d)`` are views into one exponential."""
    n, nz, _ = A.shape
    nu = B.shape[2]
    c = f - np.matvec(A, z0) - np.matvec(B, u0)
    h = dt[:, None, None]
    m = np.zeros((n, nz + nu + 1, nz + nu + 1))
    np.multiply(A, h, out=m[:, :nz, :nz])
    np.multiply(B, h, out=m[:, :nz, nz : nz + nu])
    np.multiply(c, dt[:, None], out=m[:, :nz, nz + nu])
    e = expm_batch(m)
    return e[:, :nz, :nz], e[:, :nz, nz : nz + nu], e[:, :nz, nz + nu]
