r"""The condensed QP's products in C++ (service/native_condense.cpp, in the kernel library of
:mod:`service.native`).

:class:`NativeCondenser` computes what :class:`service.qp.QpBuilder`'s ``"condensed"``
formulation derives from one linearization: with the prediction ``z_{k+1} = G_k u + g_k``
(``G_k = Ad_k G_{k−1} + [… Bd_k …]``, ``g_k = Ad_k g_{k−1} + cd_k``, ``g_{−1} = z₀``), the Hessian
``H = 2 (Σ G_kᵀ Q_k G_k + R̄)``, the gradient ``q = 2 Σ G_kᵀ Q_k (g_k − r_k)`` and the wheel-rate
rows of ``G_k`` and ``g_k`` — in one call, exploiting that ``G_k`` is block lower triangular.
The builder keeps its NumPy products as the reference (``condenser=None``); the tests hold the
two equal on closed-loop updates.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from service.native import NativeError, load_library


def _checked(name: str, arr: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    out = np.ascontiguousarray(arr, dtype=np.float64)
    if out.shape != shape:
        raise NativeError(f"native condense: {name} has shape {out.shape}, expected {shape}")
    return out


class NativeCondenser:
    """The condensing kernel for one layout: horizon ``n``, state size ``nx``, ``nu`` inputs, the
    weighted rows ``cost_rows`` of the state and the bounded wheel-rate rows ``wheel_rates`` (a
    contiguous slice, or None for no wheel rows)."""

    def __init__(
        self,
        n: int,
        nx: int,
        nu: int,
        cost_rows: np.ndarray,
        wheel_rates: slice | None,
        path: Path | None = None,
    ):
        self._lib = load_library(path)
        self.n, self.nx, self.nu = n, nx, nu
        self.nv = nu * n
        self._rows = np.ascontiguousarray(cost_rows, dtype=np.int32)
        if self._rows.ndim != 1 or (self._rows.size and not (0 <= self._rows.min() and self._rows.max() < nx)):
            raise NativeError(
                f"native condense: cost rows {np.asarray(cost_rows).tolist()} are not rows of a {nx}-state"
            )
        if wheel_rates is None:
            self.w0, self.nw = 0, 0
        else:
            self.w0, self.nw = int(wheel_rates.start), int(wheel_rates.stop - wheel_rates.start)

    def condense(
        self,
        z0: np.ndarray,
        Ad: np.ndarray,
        Bd: np.ndarray,
        cd: np.ndarray,
        Q: np.ndarray,
        z_ref: np.ndarray,
        rdiag: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(H (nv, nv), q (nv,), wheel_G (n, nw, nv), wheel_g (n, nw))`` of one linearization
        (shapes as :meth:`service.qp.QpBuilder.build`; ``rdiag`` (nu,) the diagonal of R), in fresh
        arrays. Raises :class:`NativeError` for arrays of another shape."""
        n, nx, nu, nv, nw = self.n, self.nx, self.nu, self.nv, self.nw
        z0 = _checked("z0", z0, (nx,))
        Ad = _checked("Ad", Ad, (n, nx, nx))
        Bd = _checked("Bd", Bd, (n, nx, nu))
        cd = _checked("cd", cd, (n, nx))
        Q = _checked("Q", Q, (n, nx, nx))
        z_ref = _checked("z_ref", z_ref, (n, nx))
        rdiag = _checked("rdiag", rdiag, (nu,))
        out = np.empty(nv * nv + nv + n * nw * nv + n * nw)
        H = out[: nv * nv].reshape(nv, nv)
        q = out[nv * nv : nv * nv + nv]
        wheel_G = out[nv * nv + nv : nv * nv + nv + n * nw * nv].reshape(n, nw, nv)
        wheel_g = out[nv * nv + nv + n * nw * nv :].reshape(n, nw)
        status = self._lib.archer_condense(
            n,
            nx,
            nu,
            len(self._rows),
            self._rows.ctypes.data,
            self.w0,
            nw,
            z0.ctypes.data,
            Ad.ctypes.data,
            Bd.ctypes.data,
            cd.ctypes.data,
            Q.ctypes.data,
            z_ref.ctypes.data,
            rdiag.ctypes.data,
            H.ctypes.data,
            q.ctypes.data,
            ctypes.c_void_p(wheel_G.ctypes.data if wheel_G.size else None),
            ctypes.c_void_p(wheel_g.ctypes.data if wheel_g.size else None),
        )
        if status != 0:
            raise NativeError(
                f"native condense: refused the sizes n={n}, nx={nx}, nu={nu}, rows={self._rows.tolist()}, "
                f"wheel rows {self.w0}..{self.w0 + nw}"
            )
        return H, q, wheel_G, wheel_g
