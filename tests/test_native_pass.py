"""The fused native QP of an SQP pass (service.native_pass, service/native_pass.cpp) against the
Python path it replaces (Mpc.affine_model, Mpc._cost and the builder, the same discretization and
condensing kernels), on the MPC's own closed-loop passes, and its boundary."""

from __future__ import annotations

from dataclasses import replace

import msgspec
import numpy as np
import pytest
from support import assert_close_to_scale

from core.params import load_robot
from service.bench import HoppingPlant
from service.config import load_mpc_config
from service.model import GROUND
from service.mpc import STAGES, Mpc
from service.mpc_horizon import Horizon
from service.mpc_rollout import Rollout
from service.native import NativeError
from service.native_pass import PassHorizon
from service.qp_problem import QpProblem
from service.reference import FlipReference, HoldReference

ROBOT = load_robot("sim")
CONFIG = load_mpc_config()


def _assert_same_problem(got: QpProblem, want: QpProblem) -> None:
    assert got.P_csc.indices is want.P_csc.indices and got.A_csc.indptr is want.A_csc.indptr
    for name in ("P_csc", "A_csc"):
        assert_close_to_scale(getattr(got, name).data, getattr(want, name).data, name)
    for name in ("q", "l", "u"):
        assert_close_to_scale(getattr(got, name), getattr(want, name), name)


def _python_pass(m: Mpc, h: Horizon, roll: Rollout, inputs: np.ndarray) -> QpProblem:
    """The pass's QP by the Python path (the fused pass switched off)."""
    fused, m._pass = m._pass, None
    try:
        stages = dict.fromkeys(STAGES, 0.0)
        return m.pass_qp(h, roll, inputs, stages)[0]
    finally:
        m._pass = fused


def test_the_fused_pass_builds_the_python_qps_of_150_closed_loop_updates() -> None:
    """Both SQP passes of 150 closed-loop hopping updates (flight, stance, impacts in the
    horizon): the fused call's QP equals the Python path's about the same rollout (P, q, A and
    the bounds to 1e-12 relative), and the update books its time under "discretize" and
    "qp_build"."""
    m = Mpc(ROBOT, CONFIG)
    assert m._pass is not None
    plant = HoppingPlant(m.rm)
    reference = HoldReference((0.0, 0.0))
    passes = impact_passes = stance = 0
    for _ in range(150):
        state = plant.state()
        result = m.update(state, reference)
        assert result.status == "solved"
        assert result.stages_ms["discretize"] > 0.0 and result.stages_ms["qp_build"] > 0.0
        h = m.prepare(state, reference)
        inputs = result.inputs
        roll = m.rollout(h.q0, h.v0, inputs, h.forces, h.sched, True, h.bases)
        stages = dict.fromkeys(STAGES, 0.0)
        got, x0, point, _ = m.pass_qp(h, roll, inputs, stages)
        _assert_same_problem(got, _python_pass(m, h, roll, inputs))
        np.testing.assert_array_equal(x0, inputs.ravel())
        passes += 1
        impact_passes += bool(point.impacts)
        stance += plant.mode == GROUND
        plant.advance(result.inputs[0], 1.0 / CONFIG.rate_hz)
    assert impact_passes > 20 and stance > 5  # the stream held impacts and stance


def test_a_pass_with_chart_changes_takes_the_python_path() -> None:
    """A flip's reference rotates the chart from step to step: the fused call does not map
    charts, so those passes are the Python path's (the same QP exactly)."""
    m = Mpc(ROBOT, CONFIG)
    plant = HoppingPlant(m.rm)
    reference = FlipReference((0.0, 0.0), t_start=0.0, duration=0.4)
    state = plant.state()
    result = m.update(state, reference)
    h = m.prepare(state, reference)
    assert h.chart_steps.size > 0
    roll = m.rollout(h.q0, h.v0, result.inputs, h.forces, h.sched, True, h.bases)
    got = m.pass_qp(h, roll, result.inputs, dict.fromkeys(STAGES, 0.0))[0]
    want = _python_pass(m, h, roll, result.inputs)
    for name in ("q", "l", "u"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
    np.testing.assert_array_equal(got.P_csc.data, want.P_csc.data)


def test_the_fused_pass_follows_the_config() -> None:
    """Only the native rollout with "expm" and the condensed formulation has the fused pass."""
    m = Mpc(ROBOT, CONFIG)
    assert m._pass is not None
    m.config = msgspec.structs.replace(CONFIG, discretization="euler")
    assert m._pass is None
    m.config = msgspec.structs.replace(CONFIG, rollout="python")
    assert m._pass is None
    m.config = msgspec.structs.replace(CONFIG, formulation="sparse")
    assert m._pass is None
    m.config = CONFIG
    assert m._pass is not None


def test_the_fused_pass_refuses_bad_arguments() -> None:
    m = Mpc(ROBOT, CONFIG)
    fused = m._pass
    assert fused is not None
    plant = HoppingPlant(m.rm)
    state = plant.state()
    h = m.prepare(state, HoldReference((0.0, 0.0)))
    inputs = np.zeros((m.n, 3))
    roll = m.rollout(h.q0, h.v0, inputs, h.forces, h.sched, True, h.bases)
    assert roll.native is not None
    with pytest.raises(NativeError, match=r"set_horizon first"):
        fused.run(roll.native, inputs, [])
    horizon = PassHorizon(h.cost_q, h.cost_ref, h.vel_ref, m.cost.w_vel, m.u_max, -h.wheel_hi, h.wheel_hi)
    with pytest.raises(NativeError, match=r"cost_q must be C-contiguous float64 \(20, 17, 17\), got \(19, 17, 17\)"):
        fused.set_horizon(replace(horizon, cost_q=h.cost_q[1:]))
    fused.set_horizon(horizon)
    fused.run(roll.native, inputs, [])
    with pytest.raises(NativeError, match=r"inputs must be C-contiguous float64 \(20, 3\), got \(19, 3\)"):
        fused.run(roll.native, inputs[1:], [])
    with pytest.raises(NativeError, match=r"index out of range"):
        fused.run(roll.native, inputs, [m.n])
    without_model = m.rollout(h.q0, h.v0, inputs, h.forces, h.sched)
    assert without_model.native is not None
    with pytest.raises(NativeError, match=r"with its chart model"):
        fused.run(without_model.native, inputs, [])
    roll.native.layout.view(roll.native.buffer, "dts")[3] = 0.0
    with pytest.raises(NativeError, match=r"step that is not > 0 s"):
        fused.run(roll.native, inputs, [])
