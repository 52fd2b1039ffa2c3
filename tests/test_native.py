"""The compiled rollout kernel (service.native, service/native_rollout.cpp) against the Python
rollout it replaces, and its boundary: missing or foreign libraries, bad models, bad codes."""

from __future__ import annotations

import ctypes
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import msgspec
import numpy as np
import pytest
import scipy.linalg

from core.errors import ConfigError
from core.params import load_robot
from service import linearize, native
from service.bench import HoppingPlant
from service.config import load_mpc_config
from service.discretize import discretize_expm
from service.layout import QP_STATE
from service.model import GROUND, RobotModel
from service.mpc import Mpc
from service.native import NativeError, NativeRollout, ScheduleCodes
from service.reference import HoldReference

ROBOT = load_robot("sim")
CONFIG = load_mpc_config()


def test_the_native_and_python_mpc_plan_the_same_hops() -> None:
    """Closed loop on the benchmark's hopping plant, both implementations fed the same states:
    every update's inputs and planned knots agree to roundoff, through flight, stance and the
    impacts inside the horizon."""
    fast = Mpc(ROBOT, CONFIG)
    slow = Mpc(ROBOT, msgspec.structs.replace(CONFIG, rollout="python"))
    assert CONFIG.rollout == "native" and fast._native is not None and slow._native is None
    plant = HoppingPlant(fast.rm)
    reference = HoldReference((0.0, 0.0))
    stance = impacts = 0
    for _ in range(150):
        state = plant.state()
        a = fast.update(state, reference)
        b = slow.update(state, reference)
        assert a.status == b.status == "solved"
        np.testing.assert_allclose(a.inputs, b.inputs, rtol=0.0, atol=1e-9)
        np.testing.assert_allclose(a.positions, b.positions, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(a.velocities, b.velocities, rtol=0.0, atol=1e-9)
        np.testing.assert_allclose(a.quats_wxyz, b.quats_wxyz, rtol=0.0, atol=1e-12)
        impacts += len(fast.last_points[0].impacts)
        stance += plant.mode == GROUND
        plant.advance(a.inputs[0], 1.0 / CONFIG.rate_hz)
    assert stance > 5 and impacts > 20  # the stream held stance and impacts
    assert plant.state().position[2] > 0.2  # still hopping


def test_the_rollout_implementation_follows_live_config_changes() -> None:
    m = Mpc(ROBOT, CONFIG)
    assert m._native is not None
    m.config = msgspec.structs.replace(CONFIG, rollout="python")
    assert m._native is None
    plant = HoppingPlant(m.rm)
    assert m.update(plant.state(), HoldReference((0.0, 0.0))).status == "solved"
    m.config = CONFIG
    assert m._native is not None
    assert m.update(plant.state(), HoldReference((0.0, 0.0))).status == "solved"


def test_config_rejects_an_unknown_rollout_implementation() -> None:
    with pytest.raises(ConfigError, match=r"\$\.rollout"):
        load_mpc_config(overrides=['rollout="fortran"'])


def test_a_missing_library_says_how_to_build_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    missing = tmp_path / "libarcher_native.so"
    with pytest.raises(NativeError, match=r"not built: run `make native`"):
        native.load_library(missing)
    monkeypatch.setenv(native.LIBRARY_ENV, str(missing))
    assert native.library_path() == missing
    with pytest.raises(NativeError, match=str(missing)):
        Mpc(ROBOT, CONFIG)
    Mpc(ROBOT, msgspec.structs.replace(CONFIG, rollout="python"))  # the Python rollout needs no library


def test_a_file_that_is_not_the_library_is_refused(tmp_path: Path) -> None:
    bogus = tmp_path / "libarcher_native.so"
    bogus.write_text("not an ELF file\n")
    with pytest.raises(NativeError, match=r"cannot load .*make native"):
        native.load_library(bogus)


def test_the_kernel_refuses_a_bad_model_and_bad_indices_with_a_message() -> None:
    rm = RobotModel(ROBOT)
    lib = native.load_library()
    placement = (ctypes.c_double * 12)(1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, -0.02)
    good = [rm.foot_q, rm.foot_v, *rm.wheel_q, *rm.wheel_v]
    indices = (ctypes.c_int32 * 8)(*good)
    error = ctypes.create_string_buffer(512)
    model_text = rm.model.saveToString().encode()
    handle = lib.archer_rollout_new(model_text, rm.foot_joint_id, placement, indices, 1e4, 10.0, error, 512)
    assert handle is not None  # the arguments NativeRollout passes
    lib.archer_rollout_free(handle)
    handle = lib.archer_rollout_new(
        b"not a serialized model", rm.foot_joint_id, placement, indices, 1e4, 10.0, error, 512
    )
    assert handle is None
    assert error.value.startswith(b"archer_rollout_new: ")
    for bad_joint, bad_index in ((99, None), (rm.foot_joint_id, (2, rm.nq - 1)), (rm.foot_joint_id, (1, rm.nv))):
        wrong = list(good)
        if bad_index is not None:
            wrong[bad_index[0]] = bad_index[1]  # a wheel's sin entry past q's end; ℓ̇ past v's end
        handle = lib.archer_rollout_new(
            model_text, bad_joint, placement, (ctypes.c_int32 * 8)(*wrong), 1e4, 10.0, error, 512
        )
        assert handle is None
        assert b"out of its range" in error.value


def test_schedule_codes_refuse_unknown_modes_and_mismatched_lengths() -> None:
    codes = ScheduleCodes(["flight", "ground"], [None, "liftoff"])
    assert codes.modes.tolist() == [0, 1] and codes.impacts.tolist() == [0, 2] and codes.impact_steps == [1]
    with pytest.raises(NativeError, match=r"unknown mode or impact 'swim'"):
        ScheduleCodes(["swim"], [None])
    with pytest.raises(NativeError, match=r"2 modes but 1 impacts"):
        ScheduleCodes(["flight", "flight"], [None])


def test_the_kernel_outputs_do_not_alias_its_arguments() -> None:
    """A rollout's arrays live in their own buffer: later rollouts and changes to the arguments
    leave them alone (the MPC keeps rollouts as linearization points)."""
    m = Mpc(ROBOT, CONFIG)
    h = m.prepare(HoppingPlant(m.rm).state(), HoldReference((0.0, 0.0)))
    assert m._native is not None
    codes = ScheduleCodes(h.sched.modes[: m.n], h.sched.impacts)
    inputs = np.full((m.n, 3), 0.1)
    first = m._native.run(h.q0, h.v0, inputs, h.forces, h.sched.dts, codes, derivatives=True)
    kept = first.qs.copy(), first.vs.copy()
    inputs[:] = -0.1
    second = m._native.run(h.q0, h.v0, inputs, h.forces, h.sched.dts, codes)
    np.testing.assert_array_equal(first.qs, kept[0])
    np.testing.assert_array_equal(first.vs, kept[1])
    wheels = m.rm.wheel_v
    assert not np.allclose(second.vs[1:, wheels], first.vs[1:, wheels])  # the wheels saw other torques
    assert second.derivatives is None and first.derivatives is not None and first.linearize_s > 0.0
    assert first.chart_model is None  # no bases given
    with pytest.raises(NativeError, match=r"needs the derivatives"):
        m._native.run(h.q0, h.v0, inputs, h.forces, h.sched.dts, codes, bases=h.bases)


def _random_bases(rng: np.random.Generator, n: int) -> np.ndarray:
    quats = rng.normal(size=(n, 4))
    return quats / np.linalg.norm(quats, axis=1, keepdims=True)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_native_chart_model_equals_the_model_layer(seed: int) -> None:
    """The chart model the kernel assembles with its derivatives (knots' z and R(q), per node
    A, B, f) equals Mpc.charts + linearize.assemble_nodes on the same rollout, with random
    chart bases (|ξ| up to π: every series switch of the chart Jacobians on both sides) through
    touchdown, stance and lift-off."""
    rng = np.random.default_rng(seed)
    m = Mpc(ROBOT, CONFIG)
    assert m._native is not None
    state = HoppingPlant(m.rm).state()
    state.position[2] = 0.40
    state.velocity[:] = (0.2, -0.1, -1.0)
    h = m.prepare(state, HoldReference((0.0, 0.0)))
    inputs = rng.normal(size=(m.n, 3)) * 0.3
    knots = m.rollout(h.q0, h.v0, inputs, h.forces, h.sched).qs[:, [6, 3, 4, 5]]  # w, x, y, z
    bases = _random_bases(rng, m.n + 1)  # |ξ| up to π
    bases[:4] = knots[:4]  # ξ ≈ 0: Jr's series
    bases[4:10] = h.bases[4:10]  # the plant's 0.05 rad tilt: Jr⁻¹'s series only
    roll = m.rollout(h.q0, h.v0, inputs, h.forces, h.sched, True, bases)
    assert roll.chart_model is not None and roll.derivatives is not None
    assert {str(h.sched.impacts[k]) for k in roll.pre} == {"touchdown", "liftoff"}
    z, rot = m.charts(roll.qs, roll.vs, bases)
    xi = z[:, 3:6]
    angles = np.linalg.norm(xi, axis=1)
    assert angles.min() < 1e-3 and ((angles > 1e-3) & (angles < 0.1)).any() and angles.max() > 2.0
    A, B, f = linearize.assemble_nodes(m.rm, roll.vs[: m.n], xi[: m.n], rot[: m.n], roll.derivatives)
    model = roll.chart_model
    np.testing.assert_allclose(model.z, z, rtol=0.0, atol=1e-13)
    np.testing.assert_allclose(model.rot, rot, rtol=0.0, atol=1e-14)
    for name, expected in (("A", A), ("B", B), ("f", f)):
        got = getattr(model, name)
        scale = np.abs(expected).max(axis=(1, 2) if expected.ndim == 3 else 1, keepdims=True)
        np.testing.assert_allclose(got / scale, expected / scale, rtol=0.0, atol=1e-12, err_msg=name)
    # the impact maps, in the chart of their step (the Python path's impact_configurations)
    steps = sorted(roll.pre)
    kinds = [str(h.sched.impacts[k]) for k in steps]
    q_pre = np.array([roll.pre[k][0] for k in steps])
    v_pre = np.array([roll.pre[k][1] for k in steps])
    z_config, rot_pre = linearize.impact_configurations(m.rm, q_pre, bases[steps])
    rows, v_plus = linearize.impact_velocity_rows(m.rm, kinds, q_pre, v_pre, z_config, rot_pre)
    assert model.impacts is not None
    np.testing.assert_allclose(model.impacts.z_config[steps], z_config, rtol=0.0, atol=1e-13)
    np.testing.assert_allclose(model.impacts.v_plus[steps], v_plus, rtol=0.0, atol=1e-11)
    for k in range(len(steps)):
        scale = np.abs(rows[k]).max()
        np.testing.assert_allclose(model.impacts.rows[steps[k]] / scale, rows[k] / scale, rtol=0.0, atol=1e-12)


def _python_discretization(model: linearize.ChartModel, inputs: np.ndarray, dts: np.ndarray) -> tuple[np.ndarray, ...]:
    keep = QP_STATE
    n = len(dts)
    return discretize_expm(
        model.A[:, keep[:, None], keep], model.B[:, keep], model.f[:, keep], model.z[:n, keep], inputs, dts
    )


def _assert_same_discretization(got: tuple[np.ndarray, ...], expected: tuple[np.ndarray, ...]) -> None:
    for name, a, b in zip(("Ad", "Bd", "cd"), got, expected, strict=True):
        scale = np.abs(b).reshape(len(b), -1).max(axis=1)
        scale = scale.reshape((-1,) + (1,) * (b.ndim - 1))
        np.testing.assert_allclose(a / scale, b / scale, rtol=0.0, atol=1e-13, err_msg=name)


def _hopping_chart_models(
    m: Mpc, updates: int, every: int = 1
) -> Iterator[tuple[linearize.ChartModel, np.ndarray, np.ndarray, tuple[str, ...]]]:
    """Along ``updates`` closed-loop hopping updates, every ``every``-th: the native chart model
    about the update's plan, its inputs (n, 3), steps (n,) s and modes."""
    plant = HoppingPlant(m.rm)
    reference = HoldReference((0.0, 0.0))
    for i in range(updates):
        state = plant.state()
        result = m.update(state, reference)
        if i % every == 0:
            h = m.prepare(state, reference)
            roll = m.rollout(h.q0, h.v0, result.inputs, h.forces, h.sched, True, h.bases)
            assert roll.chart_model is not None
            yield roll.chart_model, result.inputs, h.sched.dts[: m.n], h.sched.modes[: m.n]
        plant.advance(result.inputs[0], 1.0 / CONFIG.rate_hz)


def test_the_native_discretization_equals_the_batched_exponential() -> None:
    """On the chart models of a hopping stream (flight nodes of 10 ms, stance nodes of 5 ms and
    the steps cut at impacts) the kernel's per-node exponential equals discretize_expm's
    batched one to roundoff (the kernel picks the scaling per node, the batch the largest)."""
    m = Mpc(ROBOT, CONFIG)
    assert m._native is not None
    keep = np.ascontiguousarray(QP_STATE, dtype=np.int32)
    ground_nodes = 0
    for model, inputs, dts, modes in _hopping_chart_models(m, 120):
        got = m._native.discretize(model, inputs, dts, keep)
        _assert_same_discretization(got, _python_discretization(model, inputs, dts))
        ground_nodes += modes.count(GROUND)
    assert ground_nodes > 50


@pytest.mark.parametrize("positions_free", [True, False], ids=["position-columns-zero", "general"])
def test_the_native_discretization_of_random_models(positions_free: bool) -> None:
    """Random dense chart models (norms up to the flight nodes'): equal to discretize_expm
    whether or not the position columns are zero (the kernel skips them only when they are)."""
    rng = np.random.default_rng(3)
    n = 12
    a = rng.normal(size=(n, 20, 20)) * rng.uniform(1.0, 300.0, size=(n, 1, 1))
    if positions_free:
        a[:, :, 0:3] = 0.0
    model = linearize.ChartModel(
        A=a, B=rng.normal(size=(n, 20, 3)), f=rng.normal(size=(n, 20)), z=rng.normal(size=(n + 1, 20)), rot=np.empty(0)
    )
    inputs = rng.normal(size=(n, 3))
    dts = rng.uniform(1e-4, 0.01, size=n)
    nat = NativeRollout(RobotModel(ROBOT))
    got = nat.discretize(model, inputs, dts, np.ascontiguousarray(QP_STATE, dtype=np.int32))
    _assert_same_discretization(got, _python_discretization(model, inputs, dts))


def _scipy_discretization(model: linearize.ChartModel, inputs: np.ndarray, dts: np.ndarray) -> list[np.ndarray]:
    """Per node the top rows [Ad | Bd | cd] (17, 21) of scipy's exp(h [[A, B, c], [0, 0, 0]]) over
    the QP state, c = f - A z - B u (Padé 13 with scaling, an independent algorithm)."""
    keep = QP_STATE
    tops = []
    for k, h in enumerate(dts):
        a, b = model.A[k][np.ix_(keep, keep)], model.B[k][keep]
        aug = np.zeros((21, 21))
        aug[:17, :17], aug[:17, 17:20] = a, b
        aug[:17, 20] = model.f[k][keep] - a @ model.z[k][keep] - b @ inputs[k]
        tops.append(scipy.linalg.expm(h * aug)[:17])
    return tops


def _max_relative_error(got: tuple[np.ndarray, ...], tops: list[np.ndarray]) -> float:
    """The largest error of a node's [Ad | Bd | cd] relative to its largest entry."""
    ad, bd, cd = got
    return max(
        float(np.abs(np.hstack([ad[k], bd[k], cd[k][:, None]]) - top).max() / np.abs(top).max())
        for k, top in enumerate(tops)
    )


@pytest.mark.parametrize("positions_free", [True, False], ids=["position-columns-zero", "general"])
def test_the_native_exponential_equals_scipy_across_norms(positions_free: bool) -> None:
    """Random models with ||h A||_2 from 1e-4 to 100 (the MPC's stance nodes reach about 10):
    the kernel's [Ad | Bd | cd] equals scipy.linalg.expm of the augmented matrix to 2 ulps of its
    largest entry up to norm 0.3 (the identity is added after the small terms are summed), and
    to 4e-15 times the norm beyond (the conditioning of the stiffer exponentials)."""
    rng = np.random.default_rng(11)
    keep = np.ascontiguousarray(QP_STATE, dtype=np.int32)
    nat = NativeRollout(RobotModel(ROBOT))
    n = 16
    for norm in (1e-4, 1e-2, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0):
        a = rng.normal(size=(n, 20, 20))
        if positions_free:
            a[:, :, 0:3] = 0.0
        b, f, z = rng.normal(size=(n, 20, 3)), rng.normal(size=(n, 20)), rng.normal(size=(n + 1, 20))
        model = linearize.ChartModel(A=a, B=b, f=f, z=z, rot=np.empty(0))
        inputs = rng.normal(size=(n, 3))
        dts = np.array([norm / np.linalg.norm(a[k][np.ix_(QP_STATE, QP_STATE)], 2) for k in range(n)])
        error = _max_relative_error(nat.discretize(model, inputs, dts, keep), _scipy_discretization(model, inputs, dts))
        assert error <= (4.5e-16 if norm <= 0.3 else 4e-15 * norm), (norm, error)


def test_the_native_exponential_equals_scipy_on_the_mpc_nodes() -> None:
    """The chart models of a hopping stream (the spring's fast mode gives ||h A|| up to ~300 in
    Frobenius norm): the kernel's discretization equals scipy's to 1e-14 of each node's largest
    entry."""
    m = Mpc(ROBOT, CONFIG)
    assert m._native is not None
    keep = np.ascontiguousarray(QP_STATE, dtype=np.int32)
    worst = 0.0
    for model, inputs, dts, _ in _hopping_chart_models(m, 60, every=5):
        got = m._native.discretize(model, inputs, dts, keep)
        worst = max(worst, _max_relative_error(got, _scipy_discretization(model, inputs, dts)))
    assert worst <= 1e-14, worst


def test_the_native_discretization_refuses_bad_arguments() -> None:
    rng = np.random.default_rng(0)
    n = 4
    model = linearize.ChartModel(
        A=rng.normal(size=(n, 20, 20)),
        B=rng.normal(size=(n, 20, 3)),
        f=rng.normal(size=(n, 20)),
        z=rng.normal(size=(n + 1, 20)),
        rot=np.empty(0),
    )
    nat = NativeRollout(RobotModel(ROBOT))
    keep = np.ascontiguousarray(QP_STATE, dtype=np.int32)
    inputs = np.zeros((n, 3))
    with pytest.raises(NativeError, match=r"17 entries of z, got 16"):
        nat.discretize(model, inputs, np.full(n, 0.01), keep[:16].copy())
    with pytest.raises(NativeError, match=r"every step > 0 s"):
        nat.discretize(model, inputs, np.array([0.01, 0.0, 0.01, 0.01]), keep)
    with pytest.raises(NativeError, match=r"int32"):
        nat.discretize(model, inputs, np.full(n, 0.01), QP_STATE)
    with pytest.raises(NativeError, match=r"model.A must be C-contiguous"):
        nat.discretize(replace(model, A=model.A.transpose(0, 2, 1)), inputs, np.full(n, 0.01), keep)
    with pytest.raises(NativeError, match=r"inputs \(4, 3\)"):
        nat.discretize(model, np.zeros((n, 2)), np.full(n, 0.01), keep)


@pytest.mark.parametrize(("name", "row", "col"), [("qs", 0, 0), ("qs", 20, 13), ("vs", 0, 0), ("vs", 20, 9)])
def test_a_non_finite_knot_anywhere_makes_the_native_rollout_non_finite(name: str, row: int, col: int) -> None:
    """``Rollout.finite`` of a native rollout checks its knots in the buffer at once: a NaN in the
    first or last entry of ``qs`` or ``vs`` is seen (and a finite rollout is finite)."""
    m = Mpc(ROBOT, CONFIG)
    state = HoppingPlant(m.rm).state()
    h = m.prepare(state, HoldReference((0.0, 0.0)))
    roll = m.rollout(h.q0, h.v0, np.zeros((m.n, 3)), h.forces, h.sched, True, h.bases)
    assert roll.native is not None and roll.finite()
    getattr(roll, name)[row, col] = np.nan
    assert not roll.finite()
