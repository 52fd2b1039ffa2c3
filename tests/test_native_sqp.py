"""Every SQP pass of an update in one native call (service/native_sqp.py) against the pass-by-pass
loop (service/mpc_sqp.sqp_loop) it replaces: the same plans bit for bit, the same stops, the same
archive, and clear refusals."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import msgspec
import numpy as np
import pytest

from core.params import load_robot
from service.bench import HoldReference, HoppingPlant
from service.config import MpcConfig, OsqpConfig, load_mpc_config
from service.model import GROUND
from service.mpc import STAGES, Mpc
from service.mpc_sqp import sqp_loop, sqp_native
from service.native import NativeError
from service.native_sqp import ROLLOUT_NON_FINITE, NativeSqp
from service.qp_archive import QpArchive, list_saved, load_saved
from service.status import PlanStatus, QpStatus

ROBOT = load_robot("sim")
CONFIG = load_mpc_config()
_PLAN_ARRAYS = ("times", "positions", "quats_wxyz", "velocities", "angular_velocities_body", "inputs")


def _pair(config: MpcConfig = CONFIG) -> tuple[Mpc, Mpc]:
    """An MPC on the one call and the same MPC on the loop (its one-call path switched off)."""
    one, loop = Mpc(ROBOT, config), Mpc(ROBOT, config)
    assert one._sqp is not None and one._sqp.passes == config.sqp_iterations
    loop._sqp = None
    return one, loop


def test_the_one_call_plans_the_loops_plans_bit_for_bit_over_200_closed_loop_updates() -> None:
    """200 closed-loop hopping updates (flight, stance, impacts in the horizon), the same states into
    both: every plan array, status, QP status, iteration count and residual equal; what each pass
    linearized, built and solved equal; every update by one call."""
    one, loop = _pair()
    plant = HoppingPlant(one.rm)
    reference = HoldReference((0.0, 0.0))
    stance = impacts = 0
    for k in range(200):
        state = plant.state()
        got, want = one.update(state, reference), loop.update(state, reference)
        for name in _PLAN_ARRAYS:
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=f"update {k} {name}")
        assert (got.status, got.qp_status, got.iterations) == (want.status, want.qp_status, want.iterations)
        assert (got.primal_residual, got.dual_residual) == (want.primal_residual, want.dual_residual)
        assert got.status == PlanStatus.SOLVED and got.modes == want.modes
        assert len(one.last_points) == len(loop.last_points) == CONFIG.sqp_iterations
        for a, b in zip(one.last_points, loop.last_points, strict=True):
            np.testing.assert_array_equal(a.qs, b.qs)
            np.testing.assert_array_equal(a.taus, b.taus)
            assert a.impacts.keys() == b.impacts.keys()
            for step, (kind, q, v) in a.impacts.items():
                assert kind == b.impacts[step][0]
                np.testing.assert_array_equal(q, b.impacts[step][1])
                np.testing.assert_array_equal(v, b.impacts[step][2])
        for a, b in zip(one.last_qp_problems, loop.last_qp_problems, strict=True):
            for name in ("q", "l", "u"):
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
            np.testing.assert_array_equal(a.P_csc.data, b.P_csc.data)
            np.testing.assert_array_equal(a.A_csc.data, b.A_csc.data)
        for a, b in zip(one.last_qp_solutions, loop.last_qp_solutions, strict=True):
            np.testing.assert_array_equal(a.x, b.x)
            assert (a.status, a.iterations, a.screened) == (b.status, b.iterations, b.screened)
        assert set(got.stages_ms) == set(STAGES) and min(got.stages_ms.values()) >= 0.0
        assert sum(got.stages_ms.values()) <= got.solve_ms
        stance += plant.mode == GROUND
        impacts += bool(one.last_points[0].impacts)
        plant.advance(got.inputs[0], 1.0 / CONFIG.rate_hz)
    assert stance > 5 and impacts > 20
    assert one._sqp is not None and one._sqp.runs == 200


def test_a_qp_that_fails_stops_both_on_the_same_fallback_and_archives_the_same_qp(tmp_path: Path) -> None:
    """OSQP may run one iteration: the first QP fails, both fall back the same way and save that QP
    with the same warm start."""
    config = msgspec.structs.replace(CONFIG, osqp=OsqpConfig(max_iter=1))
    one, loop = _pair(config)
    one.qp_archive, loop.qp_archive = QpArchive(tmp_path / "one"), QpArchive(tmp_path / "loop")
    state = HoppingPlant(one.rm).state()
    got, want = one.update(state, HoldReference((0.0, 0.0))), loop.update(state, HoldReference((0.0, 0.0)))
    assert got.status == want.status == PlanStatus.FALLBACK and got.flagged
    assert got.qp_status == want.qp_status == QpStatus.MAX_ITER_REACHED and got.iterations == want.iterations
    for name in _PLAN_ARRAYS:
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
    assert one._sqp is not None and one._sqp.runs == 1 and len(one.last_qp_solutions) == 1
    saved = [load_saved(f) for f in (*list_saved(tmp_path / "one"), *list_saved(tmp_path / "loop"))]
    assert len(saved) == 2 and got.qp_file and want.qp_file
    a, b = saved
    assert a.x0 is not None and b.x0 is not None
    np.testing.assert_array_equal(a.x0, b.x0)
    np.testing.assert_array_equal(a.problem.q, b.problem.q)
    np.testing.assert_array_equal(a.problem.P_csc.data, b.problem.P_csc.data)


def test_a_non_finite_first_rollout_stops_both_before_any_qp() -> None:
    """A NaN cable force makes the first rollout non-finite: neither path builds a QP, both report
    ROLLOUT_NON_FINITE with no good pass."""
    one, loop = _pair()
    state = HoppingPlant(one.rm).state()
    reference = HoldReference((0.0, 0.0))
    h = one.prepare(state, reference)
    h = dataclasses.replace(h, forces=np.full_like(h.forces, np.nan))
    inputs = one.guess_inputs(h.sched)
    assert one._sqp is not None

    def archive(*_: object) -> str:
        raise AssertionError("nothing to archive")

    got = sqp_native(one._sqp, one, h, inputs, dict.fromkeys(STAGES, 0.0), archive)
    want = sqp_loop(loop, loop.prepare(state, reference), inputs, dict.fromkeys(STAGES, 0.0), archive)
    assert want.qp_status == QpStatus.SOLVED and want.good_passes == 2  # its own horizon solves ...
    want = sqp_loop(loop, h, inputs, dict.fromkeys(STAGES, 0.0), archive)  # ... the doctored one is not
    assert got.qp_status == want.qp_status == QpStatus.ROLLOUT_NON_FINITE
    assert got.good_passes == want.good_passes == 0 and got.iterations == want.iterations == 0
    assert got.run is not None and got.run.stop == ROLLOUT_NON_FINITE and got.run.detail == 0
    assert got.points() == [] and got.solutions() == [] and got.problems() == []


def test_refusals_name_what_is_wrong() -> None:
    """No pass, a horizon never set, a schedule of another length, a step the pass refuses: each a
    NativeError that says so (the loop refuses the same step)."""
    m = Mpc(ROBOT, CONFIG)
    assert m._sqp is not None and m._runner is not None and m._pass is not None
    with pytest.raises(NativeError, match="0 passes"):
        NativeSqp(m._runner, m._pass, m._sqp.solver, 0, m.u_max)
    with pytest.raises(NativeError, match="u_max"):
        NativeSqp(m._runner, m._pass, m._sqp.solver, 2, np.ones(4))
    fresh = Mpc(ROBOT, CONFIG)
    assert fresh._sqp is not None
    h = fresh.prepare(HoppingPlant(fresh.rm).state(), HoldReference((0.0, 0.0)))
    inputs = fresh.guess_inputs(h.sched)
    with pytest.raises(NativeError, match="horizon first"):
        fresh._sqp.run(h.q0, h.v0, inputs, h.forces, h.sched.dts, h.bases, h.sched)
    fresh.set_pass_horizon(h)
    with pytest.raises(NativeError, match="a schedule of 19 steps"):
        fresh._sqp.run(h.q0, h.v0, inputs, h.forces, h.sched.dts[:-1], h.bases, h.sched)
    dts = h.sched.dts.copy()
    dts[3] = 0.0
    bad = dataclasses.replace(h, sched=dataclasses.replace(h.sched, dts=dts))

    def archive(*_: object) -> str:
        return ""

    with pytest.raises(NativeError, match="refused"):
        sqp_native(fresh._sqp, fresh, bad, inputs, dict.fromkeys(STAGES, 0.0), archive)
    loop = Mpc(ROBOT, CONFIG)
    loop._sqp = None
    with pytest.raises(NativeError, match="refused"):
        sqp_loop(loop, bad, inputs, dict.fromkeys(STAGES, 0.0), archive)


def test_the_schedule_codes_are_kept_per_pattern_and_read_only() -> None:
    """The rollout runner converts a pattern of modes and impacts once: the same pattern in a new
    schedule gets the same codes, another pattern its own, and the shared codes cannot be written."""
    m = Mpc(ROBOT, CONFIG)
    assert m._runner is not None
    h = m.prepare(HoppingPlant(m.rm).state(), HoldReference((0.0, 0.0)))
    codes = m._runner.codes(h.sched, m.n)
    again = dataclasses.replace(h.sched, times=h.sched.times + 1.0)  # a new schedule, the same pattern
    assert m._runner.codes(again, m.n) is codes
    impacts = list(h.sched.impacts)
    impacts[5] = "touchdown" if impacts[5] is None else None
    other = dataclasses.replace(h.sched, impacts=tuple(impacts))
    other_codes = m._runner.codes(other, m.n)
    assert other_codes is not codes and other_codes.impacts[5] != codes.impacts[5]
    with pytest.raises(ValueError, match="read-only"):
        codes.modes[0] = 0


def test_after_a_call_the_fused_pass_runs_on_its_own_again() -> None:
    """The one call points the pass's arguments at its buffers and times; after it the pass is
    detached: run on its own (as the loop does) it books its own model and QP times."""
    m = Mpc(ROBOT, CONFIG)
    state = HoppingPlant(m.rm).state()
    reference = HoldReference((0.0, 0.0))
    m.update(state, reference)
    assert m._sqp is not None and m._sqp.runs == 1 and m._pass is not None
    h = m.prepare(state, reference)
    inputs = np.ascontiguousarray(m.guess_inputs(h.sched))
    roll = m.rollout(h.q0, h.v0, inputs, h.forces, h.sched, True, h.bases)
    assert roll.native is not None
    m.set_pass_horizon(h)
    res = m._pass.run(roll.native, inputs, list(roll.pre))
    assert res.model_ms > 0.0 and res.qp_ms > 0.0
    assert m._pass._args.inputs is None and m._pass._args.a_mat is None  # nothing left pointing into a call
