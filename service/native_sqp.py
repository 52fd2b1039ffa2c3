r"""Every SQP pass of one MPC update and its final rollout by one native call (``archer_sqp_run``
in service/native_pass.cpp): what :meth:`service.mpc.Mpc.update`'s loop does over the fused pass
(:mod:`service.native_pass`) and the native rollout (:mod:`service.native`), with the same
kernels called in the same order, so its plans are that loop's bit for bit
(``tests/test_native_sqp.py``):

    roll 0 of the guess (derivatives and chart model)
    for pass k: roll k finite? → QP k about roll k, solved warm from its inputs → solved?
                → u_{k+1} = clip(x_k, −u_max, u_max) → roll k+1 (chart model unless the last) → finite?

The call stops at the first non-finite rollout or failed QP, as the loop does; what it stopped
on is :class:`SqpRun`'s data. The rollouts, the QPs and their solutions stay in the call's
buffers, and :class:`SqpRun` builds the loop's objects from them (views) only when asked: an
update reads the outcome, the last good inputs and the last rollout's knots.
"""

from __future__ import annotations

import ctypes
import itertools
from dataclasses import dataclass
from typing import Final

import numpy as np

from service.mpc_rollout import NativeRolloutRunner, Rollout
from service.native import Layout, NativeError, ScheduleCodes
from service.native_osqp import NativeScreenedQpSolver, solution_of
from service.native_pass import NativeQpPass, refusal
from service.qp_problem import CscArrays, QpProblem, QpSolution
from service.schedule import Schedule
from service.status import QpStatus

_P = ctypes.c_void_p
_INFO: Final = 8  # archer_osqp_solve's outcome entries

#: What ``archer_sqp_run`` stopped on (its ``ArcherSqpStop``).
DONE, ROLLOUT_NON_FINITE, QP_FAILED, PASS_REFUSED = 0, 1, 2, 3

#: The rollout arrays a pass reads, in ``ArcherSqp.in_at``'s order (:class:`service.native.Layout` names).
_PASS_INPUTS: Final = ("A", "B", "f", "z", "rot", "dts", "impact_rows", "impact_v_plus", "impact_z", "pre_v")
#: The regions of rollout 0 every later rollout of the update starts from: q₀, v₀, cable forces, steps, bases.
_STARTS: Final = ("q0", "v0", "forces", "dts", "bases")


class _Args(ctypes.Structure):
    """``ArcherSqp`` of native_pass.cpp (the same order)."""

    _fields_ = [(name, ctypes.c_int) for name in ("n", "nu", "passes", "n_copies")]
    _fields_ += [(name, ctypes.c_int64) for name in ("rollout_size", "inputs_at", "knots_at", "knots_size")]
    _fields_ += [("copies", _P), ("in_at", _P), ("out_size", ctypes.c_int64), ("out_at", _P)]
    _fields_ += [("xy_size", ctypes.c_int64)]
    _fields_ += [
        (name, _P)
        for name in (
            "rollout",
            "modes",
            "impacts",
            "session",
            "pass_args",
            "u_max",
            "rollouts",
            "outs",
            "xy",
            "info",
            "seconds",
            "walls",
            "outcome",
            "error",
        )
    ]
    _fields_ += [("error_size", ctypes.c_int)]


