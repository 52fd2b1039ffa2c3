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
from service.linearize import ChartModel
from service.native import NativeError
from service.qp import QpBuilder
from service.qp_problem import CscArrays, QpProblem

_P = ctypes.c_void_p

#: Statuses of ``archer_qp_pass``.
_REFUSALS: Final = {
    -1: "a step that is not > 0 s or a QP state of another size",
    -2: "an index out of range (QP state, impact step or CSC source)",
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


@dataclass
class PassInputs:
    """What one pass reads besides the rollout's chart model: the rollout's inputs (n, 3) N·m,
    steps (n,) s, pre-impact velocities ``pre_v`` (n, nv; Pinocchio order, the impact steps' rows)
    and impact steps; the static stage cost ``cost_q`` (n, 17, 17), ``cost_ref`` (n, 17), the world
    velocity targets ``vel_ref`` (n+1, 3) m/s and weight ``w_vel`` (3, 3); the torque bound
    ``u_max`` (3,) N·m and the wheel-rate bounds ``wheel_lo``/``wheel_hi`` (n, 3) rad/s."""

    inputs: np.ndarray
    dts: np.ndarray
    pre_v: np.ndarray
    impact_steps: list[int]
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
    and of the QP (cost, condensing, OSQP's arrays)."""

    problem: QpProblem
    Ad: np.ndarray
    Bd: np.ndarray
    cd: np.ndarray
    Q: np.ndarray
    z_ref: np.ndarray
    model_ms: float
    qp_ms: float


class NativeQpPass:
    """The fused pass for one :class:`service.qp.QpBuilder` layout (``"condensed"``, with its
    native condenser, so the library is loaded) and a model with ``nv`` velocities (``perm``:
    z[VEL] = v[perm])."""

    def __init__(self, builder: QpBuilder, perm: np.ndarray, rdiag: np.ndarray):
        if builder.formulation != "condensed" or builder.condenser is None:
            raise NativeError("native QP pass: needs the condensed builder with the native condenser")
        self.builder = builder
        self._lib = builder.condenser._lib
        self._fn = self._lib.archer_qp_pass
        self._fn.restype = ctypes.c_int
        self._fn.argtypes = [ctypes.POINTER(_Args)]
        n, nx, nu, nw = builder.n, builder.nz, builder.nu, builder.nw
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
        self._no_steps = np.zeros(1, dtype=np.int32)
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
        ):
            setattr(a, name, arr.ctypes.data)
        self._args = a
        sizes = (
            n * nx * nx,
            n * nx * nu,
            n * nx,
            n * nx * nx,
            n * nx,
            a.p_nnz,
            nv,
            a.a_nnz,
            builder.n_con,
            builder.n_con,
        )
        #: where ad, bd, cd, Q, z_ref, P data, q, A data, l, u start in the output buffer (doubles), and its size
        self._out_offsets = [0, *np.cumsum(sizes).tolist()]
        self._out_size = self._out_offsets[-1]
        self._nvm = layout.NZ // 2

    def run(self, model: ChartModel, x: PassInputs) -> PassResult:
        """The QP of one pass about a native rollout's chart model ``model``
        (:class:`service.linearize.ChartModel` with its impact rows), in fresh arrays. Raises
        :class:`NativeError` for arrays of another shape or a refused call."""
        if model.impacts is None:
            raise NativeError("native QP pass: needs the native rollout's chart model with its impact rows")
        b = self.builder
        n, nx, nu, nw = b.n, b.nz, b.nu, b.nw
        nz, nvm = layout.NZ, self._nvm
        checked = (
            ("A", model.A, (n, nz, nz)),
            ("B", model.B, (n, nz, nu)),
            ("f", model.f, (n, nz)),
            ("z", model.z, (n + 1, nz)),
            ("rot", model.rot, (n + 1, 3, 3)),
            ("impact rows", model.impacts.rows, (n, nvm, nz)),
            ("impact v_plus", model.impacts.v_plus, (n, nvm)),
            ("impact z", model.impacts.z_config, (n, nz - nvm)),
        )
        inputs = np.ascontiguousarray(x.inputs, dtype=float)
        dts = np.ascontiguousarray(x.dts, dtype=float)
        wheel_lo = np.ascontiguousarray(x.wheel_lo, dtype=float)
        wheel_hi = np.ascontiguousarray(x.wheel_hi, dtype=float)
        u_max = np.ascontiguousarray(x.u_max, dtype=float)
        w_vel = np.ascontiguousarray(x.w_vel, dtype=float)
        more = (
            ("inputs", inputs, (n, nu)),
            ("dts", dts, (n,)),
            ("pre_v", x.pre_v, (n, nvm)),
            ("cost_q", x.cost_q, (n, nx, nx)),
            ("cost_ref", x.cost_ref, (n, nx)),
            ("vel_ref", x.vel_ref, (n + 1, 3)),
            ("w_vel", w_vel, (3, 3)),
            ("u_max", u_max, (nu,)),
            ("wheel_lo", wheel_lo, (n, nw) if nw else wheel_lo.shape),
            ("wheel_hi", wheel_hi, (n, nw) if nw else wheel_hi.shape),
        )
        for name, arr, shape in checked + more:
            if arr.shape != shape or arr.dtype != np.float64 or not arr.flags.c_contiguous:
                raise NativeError(f"native QP pass: {name} must be C-contiguous float64 {shape}, got {arr.shape}")
        steps = np.ascontiguousarray(x.impact_steps, dtype=np.int32) if x.impact_steps else self._no_steps
        out = np.empty(self._out_size)  # every output in one fresh buffer
        base = out.ctypes.data
        a = self._args
        a.n_impacts = len(x.impact_steps)
        a.impact_steps = steps.ctypes.data
        chart_arrays = (model.A, model.B, model.f, model.z, model.rot)
        a.a_mat, a.b_mat, a.f_vec, a.z, a.rot = (arr.ctypes.data for arr in chart_arrays)
        a.impact_rows = model.impacts.rows.ctypes.data
        a.impact_v_plus = model.impacts.v_plus.ctypes.data
        a.impact_z = model.impacts.z_config.ctypes.data
        a.inputs, a.dts, a.pre_v = inputs.ctypes.data, dts.ctypes.data, x.pre_v.ctypes.data
        a.cost_q, a.cost_ref, a.vel_ref = x.cost_q.ctypes.data, x.cost_ref.ctypes.data, x.vel_ref.ctypes.data
        a.w_vel, a.u_max = w_vel.ctypes.data, u_max.ctypes.data
        a.wheel_lo, a.wheel_hi = wheel_lo.ctypes.data, wheel_hi.ctypes.data
        offsets = self._out_offsets
        a.ad, a.bd, a.cd, a.q_stage, a.r_stage, a.p_data, a.q_vec, a.a_data, a.l_vec, a.u_vec = (
            base + 8 * offset for offset in offsets[:-1]
        )
        status = self._fn(ctypes.byref(a))
        if status != 0:
            raise NativeError(f"native QP pass: refused ({_REFUSALS.get(status, status)}; steps {dts.tolist()})")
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
        return PassResult(
            problem=problem,
            Ad=ad.reshape(n, nx, nx),
            Bd=bd.reshape(n, nx, nu),
            cd=cd.reshape(n, nx),
            Q=q_stage.reshape(n, nx, nx),
            z_ref=r_stage.reshape(n, nx),
            model_ms=float(self._seconds[0]) * 1e3,
            qp_ms=float(self._seconds[1]) * 1e3,
        )
