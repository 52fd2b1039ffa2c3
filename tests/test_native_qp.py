"""The compiled condensing kernel (service.native_qp, service/native_condense.cpp) against the
builder's NumPy products it replaces, on the MPC's own closed-loop QPs and on random systems,
and its boundary."""

from __future__ import annotations

from typing import Any

import msgspec
import numpy as np
import pytest
from support import assert_close_to_scale

from core.params import load_robot
from service.bench import HoppingPlant
from service.config import load_mpc_config
from service.layout import QP_THETA_DOT
from service.model import GROUND
from service.mpc import Mpc
from service.mpc_cost import Q_MASK
from service.native import NativeError
from service.native_qp import NativeCondenser
from service.qp import QpBuilder
from service.qp_problem import QpProblem
from service.reference import HoldReference

ROBOT = load_robot("sim")
CONFIG = load_mpc_config()


def _assert_same_problem(got: QpProblem, want: QpProblem) -> None:
    for name in ("indices", "indptr"):
        np.testing.assert_array_equal(getattr(got.P_csc, name), getattr(want.P_csc, name))
        np.testing.assert_array_equal(getattr(got.A_csc, name), getattr(want.A_csc, name))
    assert_close_to_scale(got.P_csc.data, want.P_csc.data, "P")
    assert_close_to_scale(got.q, want.q, "q")
    assert_close_to_scale(got.A_csc.data, want.A_csc.data, "A")
    assert_close_to_scale(got.l, want.l, "l")
    assert_close_to_scale(got.u, want.u, "u")


def test_the_native_condensing_builds_the_numpy_qps_of_150_closed_loop_updates() -> None:
    """Every QP of 150 closed-loop hopping updates (both SQP passes, flight, stance and impacts in
    the horizon), built by the native MPC's builder, equals the NumPy builder's QP of the same
    linearization: P, q, A and the bounds to 1e-12 relative."""
    mpc = Mpc(ROBOT, CONFIG)
    assert mpc.builder.condenser is not None
    mpc._pass = None  # the builder's path (the fused pass calls the same kernel: tests/test_native_pass.py)
    reference_builder = QpBuilder(
        "condensed",
        mpc.n,
        mpc.builder.nz,
        mpc.builder.nu,
        wheel_speed_constraints=CONFIG.wheel_speed_constraints,
        q_mask=Q_MASK,
        wheel_rates=QP_THETA_DOT,
    )
    assert reference_builder.condenser is None
    seen: list[tuple[QpProblem, QpProblem]] = []
    native_build = mpc.builder.build

    def build_both(*args: Any) -> QpProblem:
        got = native_build(*args)
        seen.append((got, reference_builder.build(*(np.copy(a) for a in args))))
        return got

    mpc.builder.build = build_both  # type: ignore[method-assign]
    plant = HoppingPlant(mpc.rm)
    reference = HoldReference((0.0, 0.0))
    stance = impacts = 0
    for _ in range(150):
        result = mpc.update(plant.state(), reference)
        assert result.status == "solved"
        impacts += len(mpc.last_points[0].impacts)
        stance += plant.mode == GROUND
        plant.advance(result.inputs[0], 1.0 / CONFIG.rate_hz)
    assert len(seen) == 150 * CONFIG.sqp_iterations
    for got, want in seen:
        _assert_same_problem(got, want)
    assert stance > 5 and impacts > 20  # the stream held stance and impacts


@pytest.mark.parametrize("wheel", [True, False])
def test_the_native_condensing_of_random_systems(wheel: bool) -> None:
    """Random unstable systems, a dense symmetric Q and every row weighed: the same products."""
    rng = np.random.default_rng(3)
    n, nx, nu = 7, 9, 2
    kwargs: dict[str, Any] = {"wheel_speed_constraints": wheel, "wheel_rates": slice(4, 6)}
    fast = QpBuilder("condensed", n, nx, nu, native_condensing=True, **kwargs)
    slow = QpBuilder("condensed", n, nx, nu, **kwargs)
    Ad = np.eye(nx) + 0.3 * rng.normal(size=(n, nx, nx))
    Bd = rng.normal(size=(n, nx, nu))
    cd = rng.normal(size=(n, nx))
    M = rng.normal(size=(n, nx, nx))
    Q = M @ M.transpose(0, 2, 1)
    args = (rng.normal(size=nx), Ad, Bd, cd, Q, rng.normal(size=(n, nx)), np.diag([0.5, 2.0]), np.full(nu, 1.5))
    bounds = (-np.ones((n, 2)), np.ones((n, 2))) if wheel else ()
    _assert_same_problem(fast.build(*args, *bounds), slow.build(*args, *bounds))


def test_the_python_rollout_keeps_the_numpy_builder_and_switches_live() -> None:
    mpc = Mpc(ROBOT, msgspec.structs.replace(CONFIG, rollout="python"))
    assert mpc.builder.condenser is None
    mpc.config = CONFIG
    assert mpc.builder.condenser is not None
    assert mpc.update(HoppingPlant(mpc.rm).state(), HoldReference((0.0, 0.0))).status == "solved"


def test_the_native_condenser_refuses_bad_arguments() -> None:
    with pytest.raises(NativeError, match=r"cost rows \[0, 9\] are not rows of a 9-state"):
        NativeCondenser(3, 9, 2, np.array([0, 9]), None)
    condenser = NativeCondenser(3, 9, 2, np.arange(9), slice(4, 6))
    z = np.zeros
    with pytest.raises(NativeError, match=r"Ad has shape \(3, 9, 8\), expected \(3, 9, 9\)"):
        condenser.condense(z(9), z((3, 9, 8)), z((3, 9, 2)), z((3, 9)), z((3, 9, 9)), z((3, 9)), z(2))
    bad_slice = NativeCondenser(3, 9, 2, np.arange(9), slice(8, 10))
    with pytest.raises(NativeError, match=r"refused the sizes .* wheel rows 8\.\.10"):
        bad_slice.condense(z(9), z((3, 9, 9)), z((3, 9, 2)), z((3, 9)), z((3, 9, 9)), z((3, 9)), z(2))
