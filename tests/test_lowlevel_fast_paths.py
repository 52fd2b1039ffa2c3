"""The lowlevel's per-cycle shortcuts (the harness runs them 1000 times per simulated second) keep
their answers: the estimate built once per update is rebuilt after every update and reset and
cannot be changed by one of the callers that share it; the scalar cross product and quantizer give
NumPy's bits; the reading check names the same faults."""

from __future__ import annotations

import numpy as np
import pytest
from support import reading_at

from core.params import Robot
from lowlevel.backends.base import MocapFix
from lowlevel.config import EstimatorConfig
from lowlevel.controller import reading_fault
from lowlevel.estimator import Estimator, _cross
from sim.sensors import quantize
from sim.twin import ModelError, Twin


def test_the_shared_estimate_is_rebuilt_after_every_update_and_reset(robot: Robot) -> None:
    estimator = Estimator(robot, EstimatorConfig(), dt=0.001)
    marker = np.array([0.1, -0.2, 0.5]) + np.asarray(robot.sensors.mocap_marker_offset)
    first = estimator.update(reading_at(0.0, mocap=MocapFix(marker, 0.0, 0.0)), 0.0, 0.0)
    assert estimator.estimate is first  # asked again before the next update: the same estimate
    assert first.position_valid and first.position == pytest.approx([0.1, -0.2, 0.5])

    spin = np.array([0.3, -0.1, 0.2])
    second = estimator.update(reading_at(0.001, angular_velocity_body=spin, wheel_speeds_rad_s=spin), 0.001, 0.0)
    assert second is not first and estimator.estimate is second
    assert second.t == 0.001 and second.angular_velocity_body == pytest.approx(spin - estimator.gyro_bias_body)
    assert second.wheel_speeds == pytest.approx(spin)
    assert first.t == 0.0 and first.wheel_speeds == pytest.approx(np.zeros(3))  # the older one is kept as it was

    estimator.reset()
    after_reset = estimator.estimate
    assert after_reset is not second
    assert after_reset.t == 0.0 and not after_reset.position_valid
    assert after_reset.position == pytest.approx(np.zeros(3)) and after_reset.wheel_speeds == pytest.approx(np.zeros(3))


def test_the_shared_estimate_cannot_be_changed_by_one_of_its_readers(robot: Robot) -> None:
    estimator = Estimator(robot, EstimatorConfig(), dt=0.001)
    estimate = estimator.update(reading_at(0.0), 0.0, 0.0)
    for name in ("position", "quat_wxyz", "velocity", "angular_velocity_body", "wheel_angles", "wheel_speeds"):
        with pytest.raises(ValueError, match="read-only"):
            getattr(estimate, name)[0] = 7.0
    assert estimator.estimate.quat_wxyz == pytest.approx([1.0, 0.0, 0.0, 0.0])


def test_the_scalar_cross_product_has_the_bits_of_numpys() -> None:
    rng = np.random.default_rng(3)
    specials = [np.array([0.0, -0.0, 1.0]), np.array([np.inf, 0.0, -1e300]), np.array([np.nan, 2.0, -0.0])]
    vectors = [rng.normal(0.0, 10.0, 3) for _ in range(200)] + specials
    for a, b in zip(vectors, vectors[1:] + vectors[:1], strict=True):
        with np.errstate(invalid="ignore", over="ignore"):
            expected = np.cross(a, b)
        got = np.array(_cross(a.tolist(), b.tolist()))
        assert got.tobytes() == expected.tobytes(), (a, b)


def test_quantize_rounds_half_to_even_with_numpys_signed_zeros() -> None:
    step = 0.25
    values = step * np.array([0.5, 1.5, 2.5, -0.5, -1.5, 0.49, -0.2])
    assert quantize(values, step).tobytes() == (step * np.round(values / step)).tobytes()
    assert np.signbit(quantize(-0.2 * step, step))  # −0.0, as NumPy rounds it


@pytest.mark.parametrize(
    ("fields", "t", "fault"),
    [
        ({}, 0.0, None),
        ({}, float("nan"), "non-finite loop time nan"),
        ({"quat_wxyz": np.array([1.0, 0.0, 0.0])}, 0.0, "quat_wxyz has shape (3,), expected (4,)"),
        ({"wheel_speeds_rad_s": np.array([0.0, np.inf, 0.0])}, 0.0, "non-finite wheel_speeds_rad_s: [0.0, inf, 0.0]"),
        ({"foot_deflection_m": float("nan")}, 0.0, "non-finite foot_deflection_m: [nan]"),
        ({"quat_wxyz": np.array([0.1, 0.0, 0.0, 0.0])}, 0.0, "quat_wxyz is not a rotation (|q| = 0.1)"),
        ({"quat_wxyz": np.array([2.0, 0.0, 0.0, 0.0])}, 0.0, "quat_wxyz is not a rotation (|q| = 2)"),
        ({"angular_velocity_body": "fast"}, 0.0, "unreadable sensor reading"),
    ],
)
def test_the_reading_check_names_each_fault(fields: dict[str, object], t: float, fault: str | None) -> None:
    got = reading_fault(reading_at(0.0, **fields), t)
    if fault is None:
        assert got is None
    else:
        assert got is not None and got.startswith(fault), got


def test_the_twins_motor_limits_per_wheel_give_the_array_formulas_bits(robot: Robot) -> None:
    """``Twin.limit_wheel_torques`` (floats per wheel) against the array form it replaced:
    clip to ±τ_max, the torque-constant scale, no torque speeding up a wheel at or past ω_max."""
    twin = Twin(robot, model_error=ModelError(wheel_torque_scale=0.9))
    rng = np.random.default_rng(5)
    lim, speed_max = twin.wheel_torque_max, twin.wheel_speed_max
    for _ in range(300):
        speeds = rng.choice([-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5], 3) * speed_max
        twin.data.qvel[twin._vadr_wheels] = speeds
        tau = rng.normal(0.0, lim, 3)
        expected = 0.9 * np.clip(tau, -lim, lim)
        expected = np.where((np.abs(speeds) >= speed_max) & (expected * speeds > 0.0), 0.0, expected)
        assert twin.limit_wheel_torques(tau).tobytes() == expected.tobytes()
