"""The MPC's hybrid rollouts: one Lie–Euler step per node, the scheduled impact maps at node boundaries.

Two implementations of the same loop: :func:`python_rollout`, the reference, calls the model
layer (:func:`service.dynamics.step`, or :func:`service.dynamics.advance` with the acceleration of
Pinocchio's derivative calls), and :class:`NativeRolloutRunner`, the compiled kernel
(:mod:`service.native`, the default ``rollout = "native"``), which with the derivatives also
assembles the chart model. Both are tested equal knot by knot to :func:`service.dynamics.step`
and to each other (``tests/test_mpc.py``, ``tests/test_native.py``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from service import chart, dynamics, layout, linearize, native
from service.model import TOUCHDOWN, RobotModel
from service.native import NativeRollout
from service.schedule import Schedule


@dataclass
class Rollout:
    """A hybrid rollout: knot states (N+1) and the pre-impact states of impact steps."""

    qs: np.ndarray  # (N+1, nq)
    vs: np.ndarray  # (N+1, nv)
    taus: np.ndarray  # (N, nv) the generalized forces of the steps (wheel torques, foot spring, damper, cable)
    pre: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    derivatives: linearize.NodeDerivatives | None = None  # at knots 0..N−1, if the rollout computed them
    chart_model: linearize.ChartModel | None = None  # the linearization about it, if the rollout assembled it
    linearize_s: float = 0.0  # wall time of that work (s), a part of the linearization
    native: native.NativeRolloutArrays | None = None  # the native kernel's outputs, its buffer

    def finite(self) -> bool:
        """Every knot ``qs``, ``vs`` is finite."""
        if self.native is not None:
            return self.native.finite()
        return bool(np.isfinite(self.qs).all() and np.isfinite(self.vs).all())


def add_rollout_time(stages: dict[str, float], roll: Rollout, elapsed_s: float) -> None:
    """Book a rollout's wall time (s) in ``stages`` (ms): its derivative calls under
    "linearize" (they are the next linearization's Pinocchio pass), the rest under "rollout"."""
    stages["linearize"] += roll.linearize_s * 1e3
    stages["rollout"] += (elapsed_s - roll.linearize_s) * 1e3


def python_rollout(
    rm: RobotModel,
    q0: np.ndarray,
    v0: np.ndarray,
    inputs: np.ndarray,
    forces: np.ndarray,
    sched: Schedule,
    derivatives: bool = False,
) -> Rollout:
    """The reference rollout of N = len(inputs) nodes from ``(q0, v0)``: wheel torques ``inputs``
    (N, 3) N·m, cable forces ``forces`` (N) N, the schedule's modes, steps and impacts.

    Each node is :func:`service.dynamics.step`; with ``derivatives`` the acceleration comes from
    Pinocchio's derivative calls (:func:`service.linearize.store_node_derivatives`, kept in
    ``Rollout.derivatives`` for the next linearization) and :func:`service.dynamics.advance`
    applies it. At an impact step the foot is clamped at its hard stop (ℓ ≥ 0), the pre-impact
    state kept, and the impact map applied."""
    n = len(inputs)
    qs = np.empty((n + 1, rm.nq))
    vs = np.empty((n + 1, rm.nv))
    qs[0], vs[0] = q0, v0
    taus = np.empty((n, rm.nv))
    derivs = linearize.NodeDerivatives.empty(n, rm.nv) if derivatives else None
    out = Rollout(qs, vs, taus, derivatives=derivs)
    q, v = np.asarray(q0, dtype=float), np.asarray(v0, dtype=float)
    steps = zip(sched.modes[:n], forces.tolist(), sched.dts.tolist(), sched.impacts, strict=True)
    for k, (mode, force, dt, impact) in enumerate(steps):
        u = inputs[k]
        taus[k] = rm.generalized_force(q, v, u, force)
        if derivs is not None:
            tic = time.perf_counter()
            a = linearize.store_node_derivatives(rm, mode, q, v, taus[k], derivs, k)
            out.linearize_s += time.perf_counter() - tic
            q, v = dynamics.advance(rm, q, v, a, dt)
        else:
            q, v = dynamics.step(rm, mode, q, v, u, force, dt)
        if impact is not None:
            q[rm.foot_q] = max(q[rm.foot_q], 0.0)
            out.pre[k] = (q.copy(), v.copy())
            v = dynamics.touchdown(rm, q, v) if impact == TOUCHDOWN else dynamics.liftoff(rm, q, v)
        qs[k + 1], vs[k + 1] = q, v
    return out


class NativeRolloutRunner:
    """:func:`python_rollout` by the compiled kernel (the same steps); the schedule's codes are
    converted once per distinct pattern of modes and impacts (a hop meets a handful: the
    patterns are kept, at most :attr:`CODES_KEPT`)."""

    #: how many mode/impact patterns keep their codes (beyond it the cache starts over)
    CODES_KEPT = 256

    def __init__(self, rm: RobotModel):
        self.kernel = NativeRollout(rm)
        self._codes: tuple[Schedule, native.ScheduleCodes] | None = None
        self._patterns: dict[tuple[tuple[str, ...], tuple[str | None, ...]], native.ScheduleCodes] = {}

    def codes(self, sched: Schedule, n: int) -> native.ScheduleCodes:
        """The kernel's codes of the first ``n`` steps of ``sched`` (the same object for the same pattern)."""
        last = self._codes
        if last is not None and last[0] is sched:
            return last[1]
        key = (sched.modes[:n], sched.impacts)
        codes = self._patterns.get(key)
        if codes is None:
            if len(self._patterns) >= self.CODES_KEPT:
                self._patterns.clear()
            codes = self._patterns[key] = native.ScheduleCodes(*key)
        self._codes = (sched, codes)
        return codes

    def run(
        self,
        q0: np.ndarray,
        v0: np.ndarray,
        inputs: np.ndarray,
        forces: np.ndarray,
        sched: Schedule,
        derivatives: bool,
        bases: np.ndarray | None,
    ) -> Rollout:
        """The rollout; with ``derivatives`` and the chart ``bases`` (N+1, 4) also the chart model."""
        codes = self.codes(sched, len(inputs))
        arr = self.kernel.run(q0, v0, inputs, forces, sched.dts, codes, derivatives, bases if derivatives else None)
        out = Rollout(
            arr.qs,
            arr.vs,
            arr.taus,
            derivatives=arr.derivatives,
            chart_model=arr.chart_model,
            linearize_s=arr.linearize_s,
            native=arr,
        )
        for k in codes.impact_steps:
            out.pre[k] = (arr.pre_q[k], arr.pre_v[k])
        return out


def charts(rm: RobotModel, qs: np.ndarray, vs: np.ndarray, bases: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Chart states z (n, 20) of stacked Pinocchio states about stacked bases (n, 4), and R(q) (n, 3, 3)."""
    z = np.empty((len(qs), rm.nz))
    z[:, layout.P] = qs[:, layout.Q_POS]
    z[:, layout.XI] = chart.chart_xi_batch(qs[:, layout.Q_QUAT], bases)
    z[:, layout.THETA] = np.arctan2(qs[:, rm.wheel_q + 1], qs[:, rm.wheel_q])
    z[:, layout.ELL] = qs[:, rm.foot_q]
    z[:, layout.VEL] = vs[:, rm.perm]
    return z, chart.rotation_batch(qs[:, layout.Q_QUAT])
