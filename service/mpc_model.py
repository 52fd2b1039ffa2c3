r"""The impact maps and chart changes folded into the QP-state model of one SQP pass (the Python
reference of the native pass, :mod:`service.native_pass`, for the impacts).

At an impact step k only the velocity rows of x change: ``x⁺ = x_pre + J (x − x_pre)`` with J's
velocity rows ``jv`` (:func:`service.linearize.impact_velocity_rows` over the QP state), so
``Ad_k[vel] = jv Ad_k``, ``Bd_k[vel] = jv Bd_k``, ``cd_k[vel] = jv (cd_k − x_pre) + v⁺``. At a step
whose two charts differ, knot k+1 written in chart k is mapped into its own chart with the
linearized chart change ``ξ' ≈ ξ'₀ + Jr(ξ'₀)⁻¹ Jr(ξ₀) (ξ − ξ₀)`` (:mod:`service.mpc`).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from service import chart, layout, linearize
from service.model import RobotModel
from service.mpc_horizon import LinearizationPoint, nearest_branch
from service.mpc_rollout import Rollout

QP_STATE = layout.QP_STATE


def compose_impacts_and_charts(
    rm: RobotModel,
    chart_kind: str,
    Ad: np.ndarray,
    Bd: np.ndarray,
    cd: np.ndarray,
    roll: Rollout,
    point: LinearizationPoint,
    z0s: np.ndarray,
    rots: np.ndarray,
    bases: np.ndarray,
    sel: np.ndarray,
) -> None:
    """Fold the impact maps and the chart changes k → k+1 (at the steps ``sel`` whose two
    charts differ; none for ``chart_kind = "single"``) into the QP-state model (Ad, Bd, cd), in
    place (``z0s``, ``rots``: the knots' full chart states and rotations)."""
    if point.impacts:
        steps = list(point.impacts)
        q_pre = np.array([point.impacts[k][1] for k in steps])
        v_pre = np.array([point.impacts[k][2] for k in steps])
        done = roll.chart_model.impacts if roll.chart_model is not None else None
        if done is not None:  # the native rollout computed them
            rows, v_plus, z_config = done.rows[steps], done.v_plus[steps], done.z_config[steps]
        else:
            kinds = [point.impacts[k][0] for k in steps]
            if sel.size == 0:  # one chart: an impact at step k has knot k+1's configuration
                after = np.array(steps) + 1
                z_config, rot = z0s[after, layout.CONFIG], rots[after]
            else:
                z_config, rot = linearize.impact_configurations(rm, q_pre, bases[steps])
            rows, v_plus = linearize.impact_velocity_rows(rm, kinds, q_pre, v_pre, z_config, rot)
        # x⁺ = x_pre + J (x − x_pre) with J = [I; rows]: only the velocity rows QP_VEL change
        jv = rows[:, :, QP_STATE]
        vel = layout.QP_VEL
        x_pre = np.empty((len(steps), layout.NX))
        x_pre[:, layout.QP_CONFIG] = z_config[:, QP_STATE[layout.QP_CONFIG]]
        x_pre[:, vel] = v_pre[:, rm.perm]
        Ad[steps, vel] = jv @ Ad[steps]
        Bd[steps, vel] = jv @ Bd[steps]
        cd[steps, vel] = np.matvec(jv, cd[steps] - x_pre) + v_plus
    if chart_kind == "single" or sel.size == 0:
        return
    # knot k+1 in chart k, on the branch continuous with knot k's coordinate z0s[k] (the
    # linear model's prediction is continuous; log alone wraps at |ξ| = π)
    xi, qxi = layout.XI, layout.QP_XI
    xi_a = nearest_branch(chart.chart_xi_batch(roll.qs[sel + 1, layout.Q_QUAT], bases[sel]), z0s[sel, xi])
    xi_b = z0s[sel + 1, xi]  # knot k+1 in its own chart
    jinv_b, _ = chart.dexp_inv_and_derivative(xi_b, np.zeros_like(xi_b))
    T = jinv_b @ np.array([pin.Jexp3(x) for x in xi_a])
    Ad[sel, qxi] = T @ Ad[sel, qxi]
    Bd[sel, qxi] = T @ Bd[sel, qxi]
    cd[sel, qxi] = np.matvec(T, cd[sel, qxi] - xi_a) + xi_b
