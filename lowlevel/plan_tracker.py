r"""The latest MPC plan and what it asks for at robot time τ.

A plan (the wire ``Plan`` message, or anything with these attributes —
:class:`PlanLike`) holds N+1 knots at absolute robot times ``t_0 < … < t_N`` (s)
with orientations ``q_k`` (wxyz) and body rates ``ω_k`` (rad/s), and N wheel
torque inputs ``u_k`` (N·m) over the intervals. At τ in ``[t_k, t_{k+1})``,
``s = (τ − t_k)/(t_{k+1} − t_k)``:

    q_d(τ) = slerp(q_k, q_{k+1}, s),   ω_d(τ) = (1 − s) ω_k + s ω_{k+1},   u_ff(τ) = u_k

(zero-order hold of the inputs, as the MPC's discretization assumes). Before
``t_0`` the first knot is held. The plan is **not used** (``sample`` returns
``None``, the caller falls back to attitude hold) when it is stale — ``τ`` past
its ``deadline``, past its last knot, or held longer than ``max_age`` s since it was taken
— or when the MPC ``flagged`` it (a shifted plan after a failed solve).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from core.so3 import quat_slerp_arc_wxyz, quat_slerp_at_wxyz
from lowlevel.errors import PlanError

FloatArray = npt.NDArray[np.float64]


class PlanLike(Protocol):
    """The fields of a plan the tracker reads (``core.messages.Plan`` has them)."""

    @property
    def t(self) -> float: ...
    @property
    def times(self) -> Sequence[float]: ...
    @property
    def modes(self) -> Sequence[str]: ...
    @property
    def quats_wxyz(self) -> Sequence[Sequence[float]]: ...
    @property
    def angular_velocities_body(self) -> Sequence[Sequence[float]]: ...
    @property
    def inputs(self) -> Sequence[Sequence[float]]: ...
    @property
    def deadline(self) -> float: ...
    @property
    def flagged(self) -> bool: ...


@dataclass(frozen=True, slots=True)
class PlanSample:
    """What the plan asks for at robot time ``t`` (s): ``quat_wxyz``, ``angular_velocity_body``
    (rad/s), ``wheel_torques_nm`` feed-forward (N·m), the interval ``index``, the ``mode``
    of its knot, and the plan's ``age`` (s, τ − plan.t)."""

    t: float
    quat_wxyz: FloatArray
    angular_velocity_body: FloatArray
    wheel_torques_nm: FloatArray
    index: int
    mode: str
    age: float


@dataclass(frozen=True, slots=True)
class _Arrays:
    t: float
    times: FloatArray
    modes: tuple[str, ...]
    quats_wxyz: FloatArray
    angular_velocities_body: FloatArray
    inputs: FloatArray
    deadline: float
    flagged: bool
    received: float
    #: ``times`` and ``angular_velocities_body`` as Python floats (the per-sample arithmetic is on floats).
    times_list: list[float]
    rates_list: list[list[float]]
    #: The slerp arc of each interval sampled so far (:func:`core.so3.quat_slerp_arc_wxyz`), by index:
    #: a 1 kHz loop samples each interval of a plan ~10 times, the arc depends on its two knots only.
    arcs: dict[int, tuple[FloatArray, FloatArray]] = field(default_factory=dict)


