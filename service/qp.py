r"""The MPC's quadratic program (paper eq. 14): the pure builder (condensing or the sparse layout).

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

The problem and solution types are in :mod:`service.qp_problem`, the OSQP executor in
:mod:`service.qp_solver`.

Choice of formulation — condensed, by measurement (this 2-vCPU machine, N = 20,
OSQP 1.1.3, matrix values changing every solve as in the SQP):

- QP alone, random stable systems, warm-started: condensed build 0.66–0.88 ms +
  solve 0.74 ms (p50); sparse build 0.26–0.50 ms + solve 2.2–3.7 ms (the sparse
  KKT carries 19 dense 20×20 Ad blocks and is refactored on every value change).
- Whole MPC update (``archer bench mpc``, 200 closed-loop hopping updates, same
  session): condensed p50 7.5 ms with 1.1 ms in the two QP solves; sparse p50
  13.2 ms with 7.2 ms in the solves.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from service import layout
from service.qp_problem import CscArrays, Formulation, QpError, QpProblem

if TYPE_CHECKING:
    from service.native_qp import NativeCondenser

#: Index of the wheel rates θ̇ in the model's chart state z (docs/mpc-interface.md); the
#: default of :class:`QpBuilder`'s ``wheel_rates``.
WHEEL_RATE_SLICE = layout.THETA_DOT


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
        native_condensing: bool = False,
    ):
        """``q_mask`` (nz, nz) bool: where Q may be nonzero (default everywhere); entries of Q
        outside it are ignored. Rows/columns of z without any weight are left out of the
        condensed Hessian products. ``wheel_rates``: where θ̇ sits in z (the bounded rows).
        ``native_condensing``: the condensed products (prediction, Hessian, gradient, wheel rows)
        by the C++ kernel (:mod:`service.native_qp`) instead of NumPy, the same formulas."""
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
        self.condenser: NativeCondenser | None = None
        if native_condensing and formulation == "condensed":
            from service.native_qp import NativeCondenser  # the kernel library; NumPy-only users never load it

            self.condenser = NativeCondenser(
                horizon, nz, nu, self.cost_rows, wheel_rates if wheel_speed_constraints else None
            )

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

    def _condense(
        self,
        z0: np.ndarray,
        Ad: np.ndarray,
        Bd: np.ndarray,
        cd: np.ndarray,
        Q: np.ndarray,
        r: np.ndarray,
        rdiag: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The condensed products (the reference of :class:`service.native_qp.NativeCondenser`):
        ``H = 2 (Σ G_kᵀ Q_k G_k + R̄)`` (nv, nv), ``q = 2 Σ G_kᵀ Q_k (g_k − r_k)``, and the wheel-rate
        rows of G (N, nw, nv) and g (N, nw) (views into the builder's buffer)."""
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
        return H, qvec, G[:, self.wheel_rates, :], g[:, self.wheel_rates]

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
        if self.condenser is not None:
            H, qvec, wheel_G, wheel_g = self.condenser.condense(z0, Ad, Bd, cd, Q, r, rdiag)
        else:
            H, qvec, wheel_G, wheel_g = self._condense(z0, Ad, Bd, cd, Q, r, rdiag)
        P = self.P_pattern.matrix(H.ravel())  # OSQP reads the upper triangle only
        if self.nw:
            assert wheel_lo is not None and wheel_hi is not None
            src = self._a_source
            src[1:] = wheel_G.ravel()
            off = wheel_g.ravel()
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
