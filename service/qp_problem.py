"""The QP's data: a problem ``min ½ xᵀ P x + qᵀ x  s.t.  l ≤ A x ≤ u`` in CSC arrays (saved and
loaded loss-free as ``.npz``) and one solver outcome. Outcomes are data: :class:`QpSolution`
(never an exception for a failed solve)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import scipy.sparse as sp

from service.errors import ServiceError
from service.status import QpStatus

Formulation = Literal["condensed", "sparse"]


class QpError(ServiceError, ValueError):
    """A QP argument has the wrong shape or an unknown formulation; the message names it."""


@dataclass(frozen=True)
class CscArrays:
    """A CSC matrix as its raw arrays (``data``, ``indices``, ``indptr``, ``shape``).

    Building a ``scipy.sparse.csc_matrix`` validates its arrays (≈ 0.1–0.3 ms here); the
    builder's patterns are valid by construction, so problems carry the arrays and the
    executor hands the values to OSQP directly. Problems of one layout share the
    ``indices``/``indptr`` objects. :meth:`matrix` gives the scipy matrix.
    """

    data: np.ndarray
    indices: np.ndarray
    indptr: np.ndarray
    shape: tuple[int, int]

    def matrix(self) -> sp.csc_matrix:
        """The scipy CSC matrix (the arrays copied: independent of this object)."""
        return sp.csc_matrix((self.data.copy(), self.indices.copy(), self.indptr.copy()), shape=self.shape)

    @classmethod
    def of(cls, m: sp.spmatrix | sp.sparray) -> CscArrays:
        """The arrays of any scipy sparse matrix (converted to canonical CSC)."""
        c = sp.csc_matrix(m)
        c.sum_duplicates()
        c.sort_indices()
        return cls(c.data.astype(float), c.indices.astype(np.int64), c.indptr.astype(np.int64), c.shape)


@dataclass(frozen=True)
class QpProblem:
    """``min ½ xᵀ P x + qᵀ x  s.t.  l ≤ A x ≤ u`` with P (upper triangle) and A in CSC
    (:class:`CscArrays` ``P_csc``/``A_csc``; ``P``/``A`` the scipy matrices)."""

    P_csc: CscArrays
    q: np.ndarray
    A_csc: CscArrays
    l: np.ndarray
    u: np.ndarray

    @property
    def P(self) -> sp.csc_matrix:
        return self.P_csc.matrix()

    @property
    def A(self) -> sp.csc_matrix:
        return self.A_csc.matrix()

    @classmethod
    def from_matrices(
        cls, P: sp.spmatrix | sp.sparray, q: np.ndarray, A: sp.spmatrix | sp.sparray, l: np.ndarray, u: np.ndarray
    ) -> QpProblem:
        """A problem from scipy sparse P (upper triangle) and A."""
        return cls(
            CscArrays.of(P),
            np.asarray(q, dtype=float),
            CscArrays.of(A),
            np.asarray(l, dtype=float),
            np.asarray(u, dtype=float),
        )

    def arrays(self) -> dict[str, np.ndarray]:
        """The problem as named arrays (pattern and values; what :meth:`save` writes)."""
        P, A = self.P_csc, self.A_csc
        return {
            "P_data": P.data,
            "P_indices": P.indices,
            "P_indptr": P.indptr,
            "P_shape": np.asarray(P.shape),
            "A_data": A.data,
            "A_indices": A.indices,
            "A_indptr": A.indptr,
            "A_shape": np.asarray(A.shape),
            "q": self.q,
            "l": self.l,
            "u": self.u,
        }

    def save(self, path: Path | str) -> None:
        """Write the problem to an ``.npz`` file (pattern and values, loss-free)."""
        np.savez(Path(path), allow_pickle=False, **self.arrays())

    @classmethod
    def load(cls, path: Path | str) -> QpProblem:
        """Read a problem written by :meth:`save`."""
        with np.load(Path(path)) as f:
            P = CscArrays(f["P_data"].copy(), f["P_indices"].copy(), f["P_indptr"].copy(), tuple(f["P_shape"].tolist()))
            A = CscArrays(f["A_data"].copy(), f["A_indices"].copy(), f["A_indptr"].copy(), tuple(f["A_shape"].tolist()))
            return cls(P_csc=P, q=f["q"].copy(), A_csc=A, l=f["l"].copy(), u=f["u"].copy())


@dataclass(frozen=True)
class QpSolution:
    """One OSQP outcome. ``ok`` iff status is :attr:`QpStatus.SOLVED` and x is finite.

    ``x`` primal, ``y`` dual; residuals are OSQP's (unscaled, ∞-norm);
    ``solve_ms`` the wall time of data update plus solve (ms); ``osqp_ms`` OSQP's own
    timing of the same work (setup or update, solve, polish; ms), i.e. without Python.
    ``screened``: solved without the screened rows, which the solution satisfies
    (:class:`ScreenedQpSolver`; their multipliers in ``y`` are 0).
    """

    x: np.ndarray
    y: np.ndarray
    status: QpStatus
    iterations: int
    primal_residual: float
    dual_residual: float
    solve_ms: float
    ok: bool
    osqp_ms: float = 0.0
    screened: bool = False
