"""The per-update preparation's cached references (service.mpc_prepare) against a fresh
preparation: a new setpoint orientation or a new horizon computes them again."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from core.params import load_robot
from service.bench import HoppingPlant
from service.config import load_mpc_config
from service.mpc import Mpc
from service.mpc_prepare import ConstantOrientation
from service.reference import HoldReference

ROBOT = load_robot("sim")
CONFIG = load_mpc_config()


def _expected_quats(reference: HoldReference, knots: int) -> np.ndarray:
    quat = np.asarray(reference.sample(np.zeros(knots))[2][0], dtype=float)
    return np.tile(quat / np.linalg.norm(quat), (knots, 1))


def test_a_new_setpoint_orientation_or_horizon_recomputes_the_cached_references() -> None:
    """Updates alternating between two headings, then a shorter horizon: every preparation's
    orientations, rates, chart bases and chart steps are those of its own reference (a cache
    that ignored the heading or N would hand back the previous one's), computed once per change."""
    m = Mpc(ROBOT, CONFIG)
    plant = HoppingPlant(m.rm)
    cache = m._constant_orientation
    references = [HoldReference((0.0, 0.0), yaw=yaw) for yaw in (0.0, 0.0, 0.7, 0.7, 0.0, -2.0)]
    for reference in references:
        state = plant.state()
        h = m.prepare(state, reference)
        want = _expected_quats(reference, m.n + 1)
        np.testing.assert_allclose(h.quat_ref, want, rtol=0.0, atol=1e-15)
        np.testing.assert_array_equal(h.bases, h.quat_ref)
        np.testing.assert_array_equal(h.omega_ref, 0.0)
        assert h.chart_steps.size == 0 and h.omega_ref.shape == (m.n + 1, 3)
        result = m.update(state, reference)
        plant.advance(result.inputs[0], 1.0 / CONFIG.rate_hz)
    assert cache.computed == 4  # 0 → 0.7 → 0 → −2: the repeated headings reuse the arrays
    m.config = msgspec.structs.replace(CONFIG, horizon=10)
    h = m.prepare(plant.state(), references[-1])
    assert h.quat_ref.shape == (11, 4) and h.omega_ref.shape == (11, 3)
    np.testing.assert_allclose(h.quat_ref, _expected_quats(references[-1], 11), rtol=0.0, atol=1e-15)
    assert m.update(plant.state(), references[-1]).status == "solved"


def test_the_cached_references_are_read_only() -> None:
    """Shared between updates, so nothing may write into them."""
    quats, rates = ConstantOrientation().arrays(np.array([2.0, 0.0, 0.0, 0.0]), 5)
    np.testing.assert_array_equal(quats, np.tile([1.0, 0.0, 0.0, 0.0], (5, 1)))
    with pytest.raises(ValueError, match="read-only"):
        quats[0, 0] = 0.5
    with pytest.raises(ValueError, match="read-only"):
        rates[0] = 1.0


def test_samples_of_a_constant_orientation_are_recognized_by_value_and_by_their_bytes() -> None:
    """``of_samples``: None for varying samples (even after a hold's), the arrays of equal rows; the same
    samples again skip the row comparison but never return another orientation's arrays (another q̄
    or N computed in between drops the remembered samples)."""
    cache = ConstantOrientation()
    hold = np.tile([0.0, 0.0, 0.0, 2.0], (5, 1))
    quats, rates = cache.of_samples(hold, 5)  # type: ignore[misc]
    np.testing.assert_array_equal(quats, np.tile([0.0, 0.0, 0.0, 1.0], (5, 1)))
    np.testing.assert_array_equal(rates, np.zeros((5, 3)))
    assert cache.of_samples(hold.copy(), 5)[0] is quats  # type: ignore[index]
    varying = hold.copy()
    varying[3] = [1.0, 0.0, 0.0, 0.0]
    assert cache.of_samples(varying, 5) is None
    other, _ = cache.arrays(np.array([1.0, 0.0, 0.0, 0.0]), 5)
    again, _ = cache.of_samples(hold, 5)  # type: ignore[misc]
    np.testing.assert_array_equal(again, quats)
    assert again is not other and cache.computed == 3
    assert cache.of_samples(hold, 4) is not None and cache.of_samples(hold, 4)[0].shape == (4, 4)  # type: ignore[index]
    nan = np.full((5, 4), np.nan)
    assert cache.of_samples(nan, 5) is None  # NaN rows are not a constant orientation