@dataclass
class SqpRun:
    """One :meth:`NativeSqp.run`: ``good`` passes (each followed by a finite rollout), ``solved``
    QPs, what it stopped on (``stop``: :data:`DONE`, :data:`ROLLOUT_NON_FINITE` with ``detail``
    the rollout, :data:`QP_FAILED` with ``detail`` the pass), and the call's buffers: rollout k
    (k < :attr:`rollouts_run`) in ``rollouts[k]``, pass k's (k < ``solved``) arrays, ``[x, y]`` and outcome in
    ``outs[k]``, ``xy[k]``, ``info[k]``; ``seconds[k]`` pass k's (model, QP) s; ``walls`` the
    wall s of the rollouts (passes + 1), then of the passes."""

    sqp: NativeSqp
    codes: ScheduleCodes
    good: int
    solved: int
    stop: int
    detail: int
    rollouts: np.ndarray
    outs: np.ndarray
    xy: np.ndarray
    info: np.ndarray
    seconds: np.ndarray
    walls: np.ndarray

    @property
    def qp_status(self) -> QpStatus:
        """The loop's ``qp_status``: the last QP's, or ROLLOUT_NON_FINITE when a rollout stopped it."""
        if self.stop == ROLLOUT_NON_FINITE:
            return QpStatus.ROLLOUT_NON_FINITE
        if self.solved == 0:
            return QpStatus.NONE
        return QpStatus.of_osqp(int(self.info[self.solved - 1, 0]))

    @property
    def iterations(self) -> int:
        """OSQP iterations of every QP solved."""
        return int(self.info[: self.solved, 1].sum())

    @property
    def residuals(self) -> tuple[float, float]:
        """The last solved QP's primal and dual residuals (NaN without one)."""
        if self.solved == 0:
            return (float("nan"), float("nan"))
        row = self.info[self.solved - 1]
        return (float(row[2]), float(row[3]))

    @property
    def rollouts_run(self) -> int:
        """How many rollouts ran: the first, and one after every QP that solved."""
        return 1 + self.solved - (1 if self.stop == QP_FAILED else 0)

    def inputs(self, k: int) -> np.ndarray:
        """Rollout k's inputs (n, 3) N·m (a view): the guess for k = 0, else pass k−1's clipped solution."""
        return self.sqp.layout.view(self.rollouts[k], "inputs")

    def rollout(self, k: int) -> Rollout:
        """Rollout k as the loop's :class:`service.mpc_rollout.Rollout` (views; no derivative views)."""
        lay = self.sqp.layout
        buffer = self.rollouts[k]
        qs, vs, taus, pre_q, pre_v = lay.views(buffer, ("qs", "vs", "taus", "pre_q", "pre_v"))
        derivatives = k < self.sqp.passes  # the last rollout has neither derivatives nor their time
        out = Rollout(qs, vs, taus, linearize_s=float(buffer[-1]) if derivatives else 0.0)
        for step in self.codes.impact_steps:
            out.pre[step] = (pre_q[step], pre_v[step])
        return out

    def problem(self, k: int) -> QpProblem:
        """Pass k's QP (views into its output)."""
        b = self.sqp.qp_pass.builder
        p_data, q_vec, a_data, l_vec, u_vec = (
            self.outs[k, start:stop] for start, stop in itertools.pairwise(self.sqp.out_offsets[5:])
        )
        return QpProblem(
            P_csc=CscArrays(p_data, b.P_pattern.indices, b.P_pattern.indptr, b.P_pattern.shape),
            q=q_vec,
            A_csc=CscArrays(a_data, b.A_pattern.indices, b.A_pattern.indptr, b.A_pattern.shape),
            l=l_vec,
            u=u_vec,
        )

    def solution(self, k: int) -> QpSolution:
        """Pass k's QP solution (k < ``solved``)."""
        return solution_of(self.info[k], self.xy[k], self.sqp.n_variables)


