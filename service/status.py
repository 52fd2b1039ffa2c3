"""The statuses the MPC puts on the wire, as string enums (the wire carries their values).

- :class:`PlanStatus`: ``Plan.status`` and ``MpcStats.status`` of a published plan;
- :class:`UpdateStatus`: ``MpcStats.status`` of an update that raised (no plan published); the
  exception's type and message follow the value, ``"error: <Type>: <message>"``
  (:func:`update_error`), and :func:`mpc_stats_status` parses either back;
- :class:`QpStatus`: ``MpcStats.qp_status``: OSQP's status text of the last QP (osqp 1.1's
  ``info.status`` strings, keyed by ``info.status_val``), the MPC's ``"rollout non-finite"``, or
  ``""`` when no QP ran.
"""

from __future__ import annotations

import enum

import osqp


class PlanStatus(enum.StrEnum):
    """How a plan came about (:class:`service.mpc_result.MpcResult`)."""

    #: every SQP pass solved
    SOLVED = "solved"
    #: a later SQP pass failed; the last good pass's inputs kept
    PARTIAL = "partial"
    #: the previous plan shifted in time (flagged)
    SHIFTED = "shifted"
    #: a zero-input rollout: no previous plan (flagged)
    FALLBACK = "fallback"

    @property
    def flagged(self) -> bool:
        """The plan is not a fresh solve (shifted or fallback)."""
        return self in (PlanStatus.SHIFTED, PlanStatus.FALLBACK)


class UpdateStatus(enum.StrEnum):
    """``MpcStats.status`` of an update that raised instead of planning."""

    ERROR = "error"


class QpStatus(enum.StrEnum):
    """The outcome of one QP (``QpSolution.status``, ``MpcStats.qp_status``)."""

    NONE = ""
    SOLVED = "solved"
    SOLVED_INACCURATE = "solved inaccurate"
    PRIMAL_INFEASIBLE = "primal infeasible"
    PRIMAL_INFEASIBLE_INACCURATE = "primal infeasible inaccurate"
    DUAL_INFEASIBLE = "dual infeasible"
    DUAL_INFEASIBLE_INACCURATE = "dual infeasible inaccurate"
    MAX_ITER_REACHED = "maximum iterations reached"
    TIME_LIMIT_REACHED = "run time limit reached"
    NON_CONVEX = "problem non convex"
    INTERRUPTED = "interrupted"
    UNSOLVED = "unsolved"
    #: the MPC's: the rollout of the QP's inputs was not finite
    ROLLOUT_NON_FINITE = "rollout non-finite"

    @classmethod
    def of_osqp(cls, status_val: int) -> QpStatus:
        """The member of OSQP's ``info.status_val`` (ValueError naming an unknown code)."""
        try:
            return _OSQP_STATUS[int(status_val)]
        except KeyError:
            raise ValueError(f"QpStatus.of_osqp: unknown OSQP status code {status_val}") from None


_OSQP_STATUS: dict[int, QpStatus] = {
    int(osqp.SolverStatus.OSQP_SOLVED): QpStatus.SOLVED,
    int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE): QpStatus.SOLVED_INACCURATE,
    int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE): QpStatus.PRIMAL_INFEASIBLE,
    int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE): QpStatus.PRIMAL_INFEASIBLE_INACCURATE,
    int(osqp.SolverStatus.OSQP_DUAL_INFEASIBLE): QpStatus.DUAL_INFEASIBLE,
    int(osqp.SolverStatus.OSQP_DUAL_INFEASIBLE_INACCURATE): QpStatus.DUAL_INFEASIBLE_INACCURATE,
    int(osqp.SolverStatus.OSQP_MAX_ITER_REACHED): QpStatus.MAX_ITER_REACHED,
    int(osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED): QpStatus.TIME_LIMIT_REACHED,
    int(osqp.SolverStatus.OSQP_NON_CVX): QpStatus.NON_CONVEX,
    int(osqp.SolverStatus.OSQP_SIGINT): QpStatus.INTERRUPTED,
    int(osqp.SolverStatus.OSQP_UNSOLVED): QpStatus.UNSOLVED,
}


#: Characters of an update error's ``MpcStats.status`` (the message is cut there).
ERROR_TEXT_MAX = 200


def update_error(exc: BaseException) -> str:
    """``MpcStats.status`` of an update that raised ``exc``: ``"error: <Type>: <message>"``, at most
    :data:`ERROR_TEXT_MAX` characters."""
    return f"{UpdateStatus.ERROR}: {type(exc).__name__}: {exc}"[:ERROR_TEXT_MAX]


def mpc_stats_status(text: str) -> PlanStatus | UpdateStatus:
    """The enum member of an ``MpcStats.status`` (ValueError naming a text that is neither)."""
    if text == UpdateStatus.ERROR or text.startswith(f"{UpdateStatus.ERROR}: "):
        return UpdateStatus.ERROR
    try:
        return PlanStatus(text)
    except ValueError:
        raise ValueError(
            f"MpcStats.status {text!r} is neither a plan status {[s.value for s in PlanStatus]} nor 'error: ...'"
        ) from None
