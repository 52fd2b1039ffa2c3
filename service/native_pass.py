r"""One SQP pass's QP by one native call (service/native_pass.cpp, in the kernel library of
:mod:`service.native`): from a native rollout's chart model to OSQP's arrays.

:class:`NativeQpPass` does in C++ what :meth:`service.mpc.Mpc.affine_model` (the exponential per
node, the impact maps folded in), :meth:`service.mpc_cost.StageCost.about` (the velocity block
about the rollout) and :meth:`service.qp.QpBuilder.build` (the condensed products, P and A in the
builder's CSC order, the bounds) do in about 40 NumPy calls, for the case the MPC meets on every
update with a constant reference orientation: the condensed formulation, ``"expm"``, and no chart
change between steps (``chart = "single"``, or equal chart bases). The MPC falls back to the
Python path otherwise; the tests hold the two equal on closed-loop updates.
"""

from __future__ import annotations

import ctypes
import itertools
from dataclasses import dataclass
from typing import Final

import numpy as np

from service import layout
from service.native import Layout, NativeError, NativeRolloutArrays
from service.native_osqp import NativeScreenedQpSolver
from service.qp import QpBuilder
from service.qp_problem import CscArrays, QpProblem, QpSolution

_P = ctypes.c_void_p

#: Statuses of ``archer_qp_pass``.
_REFUSALS: Final = {
    -1: "a step that is not > 0 s or a QP state of another size",
    -2: "an index out of range (QP state, impact step or CSC source)",
    -3: "an OSQP session without a pattern",
}


class _Args(ctypes.Structure):
    """``ArcherQpPass`` of native_pass.cpp (the same order)."""

    _fields_ = [(name, ctypes.c_int) for name in ("n", "nz", "nx", "nu", "nc", "w0", "nw", "n_impacts", "lin_vel")]
    _fields_ += [("p_nnz", ctypes.c_int64), ("a_nnz", ctypes.c_int64)]
    _fields_ += [
        (name, _P)
        for name in (
            "keep",
            "cost_rows",
            "a_mat",
            "b_mat",
            "f_vec",
            "z",
            "rot",
            "inputs",
            "dts",
            "impact_steps",
            "impact_rows",
            "impact_v_plus",
            "impact_z",
            "pre_v",
            "perm",
            "cost_q",
            "cost_ref",
            "vel_ref",
            "w_vel",
            "rdiag",
            "u_max",
            "wheel_lo",
            "wheel_hi",
            "p_src",
            "a_src",
            "ad",
            "bd",
            "cd",
            "q_stage",
            "r_stage",
            "h_full",
            "wheel_g_mat",
            "wheel_g_vec",
            "p_data",
            "q_vec",
            "a_data",
            "l_vec",
            "u_vec",
            "seconds",
        )
    ]


def refusal(status: int) -> str:
    """What a non-zero status of ``archer_qp_pass`` / ``archer_qp_pass_solve`` means."""
    return _REFUSALS.get(status, f"osqp_setup error {status - 100}" if status > 100 else f"status {status}")


@dataclass
class PassHorizon:
    """What every pass of one update reads besides its rollout: the static stage cost ``cost_q``
    (n, 17, 17) and ``cost_ref`` (n, 17), the world velocity targets ``vel_ref`` (n+1, 3) m/s and
    their weight ``w_vel`` (3, 3), the torque bound ``u_max`` (3,) N·m and the wheel-rate bounds
    ``wheel_lo``/``wheel_hi`` (n, 3) rad/s."""

    cost_q: np.ndarray
    cost_ref: np.ndarray
    vel_ref: np.ndarray
    w_vel: np.ndarray
    u_max: np.ndarray
    wheel_lo: np.ndarray
    wheel_hi: np.ndarray


@dataclass
class PassResult:
    """One pass: the QP, the discrete model (Ad, Bd, cd) over the QP state, the stage weights and
    targets used (Q, z_ref), and the wall times (ms) of the model (discretization and impacts)
    and of the QP (cost, condensing, OSQP's arrays); ``solution`` the QP's when the pass was
    run with a native solver (warm-started from the inputs), else None."""

    problem: QpProblem
    Ad: np.ndarray
    Bd: np.ndarray
    cd: np.ndarray
    Q: np.ndarray
    z_ref: np.ndarray
    model_ms: float
    qp_ms: float
    solution: QpSolution | None = None


