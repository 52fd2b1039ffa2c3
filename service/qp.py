r"""The MPC's quadratic program (paper eq. 14): a pure builder and an OSQP executor.

The QP over one linearization of the horizon (k = 0 … N−1, z₀ fixed):

    min  Σ_{k=1..N} (z_k − r_k)ᵀ Q_k (z_k − r_k) + Σ_{k=0..N−1} u_kᵀ R u_k      (V = Q_N)
    s.t. z_{k+1} = Ad_k z_k + Bd_k u_k + cd_k                                   (affine, absolute)
         −u_max ≤ u_k ≤ u_max                                                   (wheel torques, N·m)
         ω_lo ≤ θ̇(z_k) ≤ ω_hi,  k = 1..N                                         (wheel rates, rad/s; optional)

written for OSQP as ``min ½ xᵀ P x + qᵀ x  s.t.  l ≤ A x ≤ u`` (P upper triangle,
CSC). Two formulations of the same problem:

- ``"condensed"``: x = (u_0 … u_{N−1}) (3N variables). With the prediction
  z_k = G_k x + g_k (G_k = Ad_{k−1} G_{k−1} + [… Bd_{k−1} …], g_k = Ad_{k−1} g_{k−1} + cd_{k−1},
  g_0 = z₀): P = 2 (Σ G_kᵀ Q_k G_k + R̄), q = 2 Σ G_kᵀ Q_k (g_k − r_k). A = [I; wheel rows of G].
- ``"sparse"``: x = (z_1 … z_N, u_0 … u_{N−1}); the dynamics are equality rows.

Both keep a fixed *structural* sparsity pattern for given (formulation, N,
wheel constraints): the condensed P is the dense upper triangle and its wheel
rows the block lower triangle; the sparse A holds full Ad/Bd blocks and the
sparse P the entries allowed by ``q_mask``. Values that happen to be zero stay
explicit, so the executor can ``update(Px=, Ax=)`` without a new setup.

Outcomes are data: :class:`QpSolution` (never an exception for a failed solve).

Choice of formulation — condensed, by measurement (this 2-vCPU machine, N = 20,
OSQP 1.1.3, matrix values changing every solve as in the SQP):

- QP alone, random stable systems, warm-started: condensed build 0.66–0.88 ms +
  solve 0.74 ms (p50); sparse build 0.26–0.50 ms + solve 2.2–3.7 ms (the sparse
  KKT carries 19 dense 20×20 Ad blocks and is refactored on every value change).
- Whole MPC update (``archer bench mpc``, 200 closed-loop hopping updates, same
  session): condensed p50 7.5 ms with 1.1 ms in the two QP solves; sparse p50
  13.2 ms with 7.2 ms in the solves.

Tolerances (``configs/mpc.toml``): eps_abs = eps_rel = 1e-6, check_termination 5.
On 300 QPs of a 150-update hopping run the warm-started u₀ differed from a 1e-10
solve by a median 4e-7 and at most 3.7e-4 N·m (at 1e-5: max 8e-5; at 1e-4: max
1.4e-3 N·m, the platform note's effect). The median QP stops at the first
termination check (5 iterations, p90 10), so the tight setting is nearly free;
checking every 5 instead of 10 iterations cut the solve stage by ≈ 0.1 ms.
One Ruiz scaling pass (``scaling = 1``) instead of OSQP's 10: a value update re-runs the
equilibration before refactoring, 0.22 → 0.13 ms per update on 200 of these QPs, with the
same warm-started iterations (9.9 vs 10.1) and u₀ closer to the tight solve (max 4e-5 vs
2e-4 N·m on 20 cold solves).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import osqp
import scipy.sparse as sp

from service.errors import ServiceError

Formulation = Literal["condensed", "sparse"]

#: OSQP's infinity (bounds beyond it are clipped to it, as ``osqp.OSQP.update`` does).
_OSQP_INFTY = float(osqp.constant("OSQP_INFTY"))

#: Index of the wheel rates θ̇ in the model's chart state z (docs/mpc-interface.md); the
#: default of :class:`QpBuilder`'s ``wheel_rates``.
WHEEL_RATE_SLICE = slice(16, 19)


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

    def save(self, path: Path | str) -> None:
        """Write the problem to an ``.npz`` file (pattern and values, loss-free)."""
        P, A = self.P_csc, self.A_csc
        np.savez(
            Path(path),
            P_data=P.data,
            P_indices=P.indices,
            P_indptr=P.indptr,
            P_shape=np.asarray(P.shape),
            A_data=A.data,
            A_indices=A.indices,
            A_indptr=A.indptr,
            A_shape=np.asarray(A.shape),
            q=self.q,
            l=self.l,
            u=self.u,
        )

    @classmethod
    def load(cls, path: Path | str) -> QpProblem:
        """Read a problem written by :meth:`save`."""
        with np.load(Path(path)) as f:
            P = CscArrays(f["P_data"].copy(), f["P_indices"].copy(), f["P_indptr"].copy(), tuple(f["P_shape"].tolist()))
            A = CscArrays(f["A_data"].copy(), f["A_indices"].copy(), f["A_indptr"].copy(), tuple(f["A_shape"].tolist()))
            return cls(P_csc=P, q=f["q"].copy(), A_csc=A, l=f["l"].copy(), u=f["u"].copy())


@dataclass(frozen=True)
class QpSolution:
    """One OSQP outcome. ``ok`` iff status is ``"solved"`` and x is finite.

    ``x`` primal, ``y`` dual; residuals are OSQP's (unscaled, ∞-norm);
    ``solve_ms`` the wall time of data update plus solve (ms); ``osqp_ms`` OSQP's own
    timing of the same work (setup or update, solve, polish; ms), i.e. without Python.
    ``screened``: solved without the screened rows, which the solution satisfies
    (:class:`ScreenedQpSolver`; their multipliers in ``y`` are 0).
    """

    x: np.ndarray
    y: np.ndarray
    status: str
    iterations: int
    primal_residual: float
    dual_residual: float
    solve_ms: float
    ok: bool
    osqp_ms: float = 0.0
    screened: bool = False


class _Pattern:
    """A fixed CSC sparsity pattern filled from a flat source vector.

    Entry i of the canonical order sits at (rows[i], cols[i]) and takes
    ``source[src[i]]``; the CSC data order is computed once.
    """

    def __init__(self, shape: tuple[int, int], rows: np.ndarray, cols: np.ndarray, src: np.ndarray):
        order = np.lexsort((rows, cols))
        self.shape = shape
        self.src = np.ascontiguousarray(src[order])
        self.indices = rows[order].astype(np.int64)
        self.indptr = np.searchsorted(cols[order], np.arange(shape[1] + 1)).astype(np.int64)

    def matrix(self, source: np.ndarray) -> CscArrays:
        """The CSC arrays with every structural entry taken from the flat ``source`` (new data,
        the pattern's shared ``indices``/``indptr``)."""
        return CscArrays(np.take(source, self.src), self.indices, self.indptr, self.shape)


class QpBuilder:
    """Builds :class:`QpProblem` s of one layout (formulation, N, nz, nu, wheel rows, Q pattern).

    The layout (patterns, index maps) is computed once here; :meth:`build` is
    then a pure function of its arguments.
    """

    def __init__(
        self,
        formulation: Formulation,
        horizon: int,
        nz: int = 20,
        nu: int = 3,
        *,
        wheel_speed_constraints: bool = True,
        q_mask: np.ndarray | None = None,
        wheel_rates: slice = WHEEL_RATE_SLICE,
    ):
        """``q_mask`` (nz, nz) bool: where Q may be nonzero (default everywhere); entries of Q
        outside it are ignored. Rows/columns of z without any weight are left out of the
        condensed Hessian products. ``wheel_rates``: where θ̇ sits in z (the bounded rows)."""
        if formulation not in ("condensed", "sparse"):
            raise QpError(f"QpBuilder: unknown formulation {formulation!r} (expected 'condensed' or 'sparse')")
        self.formulation: Formulation = formulation
        self.n = horizon
        self.nz = nz
        self.nu = nu
        self.wheel = wheel_speed_constraints
        start, stop = wheel_rates.start, wheel_rates.stop
        if wheel_speed_constraints and not (
            wheel_rates.step in (None, 1) and start is not None and stop is not None and 0 <= start < stop <= nz
        ):
            raise QpError(f"QpBuilder: wheel_rates {wheel_rates} is not a contiguous slice of z (nz = {nz})")
        self.wheel_rates = wheel_rates
        self.nw = wheel_rates.stop - wheel_rates.start if wheel_speed_constraints else 0
        mask = np.ones((nz, nz), dtype=bool) if q_mask is None else np.asarray(q_mask, dtype=bool)
        if mask.shape != (nz, nz):
            raise QpError(f"QpBuilder: q_mask shape {mask.shape}, expected {(nz, nz)}")
        self.q_mask = mask | mask.T
        #: the weighted rows of z (support of the mask)
        self.cost_rows = np.flatnonzero(self.q_mask.any(axis=1))
        n, nw = horizon, self.nw
        self.n_var = nu * n if formulation == "condensed" else (nz + nu) * n
        self.n_con = (nu + nw) * n if formulation == "condensed" else (nz + nu + nw) * n
        #: the wheel-rate rows are the last nw·N rows of A in both layouts
        self.wheel_rows_start = self.n_con - nw * n
        #: input j of every node: ``v[self._input_index]`` is ``v`` (nu,) repeated N times
        self._input_index = np.tile(np.arange(nu), n)
        # prediction buffer (N + 1, nz + nu + 1, nu N + 1): block k's top nz rows hold
        # [G_{k−1} | g_{k−1}] ([0 | z0] for k = 0), its last nu + 1 rows the constant selector
        # [[E_k, 0], [0, 1]] of u_k and the affine term, so [G_k | g_k] = [Ad_k | Bd_k | cd_k] · block k
        self._Y = np.zeros((n + 1, nz + nu + 1, nu * n + 1))
        for k in range(n):
            self._Y[k, nz + np.arange(nu), nu * k + np.arange(nu)] = 1.0
            self._Y[k, nz + nu, nu * n] = 1.0
        if formulation == "condensed":
            self._layout_condensed()
        else:
            self._layout_sparse()

    # ------------------------------------------------------------------ layouts

    def _layout_condensed(self) -> None:
        n, nu, nw = self.n, self.nu, self.nw
        nv = nu * n
        iu, ju = np.triu_indices(nv)
        # P source: the dense Hessian H (nv, nv), row-major
        self.P_pattern = _Pattern((nv, nv), iu, ju, iu * nv + ju)
        # A source: [1, wheel rows of G (N, nw, nv) row-major]; input-bound rows take the leading 1
        rows = [np.arange(nv)]
        cols = [np.arange(nv)]
        src = [np.zeros(nv, dtype=np.int64)]
        for k in range(1, n + 1):  # wheel rows of node k depend on inputs 0..k−1 (block lower triangle)
            rr, cc = np.meshgrid(np.arange(nw), np.arange(nu * k), indexing="ij")
            rows.append((nv + nw * (k - 1) + rr).ravel())
            cols.append(cc.ravel())
            src.append((1 + ((k - 1) * nw + rr) * nv + cc).ravel())
        self.A_pattern = _Pattern((self.n_con, nv), np.concatenate(rows), np.concatenate(cols), np.concatenate(src))
        self._a_source = np.ones(1 + n * nw * nv)

    def _layout_sparse(self) -> None:
        n, nz, nu, nw = self.n, self.nz, self.nu, self.nw
        nzv = nz * n
        # P source: [2 Q (N, nz, nz) row-major, 2 R diagonal (N nu)]; entries: upper triangle of the mask.
        qi, qj = np.nonzero(np.triu(self.q_mask))
        k = np.arange(n)[:, None]
        p_rows = np.concatenate([(k * nz + qi).ravel(), nzv + np.arange(nu * n)])
        p_cols = np.concatenate([(k * nz + qj).ravel(), nzv + np.arange(nu * n)])
        p_src = np.concatenate([(k * nz * nz + qi * nz + qj).ravel(), n * nz * nz + np.arange(nu * n)])
        self.P_pattern = _Pattern((self.n_var, self.n_var), p_rows, p_cols, p_src)
        # A source: [1, −Ad (N, nz, nz) row-major, −Bd (N, nz, nu) row-major].
        # Rows: I on z_{k+1} and −Ad_k on z_k (k ≥ 1), −Bd_k on u_k; I on u; I on θ̇(z_k).
        off_ad = 1
        off_bd = 1 + n * nz * nz
        rows, cols, src = [np.arange(nzv)], [np.arange(nzv)], [np.zeros(nzv, dtype=np.int64)]
        ii, jj = np.meshgrid(np.arange(nz), np.arange(nz), indexing="ij")
        for kk in range(1, n):
            rows.append((kk * nz + ii).ravel())
            cols.append(((kk - 1) * nz + jj).ravel())
            src.append((off_ad + kk * nz * nz + ii * nz + jj).ravel())
        bi, bj = np.meshgrid(np.arange(nz), np.arange(nu), indexing="ij")
        for kk in range(n):
            rows.append((kk * nz + bi).ravel())
            cols.append((nzv + kk * nu + bj).ravel())
            src.append((off_bd + kk * nz * nu + bi * nu + bj).ravel())
        rows.append(nzv + np.arange(nu * n))
        cols.append(nzv + np.arange(nu * n))
        src.append(np.zeros(nu * n, dtype=np.int64))
        if nw:
            w = np.arange(self.wheel_rates.start, self.wheel_rates.stop)
            rows.append(nzv + nu * n + np.arange(nw * n))
            cols.append((np.arange(n)[:, None] * nz + w).ravel())
            src.append(np.zeros(nw * n, dtype=np.int64))
        self.A_pattern = _Pattern(
            (self.n_con, self.n_var), np.concatenate(rows), np.concatenate(cols), np.concatenate(src)
        )
        self._a_source = np.ones(1 + n * nz * nz + n * nz * nu)
        self._p_source = np.empty(n * nz * nz + n * nu)

    # ------------------------------------------------------------------ build

    def _check(
        self, z0: np.ndarray, Ad: np.ndarray, Bd: np.ndarray, cd: np.ndarray, Q: np.ndarray, r: np.ndarray
    ) -> None:
        n, nz, nu = self.n, self.nz, self.nu
        for name, arr, shape in (
            ("z0", z0, (nz,)),
            ("Ad", Ad, (n, nz, nz)),
            ("Bd", Bd, (n, nz, nu)),
            ("cd", cd, (n, nz)),
            ("Q", Q, (n, nz, nz)),
            ("z_ref", r, (n, nz)),
        ):
            if arr.shape != shape:
                raise QpError(f"build: {name} has shape {arr.shape}, expected {shape}")

    def build(
        self,
        z0: np.ndarray,
        Ad: np.ndarray,
        Bd: np.ndarray,
        cd: np.ndarray,
        Q: np.ndarray,
        z_ref: np.ndarray,
        R: np.ndarray,
        u_max: np.ndarray,
        wheel_lo: np.ndarray | None = None,
        wheel_hi: np.ndarray | None = None,
    ) -> QpProblem:
        """The QP for one linearization (shapes: z0 (nz,), Ad (N,nz,nz), Bd (N,nz,nu), cd (N,nz)).

        ``Q`` (N, nz, nz) and ``z_ref`` (N, nz) weigh and target z_1 … z_N (the
        last is the terminal cost); ``R`` (nu, nu) diagonal used; ``u_max`` (nu,)
        N·m; ``wheel_lo``/``wheel_hi`` (N, 3) rad/s bounds on θ̇(z_1 … z_N) when
        the layout has wheel rows.
        """
        self._check(z0, Ad, Bd, cd, Q, z_ref)
        u_lo = -np.asarray(u_max, dtype=float)[self._input_index]
        u_hi = -u_lo
        if self.nw and (wheel_lo is None or wheel_hi is None):
            raise QpError("build: this layout has wheel-speed rows; pass wheel_lo and wheel_hi (N, 3)")
        if self.formulation == "condensed":
            return self._build_condensed(z0, Ad, Bd, cd, Q, z_ref, np.diag(R), u_lo, u_hi, wheel_lo, wheel_hi)
        return self._build_sparse(z0, Ad, Bd, cd, Q, z_ref, np.diag(R), u_lo, u_hi, wheel_lo, wheel_hi)

    def predict(self, z0: np.ndarray, Ad: np.ndarray, Bd: np.ndarray, cd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Condensed prediction: G (N, nz, nu N) and g (N, nz) with z_k = G_{k−1} u + g_{k−1}, k = 1..N
        (copies of what :meth:`build` uses)."""
        G, g = self._predict_stacked(z0, Ad, Bd, cd)
        return G.copy(), g.copy()

    def _predict_stacked(
        self, z0: np.ndarray, Ad: np.ndarray, Bd: np.ndarray, cd: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict` as views into the builder's buffer ``[G | g]``: one product per step,
        ``[G_k | g_k] = [Ad_k | Bd_k | cd_k] [[G_{k−1} | g_{k−1}], [E_k | 0], [0 | 1]]`` (E_k selects
        u_k; the zeros right of the block lower triangle stay zero)."""
        n, nz = self.n, self.nz
        abc = np.concatenate((Ad, Bd, cd[:, :, None]), axis=2)  # (N, nz, nz + nu + 1)
        Y = self._Y
        Y[0, :nz, -1] = z0
        for k in range(n):
            np.matmul(abc[k], Y[k], out=Y[k + 1, :nz])
        return Y[1:, :nz, :-1], Y[1:, :nz, -1]

    def _build_condensed(
        self,
        z0: np.ndarray,
        Ad: np.ndarray,
        Bd: np.ndarray,
        cd: np.ndarray,
        Q: np.ndarray,
        r: np.ndarray,
        rdiag: np.ndarray,
        u_lo: np.ndarray,
        u_hi: np.ndarray,
        wheel_lo: np.ndarray | None,
        wheel_hi: np.ndarray | None,
    ) -> QpProblem:
        n, nu = self.n, self.nu
        nv = nu * n
        G, g = self._predict_stacked(z0, Ad, Bd, cd)
        rows = self.cost_rows
        nc = len(rows)
        Gc = G[:, rows, :]  # (N, nc, nv): the weighted rows only
        QG = np.matmul(Q[:, rows[:, None], rows], Gc)
        H = Gc.reshape(n * nc, nv).T @ QG.reshape(n * nc, nv)
        H.reshape(-1)[:: nv + 1] += rdiag[self._input_index]  # the diagonal (a view)
        H *= 2.0
        qvec = 2.0 * (QG.reshape(n * nc, nv).T @ (g - r)[:, rows].ravel())
        P = self.P_pattern.matrix(H.ravel())  # OSQP reads the upper triangle only
        if self.nw:
            assert wheel_lo is not None and wheel_hi is not None
            src = self._a_source
            src[1:] = G[:, self.wheel_rates, :].ravel()
            off = g[:, self.wheel_rates].ravel()
            lo = np.concatenate([u_lo, np.asarray(wheel_lo, dtype=float).ravel() - off])
            hi = np.concatenate([u_hi, np.asarray(wheel_hi, dtype=float).ravel() - off])
        else:
            lo, hi = u_lo, u_hi
        A = self.A_pattern.matrix(self._a_source)
        return QpProblem(P_csc=P, q=qvec, A_csc=A, l=lo, u=hi)

    def _build_sparse(
        self,
        z0: np.ndarray,
        Ad: np.ndarray,
        Bd: np.ndarray,
        cd: np.ndarray,
        Q: np.ndarray,
        r: np.ndarray,
        rdiag: np.ndarray,
        u_lo: np.ndarray,
        u_hi: np.ndarray,
        wheel_lo: np.ndarray | None,
        wheel_hi: np.ndarray | None,
    ) -> QpProblem:
        n, nz, nu = self.n, self.nz, self.nu
        qsym = 0.5 * (Q + Q.transpose(0, 2, 1))
        ps = self._p_source
        ps[: n * nz * nz] = 2.0 * qsym.ravel()
        ps[n * nz * nz :] = 2.0 * np.tile(rdiag, n)
        P = self.P_pattern.matrix(ps)
        qz = -2.0 * np.einsum("kij,kj->ki", qsym, r).ravel()
        qvec = np.concatenate([qz, np.zeros(nu * n)])
        a_src = self._a_source
        a_src[1 : 1 + n * nz * nz] = -Ad.ravel()
        a_src[1 + n * nz * nz :] = -Bd.ravel()
        A = self.A_pattern.matrix(a_src)
        eq = cd.copy()
        eq[0] += Ad[0] @ z0
        lo = [eq.ravel(), u_lo]
        hi = [eq.ravel(), u_hi]
        if self.nw:
            assert wheel_lo is not None and wheel_hi is not None
            lo.append(np.asarray(wheel_lo, dtype=float).ravel())
            hi.append(np.asarray(wheel_hi, dtype=float).ravel())
        return QpProblem(P_csc=P, q=qvec, A_csc=A, l=np.concatenate(lo), u=np.concatenate(hi))

    # ------------------------------------------------------------------ helpers

    def inputs(self, x: np.ndarray) -> np.ndarray:
        """The input sequence (N, nu) of a solution vector."""
        if self.formulation == "condensed":
            return x.reshape(self.n, self.nu)
        return x[self.nz * self.n :].reshape(self.n, self.nu)

    def primal_guess(self, inputs: np.ndarray, states: np.ndarray | None) -> np.ndarray:
        """A primal warm start from inputs (N, nu) and, for ``"sparse"``, states z_1..z_N (N, nz)."""
        if self.formulation == "condensed":
            return np.asarray(inputs, dtype=float).ravel().copy()
        if states is None:
            raise QpError("primal_guess: the sparse formulation needs the states z_1..z_N")
        return np.concatenate([np.asarray(states, dtype=float).ravel(), np.asarray(inputs, dtype=float).ravel()])


def build_qp(
    formulation: Formulation,
    z0: np.ndarray,
    Ad: np.ndarray,
    Bd: np.ndarray,
    cd: np.ndarray,
    Q: np.ndarray,
    z_ref: np.ndarray,
    R: np.ndarray,
    u_max: np.ndarray,
    wheel_lo: np.ndarray | None = None,
    wheel_hi: np.ndarray | None = None,
) -> QpProblem:
    """Pure one-shot builder (layout from the shapes; see :class:`QpBuilder` to reuse a layout)."""
    n, nz, nu = Bd.shape
    builder = QpBuilder(formulation, n, nz, nu, wheel_speed_constraints=wheel_lo is not None)
    return builder.build(z0, Ad, Bd, cd, Q, z_ref, R, u_max, wheel_lo, wheel_hi)


#: OSQP ``scaling`` (Ruiz passes) per formulation when the config leaves it unset (module docstring).
QP_SCALING: dict[str, int] = {"condensed": 1, "sparse": 10}


def solver_settings(formulation: Formulation, settings: dict[str, Any]) -> dict[str, Any]:
    """``settings`` with the formulation's default ``scaling`` unless it sets one."""
    return {"scaling": QP_SCALING[formulation], **settings}


class QpSolver:
    """OSQP executor: set up once per sparsity pattern, then ``update`` values and warm start.

    ``settings`` are OSQP 1.1 setup keywords (``service.config.OsqpConfig.settings()``).
    The solver keeps OSQP's internal iterate between calls (warm start across
    SQP iterations and MPC updates); :meth:`solve` can override it with a guess.
    """

    def __init__(self, settings: dict[str, Any]):
        self.settings = dict(settings)
        self._solver: osqp.OSQP | None = None
        self._p_pattern: tuple[np.ndarray, np.ndarray] | None = None
        self._a_pattern: tuple[np.ndarray, np.ndarray] | None = None
        self.setups = 0

    def reset(self) -> None:
        """Forget the factorization and the warm start (the next solve sets up afresh)."""
        self._solver = None
        self._p_pattern = None
        self._a_pattern = None

    def _same_pattern(self, problem: QpProblem) -> bool:
        if self._p_pattern is None or self._a_pattern is None:
            return False
        return _same(self._p_pattern, problem.P_csc) and _same(self._a_pattern, problem.A_csc)

    def solve(self, problem: QpProblem, x0: np.ndarray | None = None, y0: np.ndarray | None = None) -> QpSolution:
        """Solve ``problem``; ``x0``/``y0`` warm start (None keeps OSQP's previous iterate)."""
        start = time.perf_counter()
        solver = self._solver
        fresh = solver is None or not self._same_pattern(problem)
        if solver is None or fresh:
            solver = osqp.OSQP()
            solver.setup(problem.P, problem.q, problem.A, problem.l, problem.u, **self.settings)
            self._solver = solver
            self._p_pattern = (problem.P_csc.indices, problem.P_csc.indptr)
            self._a_pattern = (problem.A_csc.indices, problem.A_csc.indptr)
            self.setups += 1
        ext = getattr(solver, "_solver", None)  # the compiled solver behind osqp.OSQP's Python wrapper
        if ext is None:
            if not fresh:
                solver.update(q=problem.q, l=problem.l, u=problem.u, Px=problem.P_csc.data, Ax=problem.A_csc.data)
            if x0 is not None or y0 is not None:
                solver.warm_start(x=x0, y=y0)
            res = solver.solve(raise_error=False)
            x_raw, y_raw, info = res.x, res.y, res.info
        else:
            # The wrapper's update/solve minus its per-call bookkeeping (constant look-ups, the
            # derivative cache, an info namespace): the same calls into the solver.
            if not fresh:
                ext.update_data_vec(
                    q=problem.q, l=np.maximum(problem.l, -_OSQP_INFTY), u=np.minimum(problem.u, _OSQP_INFTY)
                )
                ext.update_data_mat(P_x=problem.P_csc.data, P_i=None, A_x=problem.A_csc.data, A_i=None)
            if x0 is not None or y0 is not None:
                ext.warm_start(x0, y0)
            ext.solve()
            info = ext.info
            x_raw, y_raw = ext.solution.x, ext.solution.y
        solve_ms = (time.perf_counter() - start) * 1e3
        x = np.array(x_raw, dtype=float)
        y = np.array(y_raw, dtype=float)
        status = str(info.status)
        ok = info.status_val == osqp.SolverStatus.OSQP_SOLVED and bool(np.isfinite(x).all())
        prepare_s = info.setup_time if fresh else info.update_time
        osqp_ms = (prepare_s + info.solve_time + info.polish_time) * 1e3
        if not ok:
            # a failed solve leaves OSQP's iterate unusable as a warm start
            self.reset()
        return QpSolution(
            x=x,
            y=y,
            status=status,
            iterations=int(info.iter),
            primal_residual=float(info.prim_res),
            dual_residual=float(info.dual_res),
            solve_ms=solve_ms,
            ok=ok,
            osqp_ms=osqp_ms,
        )


class RowSplit:
    """A fixed CSC pattern's rows split at ``m``: the rows above as a CSC pattern of their own,
    and the entries below for the product ``A[m:] x`` (index maps computed once per pattern)."""

    def __init__(self, a: CscArrays, m: int):
        rows = a.indices
        cols = np.repeat(np.arange(a.shape[1]), np.diff(a.indptr))
        top = rows < m
        self.m = m
        self.n_bottom = a.shape[0] - m
        self.pattern = (a.indices, a.indptr)
        self._top_take = np.flatnonzero(top)
        self._top_indices = rows[top]
        self._top_indptr = np.concatenate([[0], np.cumsum(np.bincount(cols[top], minlength=a.shape[1]))]).astype(
            np.int64
        )
        self._top_shape = (m, a.shape[1])
        self._bottom_take = np.flatnonzero(~top)
        self._bottom_rows = rows[~top] - m
        self._bottom_cols = cols[~top]

    def top(self, a: CscArrays) -> CscArrays:
        """Rows ``0 … m−1`` of ``a`` (of this pattern); the pattern arrays are shared between calls."""
        return CscArrays(np.take(a.data, self._top_take), self._top_indices, self._top_indptr, self._top_shape)

    def bottom_product(self, a: CscArrays, x: np.ndarray) -> np.ndarray:
        """``A[m:] @ x`` for ``a`` of this pattern."""
        weights = np.take(a.data, self._bottom_take) * np.take(x, self._bottom_cols)
        return np.bincount(self._bottom_rows, weights=weights, minlength=self.n_bottom)


class ScreenedQpSolver:
    """A :class:`QpSolver` for QPs whose rows from ``first_screened`` on are rarely active
    (the MPC's wheel-rate bounds): it first solves the QP without them; a solution that
    satisfies them is the full QP's solution too (the optimum of a relaxation that is
    feasible for the original), returned with ``screened = True`` and zero multipliers
    for those rows. Otherwise the full QP is solved (its own warm-started OSQP); the
    outcome then reports both solves' time and iterations.

    Measured (this machine, 300 MPC QPs of a hopping run, condensed, N = 20): 88 µs per
    warm-started solve without the 60 wheel rows vs 168 µs with them, same iterations;
    the bounds were never active.
    """

    def __init__(self, settings: dict[str, Any], first_screened: int):
        self.settings = dict(settings)
        self.first_screened = first_screened
        self.relaxed = QpSolver(settings)
        self.full = QpSolver(settings)
        self._split: RowSplit | None = None
        self.full_solves = 0

    def _row_split(self, a: CscArrays) -> RowSplit:
        split = self._split
        if split is None or not _same(split.pattern, a) or split.m != self.first_screened:
            split = self._split = RowSplit(a, self.first_screened)
        return split

    def solve(self, problem: QpProblem, x0: np.ndarray | None = None) -> QpSolution:
        """Solve ``problem`` (see the class docstring); ``x0`` warm-starts the primal."""
        m = self.first_screened
        if m >= problem.A_csc.shape[0]:
            return self.full.solve(problem, x0=x0)
        split = self._row_split(problem.A_csc)
        relaxed = QpProblem(problem.P_csc, problem.q, split.top(problem.A_csc), problem.l[:m], problem.u[:m])
        sol = self.relaxed.solve(relaxed, x0=x0)
        if sol.ok:
            ax = split.bottom_product(problem.A_csc, sol.x)
            if bool((ax >= problem.l[m:]).all()) and bool((ax <= problem.u[m:]).all()):
                y = np.concatenate([sol.y, np.zeros(split.n_bottom)])
                return replace(sol, y=y, screened=True)
        self.full_solves += 1
        full = self.full.solve(problem, x0=x0)
        return replace(
            full,
            iterations=full.iterations + sol.iterations,
            solve_ms=full.solve_ms + sol.solve_ms,
            osqp_ms=full.osqp_ms + sol.osqp_ms,
        )


def _same(pattern: tuple[np.ndarray, np.ndarray], m: CscArrays) -> bool:
    """``m`` has the pattern ``(indices, indptr)`` (the same objects, or equal arrays)."""
    indices, indptr = pattern
    if m.indices is indices and m.indptr is indptr:
        return True
    return np.array_equal(indptr, m.indptr) and np.array_equal(indices, m.indices)


def solve_once(problem: QpProblem, settings: dict[str, Any]) -> QpSolution:
    """Solve ``problem`` from a cold start with ``settings`` (tests, saved-QP replays)."""
    return QpSolver(settings).solve(problem)