def _arrays(plan: PlanLike, received: float | None) -> _Arrays:
    """The plan as checked numpy arrays; :class:`PlanError` on shapes, order or non-finite values."""
    times = np.asarray(plan.times, dtype=np.float64)
    n = times.shape[0] - 1 if times.ndim == 1 else -1
    if n < 1:
        raise PlanError(f"plan.times must be a 1-D sequence of at least 2 knots, got shape {times.shape}")
    quats = np.asarray(plan.quats_wxyz, dtype=np.float64)
    rates = np.asarray(plan.angular_velocities_body, dtype=np.float64)
    inputs = np.asarray(plan.inputs, dtype=np.float64)
    for name, arr, shape in (
        ("quats_wxyz", quats, (n + 1, 4)),
        ("angular_velocities_body", rates, (n + 1, 3)),
        ("inputs", inputs, (n, 3)),
    ):
        if arr.shape != shape:
            raise PlanError(f"plan.{name} must have shape {shape}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise PlanError(f"plan.{name} has non-finite values")
    if not np.all(np.isfinite(times)) or not np.all(np.diff(times) > 0.0):
        raise PlanError("plan.times must be finite and strictly increasing")
    norms = np.linalg.norm(quats, axis=1)
    if np.any(norms < 0.5):
        raise PlanError(f"plan.quats_wxyz has (near-)zero quaternions (norms {norms.min():.3g})")
    modes = tuple(str(m) for m in plan.modes)
    if len(modes) != n + 1:
        raise PlanError(f"plan.modes must have {n + 1} entries, got {len(modes)}")
    t, deadline = float(plan.t), float(plan.deadline)
    if not (math.isfinite(t) and math.isfinite(deadline)):
        raise PlanError(f"plan.t ({plan.t!r}) and plan.deadline ({plan.deadline!r}) must be finite")
    arrived = t if received is None else float(received)
    unit_quats = quats / norms[:, None]
    flagged = bool(plan.flagged)
    return _Arrays(
        t, times, modes, unit_quats, rates, inputs, deadline, flagged, arrived, times.tolist(), rates.tolist()
    )


def _locate(times: Sequence[float], tau: float) -> tuple[int, float]:
    """The interval ``k`` holding τ and the fraction ``s`` ∈ [0, 1] into it (clamped at both ends);
    ``times`` increasing (``bisect_right`` is ``np.searchsorted(side="right")`` on them)."""
    if tau <= times[0]:
        return 0, 0.0
    k = min(bisect.bisect_right(times, tau) - 1, len(times) - 2)
    return k, min(1.0, max(0.0, (tau - times[k]) / (times[k + 1] - times[k])))


class PlanTracker:
    """Holds the latest plan; :meth:`sample` interpolates it at robot time τ (s).

    ``max_age`` s: the longest a plan is tracked after it was taken (τ − received,
    received defaulting to plan.t), on top of the plan's own deadline.
    """

    def __init__(self, max_age: float) -> None:
        self.max_age = float(max_age)
        self._plan: _Arrays | None = None
        self.plans_received = 0
        self.plans_rejected = 0

    @property
    def has_plan(self) -> bool:
        """True once a plan was accepted (it may be stale)."""
        return self._plan is not None

    @property
    def plan_t(self) -> float | None:
        """Robot time (s) of the state the held plan was computed from."""
        return None if self._plan is None else self._plan.t

    def clear(self) -> None:
        """Drop the held plan."""
        self._plan = None

    def set_plan(self, plan: PlanLike, received_t: float | None = None) -> None:
        """Replace the held plan, taken at robot time ``received_t`` (default: ``plan.t``).

        Raises :class:`PlanError` (and keeps the old one) when malformed.
        """
        self.plans_received += 1
        try:
            self._plan = _arrays(plan, received_t)
        except PlanError:
            self.plans_rejected += 1
            raise

    def age(self, tau: float) -> float | None:
        """τ − plan.t (s), or ``None`` without a plan."""
        return None if self._plan is None else tau - self._plan.t

    def is_stale(self, tau: float) -> bool:
        """True without a usable plan at τ: none, flagged, past its deadline, its end or ``max_age``."""
        p = self._plan
        return p is None or p.flagged or tau > p.deadline or tau > p.times_list[-1] or tau - p.received > self.max_age

    def sample(self, tau: float) -> PlanSample | None:
        """``(q_d, ω_d, u_ff)`` at τ (s), or ``None`` when the plan is stale (see module doc)."""
        p = self._plan
        if p is None or self.is_stale(tau):
            return None
        k, s = _locate(p.times_list, tau)
        arc = p.arcs.get(k)
        if arc is None:
            arc = p.arcs[k] = quat_slerp_arc_wxyz(p.quats_wxyz[k], p.quats_wxyz[k + 1])
        quat = quat_slerp_at_wxyz(arc, s)  # quat_slerp_wxyz(q_k, q_k+1, s), s in [0, 1] by _locate
        rates = zip(p.rates_list[k], p.rates_list[k + 1], strict=True)
        rate = np.array([(1.0 - s) * a + s * b for a, b in rates])  # (1 − s) ω_k + s ω_k+1 per component
        return PlanSample(
            t=tau,
            quat_wxyz=quat,
            angular_velocity_body=rate,
            wheel_torques_nm=p.inputs[k].copy(),
            index=k,
            mode=p.modes[k],
            age=tau - p.t,
        )