class NativeQpPass:
    """The fused pass for one :class:`service.qp.QpBuilder` layout (``"condensed"``, with its
    native condenser, so the library is loaded), reading the chart model in place from the
    buffer of an n-node native rollout (``layout``: :meth:`service.native.NativeRollout.layout`),
    ``perm`` the model's velocity order (z[VEL] = v[perm]), ``rdiag`` (3,) the input weights.

    :meth:`set_horizon` once per update, then :meth:`run` per pass. The arrays' addresses are
    taken once (a NumPy address costs ≈ 1 µs, and a pass reads 25 arrays)."""

    def __init__(self, builder: QpBuilder, perm: np.ndarray, rdiag: np.ndarray, layout_n: Layout):
        if builder.formulation != "condensed" or builder.condenser is None:
            raise NativeError("native QP pass: needs the condensed builder with the native condenser")
        n, nx, nu, nw = builder.n, builder.nz, builder.nu, builder.nw
        if layout_n.shapes["dts"] != (n,) or layout_n.shapes["A"] != (n, layout.NZ, layout.NZ):
            raise NativeError(f"native QP pass: a rollout layout of {layout_n.shapes['dts']} nodes for a {n}-node QP")
        self.builder = builder
        self.layout = layout_n
        self._lib = builder.condenser._lib
        self._fn = self._lib.archer_qp_pass
        self._fn.restype = ctypes.c_int
        self._fn.argtypes = [ctypes.POINTER(_Args)]
        self._fn_solve = self._lib.archer_qp_pass_solve
        self._fn_solve.restype = ctypes.c_int
        self._fn_solve.argtypes = [ctypes.POINTER(_Args), _P, _P, _P]
        nv = nu * n
        self._keep = np.ascontiguousarray(layout.QP_STATE, dtype=np.int32)
        self._rows = np.ascontiguousarray(builder.cost_rows, dtype=np.int32)
        self._perm = np.ascontiguousarray(perm, dtype=np.int32)
        self._p_src = np.ascontiguousarray(builder.P_pattern.src, dtype=np.int64)
        self._a_src = np.ascontiguousarray(builder.A_pattern.src, dtype=np.int64)
        self._rdiag = np.ascontiguousarray(rdiag, dtype=float)
        self._h = np.empty((nv, nv))
        self._wheel_g = np.empty((n, max(nw, 1), nv))
        self._wheel_off = np.empty((n, max(nw, 1)))
        self._seconds = np.zeros(2)
        self._steps = np.zeros(n, dtype=np.int32)
        a = _Args()
        a.n, a.nz, a.nx, a.nu, a.nc, a.nw = n, layout.NZ, nx, nu, len(self._rows), nw
        a.w0 = builder.wheel_rates.start if nw else 0
        a.lin_vel = layout.QP_LIN_VEL.start
        a.p_nnz, a.a_nnz = len(self._p_src), len(self._a_src)
        for name, arr in (
            ("keep", self._keep),
            ("cost_rows", self._rows),
            ("perm", self._perm),
            ("p_src", self._p_src),
            ("a_src", self._a_src),
            ("rdiag", self._rdiag),
            ("h_full", self._h),
            ("wheel_g_mat", self._wheel_g),
            ("wheel_g_vec", self._wheel_off),
            ("seconds", self._seconds),
            ("impact_steps", self._steps),
        ):
            setattr(a, name, arr.ctypes.data)
        self._args = a
        m = builder.n_con
        sizes = (n * nx * nx, n * nx * nu, n * nx, n * nx * nx, n * nx, a.p_nnz, nv, a.a_nnz, m, m)
        #: where ad, bd, cd, Q, z_ref, P data, q, A data, l, u start in the output buffer (doubles), and its size
        self._out_offsets = [0, *np.cumsum(sizes).tolist()]
        self._out_size = self._out_offsets[-1]
        #: the rollout buffer's arrays the pass reads: (Args field, layout name), byte offsets
        self._in_offsets = [
            (field, 8 * layout_n.slices[name].start)
            for field, name in (
                ("a_mat", "A"),
                ("b_mat", "B"),
                ("f_vec", "f"),
                ("z", "z"),
                ("rot", "rot"),
                ("dts", "dts"),
                ("impact_rows", "impact_rows"),
                ("impact_v_plus", "impact_v_plus"),
                ("impact_z", "impact_z"),
                ("pre_v", "pre_v"),
            )
        ]
        self.horizon: PassHorizon | None = None
        #: passes whose QP was solved in the same call (:meth:`run` with a solver)
        self.solved = 0

    @property
    def args_address(self) -> int:
        """The address of this pass's ``ArcherQpPass`` (for a kernel that runs passes with it:
        :mod:`service.native_sqp`, which points its buffers at each pass and calls :meth:`detach` after)."""
        return ctypes.addressof(self._args)

    @property
    def output_offsets(self) -> list[int]:
        """Where Ad, Bd, cd, Q, z_ref, P data, q, A data, l, u start in a pass's output (doubles), and its size."""
        return list(self._out_offsets)

    def set_impact_steps(self, steps: list[int]) -> None:
        """The impact steps of the next passes (at most n)."""
        if len(steps) > self.builder.n:
            raise NativeError(f"native QP pass: {len(steps)} impact steps in {self.builder.n} nodes")
        self._steps[: len(steps)] = steps
        self._args.n_impacts = len(steps)

    def detach(self) -> None:
        """Point the arguments away from a call's buffers again (inputs, the rollout's arrays, the times)."""
        a = self._args
        a.inputs = a.a_mat = None
        a.seconds = self._seconds.ctypes.data

    def set_horizon(self, h: PassHorizon) -> None:
        """Take the arrays of one update (kept referenced until the next call). Raises
        :class:`NativeError` for arrays of another shape."""
        b = self.builder
        n, nx, nu, nw = b.n, b.nz, b.nu, b.nw
        checked = (
            ("cost_q", h.cost_q, (n, nx, nx)),
            ("cost_ref", h.cost_ref, (n, nx)),
            ("vel_ref", h.vel_ref, (n + 1, 3)),
            ("w_vel", h.w_vel, (3, 3)),
            ("u_max", h.u_max, (nu,)),
            ("wheel_lo", h.wheel_lo, (n, nw) if nw else h.wheel_lo.shape),
            ("wheel_hi", h.wheel_hi, (n, nw) if nw else h.wheel_hi.shape),
        )
        a = self._args
        for name, arr, shape in checked:
            if arr.shape != shape or arr.dtype != np.float64 or not arr.flags.c_contiguous:
                raise NativeError(f"native QP pass: {name} must be C-contiguous float64 {shape}, got {arr.shape}")
            setattr(a, name, arr.ctypes.data)
        self.horizon = h

    def run(
        self,
        rollout: NativeRolloutArrays,
        inputs: np.ndarray,
        impact_steps: list[int],
        solver: NativeScreenedQpSolver | None = None,
    ) -> PassResult:
        """The QP of one pass about a native rollout with its chart model (``rollout``, of this
        pass's layout), its inputs (n, 3) N·m and impact steps, in fresh arrays; given a native
        ``solver``, also its solution in the same call (``archer_qp_pass_solve``: the solver's
        :meth:`~service.native_osqp.NativeScreenedQpSolver.solve` with the inputs as the warm
        start). Raises :class:`NativeError` without a horizon, for another rollout layout, inputs
        of another shape or a refused call."""
        b = self.builder
        n, nx, nu = b.n, b.nz, b.nu
        if self.horizon is None:
            raise NativeError("native QP pass: set_horizon first")
        if rollout.layout is not self.layout or rollout.chart_model is None:
            raise NativeError("native QP pass: needs a rollout of this layout with its chart model")
        if inputs.shape != (n, nu) or inputs.dtype != np.float64 or not inputs.flags.c_contiguous:
            raise NativeError(f"native QP pass: inputs must be C-contiguous float64 ({n}, {nu}), got {inputs.shape}")
        self.set_impact_steps(impact_steps)
        a = self._args
        base = rollout.address
        for field, offset in self._in_offsets:
            setattr(a, field, base + offset)
        a.inputs = inputs.ctypes.data
        out = np.empty(self._out_size)  # every output in one fresh buffer
        base = out.ctypes.data
        offsets = self._out_offsets
        a.ad, a.bd, a.cd, a.q_stage, a.r_stage, a.p_data, a.q_vec, a.a_data, a.l_vec, a.u_vec = (
            base + 8 * offset for offset in offsets[:-1]
        )
        ad, bd, cd, q_stage, r_stage, p_data, q_vec, a_data, l_vec, u_vec = (
            out[start:stop] for start, stop in itertools.pairwise(offsets)
        )
        problem = QpProblem(
            P_csc=CscArrays(p_data, b.P_pattern.indices, b.P_pattern.indptr, b.P_pattern.shape),
            q=q_vec,
            A_csc=CscArrays(a_data, b.A_pattern.indices, b.A_pattern.indptr, b.A_pattern.shape),
            l=l_vec,
            u=u_vec,
        )
        solution = None
        if solver is None:
            status = self._fn(ctypes.byref(a))
        else:
            nx_qp, m = solver.accept(problem)
            xy = np.empty(nx_qp + m)
            status = self._fn_solve(ctypes.byref(a), solver.handle, xy.ctypes.data, solver.info_address)
        self.detach()  # nothing dangling
        if status != 0:
            dts = rollout.layout.view(rollout.buffer, "dts").tolist()
            what = refusal(status)
            raise NativeError(f"native QP pass: refused ({what}; steps {dts})")
        if solver is not None:
            solution = solver.outcome(xy, nx_qp)
            self.solved += 1
        return PassResult(
            problem=problem,
            Ad=ad.reshape(n, nx, nx),
            Bd=bd.reshape(n, nx, nu),
            cd=cd.reshape(n, nx),
            Q=q_stage.reshape(n, nx, nx),
            z_ref=r_stage.reshape(n, nx),
            model_ms=float(self._seconds[0]) * 1e3,
            qp_ms=float(self._seconds[1]) * 1e3,
            solution=solution,
        )