class NativeSqp:
    """``passes`` SQP passes by one call, over the fused pass ``qp_pass`` (its horizon set for
    the update by :meth:`service.native_pass.NativeQpPass.set_horizon`), the rollout ``runner``'s
    kernel of the same n-node layout and the native ``solver`` (whose session takes the builder's
    pattern here), the candidates clipped to ``±u_max`` (3,) N·m."""

    def __init__(
        self,
        runner: NativeRolloutRunner,
        qp_pass: NativeQpPass,
        solver: NativeScreenedQpSolver,
        passes: int,
        u_max: np.ndarray,
    ):
        b = qp_pass.builder
        kernel = runner.kernel
        if passes < 1:
            raise NativeError(f"native SQP: {passes} passes (at least 1)")
        self.layout: Layout = kernel.layout(b.n)
        if self.layout is not qp_pass.layout:
            raise NativeError("native SQP: the rollout kernel's layout is not the pass's")
        if u_max.shape != (b.nu,):
            raise NativeError(f"native SQP: u_max of shape {u_max.shape}, expected ({b.nu},)")
        self.runner, self.qp_pass, self.solver, self.passes = runner, qp_pass, solver, passes
        self._fn = kernel.library.archer_sqp_run
        self._fn.restype = ctypes.c_int
        self._fn.argtypes = [ctypes.POINTER(_Args)]
        self._u_max = np.ascontiguousarray(u_max, dtype=float)
        lay = self.layout
        starts = [getattr(lay, name) for name in _STARTS]
        self._copies = np.array([[s.start, s.stop - s.start] for s in starts], dtype=np.int64)
        self._in_at = np.array([lay.slices[name].start for name in _PASS_INPUTS], dtype=np.int64)
        #: where a pass's ad, bd, cd, Q, z_ref, P data, q, A data, l, u start in its output, and its size
        self.out_offsets: list[int] = qp_pass.output_offsets
        self._out_at = np.array(self.out_offsets[:10], dtype=np.int64)
        # a problem of the builder's pattern, for the session to take it once
        pp, ap = b.P_pattern, b.A_pattern
        self._pattern = QpProblem(
            P_csc=CscArrays(np.zeros(pp.indices.size), pp.indices, pp.indptr, pp.shape),
            q=np.zeros(b.n_var),
            A_csc=CscArrays(np.zeros(ap.indices.size), ap.indices, ap.indptr, ap.shape),
            l=np.zeros(b.n_con),
            u=np.zeros(b.n_con),
        )
        self.n_variables, m = solver.accept(self._pattern)
        self._xy_size = self.n_variables + m
        self._seconds = np.zeros((passes, 2))
        self._walls = np.zeros(2 * passes + 1)
        self._outcome = np.zeros(4, dtype=np.int32)
        self._error = ctypes.create_string_buffer(512)
        a = _Args()
        a.n, a.nu, a.passes, a.n_copies = b.n, b.nu, passes, len(self._copies)
        a.rollout_size, a.inputs_at = lay.size, lay.inputs.start
        a.knots_at, a.knots_size = lay.knots.start, lay.knots.stop - lay.knots.start
        a.out_size, a.xy_size = self.out_offsets[-1], self._xy_size
        a.rollout = kernel.handle
        a.pass_args = qp_pass.args_address
        a.error_size = len(self._error)
        for name, arr in (
            ("copies", self._copies),
            ("in_at", self._in_at),
            ("out_at", self._out_at),
            ("u_max", self._u_max),
            ("seconds", self._seconds),
            ("walls", self._walls),
            ("outcome", self._outcome),
        ):
            setattr(a, name, arr.ctypes.data)
        a.error = ctypes.addressof(self._error)
        self._args = a
        #: updates run by one call
        self.runs = 0

    def run(
        self,
        q0: np.ndarray,
        v0: np.ndarray,
        inputs: np.ndarray,
        forces: np.ndarray,
        dts: np.ndarray,
        bases: np.ndarray,
        sched: Schedule,
    ) -> SqpRun:
        """The update's passes from ``(q0, v0)`` with the guess ``inputs`` (n, 3) N·m, cable forces
        ``forces`` (n,) N, steps ``dts`` (n,) s and chart ``bases`` (n+1, 4) over ``sched``'s
        modes and impacts, in fresh buffers. Raises :class:`NativeError` for a rollout that threw, a pass the
        kernel refused, or a solver session that lost the builder's pattern."""
        qp_pass, lay, passes = self.qp_pass, self.layout, self.passes
        if qp_pass.horizon is None:
            raise NativeError("native SQP: set the pass's horizon first")
        n = qp_pass.builder.n
        if len(dts) != n or len(sched.impacts) != n:
            raise NativeError(f"native SQP: a schedule of {len(dts)} steps for a {n}-node QP")
        codes = self.runner.codes(sched, n)
        if self.solver.accept(self._pattern) != (self.n_variables, self._xy_size - self.n_variables):
            raise NativeError("native SQP: the solver's session holds another pattern")
        qp_pass.set_impact_steps(codes.impact_steps)
        rollouts = np.empty((passes + 1, lay.size))
        lay.fill(rollouts[0], q0, v0, inputs, forces, dts, bases)
        outs = np.empty((passes, self.out_offsets[-1]))
        xy = np.empty((passes, self._xy_size))
        info = np.zeros((passes, _INFO))
        self._walls.fill(0.0)
        a = self._args
        a.modes, a.impacts = codes.modes_address, codes.impacts_address
        a.session = self.solver.handle
        a.rollouts, a.outs, a.xy, a.info = rollouts.ctypes.data, outs.ctypes.data, xy.ctypes.data, info.ctypes.data
        status = self._fn(ctypes.byref(a))
        qp_pass.detach()  # nothing dangling into this call's buffers
        if status != 0:
            raise NativeError(self._error.value.decode(errors="replace"))
        good, solved, stop, detail = self._outcome.tolist()
        if stop == PASS_REFUSED:
            steps = np.asarray(dts).tolist()
            raise NativeError(f"native SQP: pass {solved} refused ({refusal(detail)}; steps {steps})")
        qp_pass.solved += solved
        self.runs += 1
        return SqpRun(
            self, codes, good, solved, stop, detail, rollouts, outs, xy, info, self._seconds.copy(), self._walls.copy()
        )
