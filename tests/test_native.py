"""The compiled rollout kernel (service.native, service/native_rollout.cpp) against the Python
rollout it replaces, and its boundary: missing or foreign libraries, bad models, bad codes."""

from __future__ import annotations

import ctypes
from pathlib import Path

import msgspec
import numpy as np
import pytest

from core.errors import ConfigError
from core.params import load_robot
from service import native
from service.bench import HoppingPlant
from service.config import load_mpc_config
from service.model import GROUND, RobotModel
from service.mpc import Mpc
from service.native import NativeError, ScheduleCodes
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
    lib = native.load_library()
    placement = (ctypes.c_double * 12)(1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, -0.02)
    wheels = (ctypes.c_int32 * 3)(7, 8, 9)
    error = ctypes.create_string_buffer(512)
    handle = lib.archer_rollout_new(b"not a serialized model", 2, placement, 7, 6, wheels, 1e4, 10.0, error, 512)
    assert handle is None
    assert error.value.startswith(b"archer_rollout_new: ")
    model_text = RobotModel(ROBOT).model.saveToString().encode()
    handle = lib.archer_rollout_new(model_text, 99, placement, 7, 6, wheels, 1e4, 10.0, error, 512)
    assert handle is None
    assert b"out of the model's range" in error.value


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
    first = m._native.run(h.q0, h.v0, inputs, h.forces, h.sched.dts, codes, True)
    kept = first.qs.copy(), first.vs.copy()
    inputs[:] = -0.1
    second = m._native.run(h.q0, h.v0, inputs, h.forces, h.sched.dts, codes, False)
    np.testing.assert_array_equal(first.qs, kept[0])
    np.testing.assert_array_equal(first.vs, kept[1])
    wheels = m.rm.wheel_v
    assert not np.allclose(second.vs[1:, wheels], first.vs[1:, wheels])  # the wheels saw other torques
    assert second.acc is None and first.acc is not None and first.derivatives_s > 0.0
