"""Trajectory requests: degenerate parameters refused with a reason, a flip refused where it cannot be
flown, and the default flip request (no ``height``) filled in to one that flies (core.feasibility,
service.settings, the lowlevel controller). The closed-loop proofs are in tests/test_harness.py."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from core import feasibility
from core.messages import Setpoint, Trajectory
from core.params import Robot, load_robot
from lowlevel.config import load_lowlevel_config
from lowlevel.controller import LowlevelController
from service.reference import SetpointReference
from service.settings import SetpointSettings, load_service_settings, starting_at

SIM = load_robot("sim")
HARDWARE = load_robot("hardware")


def _refusal(traj: Trajectory, robot: Robot | None = None) -> str | None:
    settings = load_service_settings().setpoints
    return settings.refusal(Setpoint(position=(0.0, 0.0), trajectory=traj), robot=robot)


def _unchecked(traj: Trajectory, **fields: object) -> Trajectory:
    """``traj`` with ``fields`` set past the wire's own checks (as a future decoder bug would let through)."""
    for name, value in fields.items():
        msgspec.structs.force_setattr(traj, name, value)
    return traj


@pytest.mark.parametrize("kind", ["square", "lissajous"])
@pytest.mark.parametrize("period", [1e-320, 5e-324, 1e-9, 0.5, 1.6])
def test_a_period_no_hopping_robot_can_follow_is_refused_naming_the_minimum(kind: str, period: float) -> None:
    reason = _refusal(Trajectory(kind=kind, size=0.5, period=period))
    assert reason is not None and f"period = {period!r} s" in reason and ">= 1.64 s" in reason, reason
    assert _refusal(Trajectory(kind=kind, size=0.5, period=feasibility.TRAJECTORY_PERIOD_MIN_S)) is None


@pytest.mark.parametrize(
    ("field", "value"), [("period", 0.0), ("period", -1.0), ("period", math.nan), ("period", math.inf), ("size", -0.5)]
)
def test_zero_negative_and_non_finite_periods_and_sizes_are_refused(field: str, value: float) -> None:
    traj = _unchecked(Trajectory(kind="square", size=0.5), **{field: value})
    reason = _refusal(traj)
    assert reason is not None and f"{field} = {value!r}" in reason, reason


@pytest.mark.parametrize("field", ["size", "period", "at", "height", "t0"])
def test_nan_in_any_field_is_refused_naming_it(field: str) -> None:
    for kind in ("square", "flip"):
        reason = _refusal(_unchecked(Trajectory(kind=kind), **{field: math.nan}))
        assert reason is not None and f"{field} = nan" in reason, reason
    reason = _refusal(_unchecked(Trajectory(kind="hold"), center=(0.0, math.nan)))
    assert reason is not None and "center" in reason


@pytest.mark.parametrize("kind", ["square", "lissajous"])
def test_a_figure_whose_box_leaves_the_workspace_is_refused(kind: str) -> None:
    settings = SetpointSettings(workspace_x=(-5.0, 5.0), workspace_y=(-5.0, 5.0))
    big = Trajectory(kind=kind, size=6.0)
    reason = settings.refusal(Setpoint(position=(0.0, 0.0), trajectory=big))
    assert reason is not None and "trajectory x = -6.000 m outside the workspace [-5.0, 5.0] m" in reason
    assert settings.refusal(Setpoint(position=(0.0, 0.0), trajectory=Trajectory(kind=kind, size=5.0))) is None


@pytest.mark.parametrize(("at", "accepted"), [(0.0, True), (3600.0, True), (3600.5, False), (1e300, False)])
def test_a_flip_armed_absurdly_late_is_refused(at: float, accepted: bool) -> None:
    reason = _refusal(Trajectory(kind="flip", at=at), SIM)
    assert (reason is None) == accepted, reason
    if not accepted:
        assert reason is not None and f"at = {at!r} s" in reason and "[0, 3600] s" in reason


def test_the_wheel_rate_per_body_rate_is_the_decisions_log_number() -> None:
    """docs/decisions.md "Flips": 59.3 rad/s of wheel per rad/s of pitch with the foot pre-loaded 30 mm,
    64.3 at ℓ = 0, I_yy about the CoM 0.093 (0.101) kg m²."""
    for deflection, i_yy, per_rate in ((0.03, 0.093, 59.3), (0.0, 0.101, 64.3)):
        inertia = feasibility.centroidal_inertia(SIM, deflection)
        assert inertia[1, 1] == pytest.approx(i_yy, abs=5e-4)
        wheels = SIM.wheels.axes_matrix.T @ inertia @ np.array([0.0, 1.0, 0.0]) / SIM.wheels.inertia_diag[2]
        assert abs(wheels[1]) == pytest.approx(per_rate, abs=0.05) and wheels[0] == pytest.approx(0.0, abs=1e-9)
    needs = feasibility.flip_needs(SIM, "pitch")
    assert needs.wheel_rate_per_body_rate == pytest.approx(64.3, abs=0.05)
    assert 1550.0 < needs.wheel_speed_rad_s < SIM.limits.wheel_speed_max  # 1.875·2π/0.45 × 64.3
    assert needs.wheel_torque_nm < SIM.limits.wheel_torque_max


@pytest.mark.parametrize("axis", ["pitch", "roll"])
def test_a_flip_on_the_hardware_limits_is_refused_with_the_numbers(axis: str) -> None:
    needs = feasibility.flip_needs(HARDWARE, axis)
    reason = _refusal(Trajectory(kind="flip", axis=axis, height=0.3), HARDWARE)
    assert reason == (
        f"flip ({axis}) needs >= {needs.wheel_speed_rad_s:.0f} rad/s of wheel speed "
        f"({needs.wheel_rate_per_body_rate:.1f} per rad/s of body rate), the hardware limits allow 600"
    )
    assert _refusal(Trajectory(kind="flip", axis=axis, height=0.3), SIM) is None


def test_a_flip_on_wheels_fast_enough_but_too_weak_is_refused_for_its_torque() -> None:
    weak = msgspec.structs.replace(SIM, limits=msgspec.structs.replace(SIM.limits, wheel_torque_max=5.0))
    reason = feasibility.flip_refusal(Trajectory(kind="flip", axis="pitch"), weak)
    assert reason is not None and "N·m of wheel torque, the sim limits allow 5" in reason, reason


@pytest.mark.parametrize(("height", "accepted"), [(0.0, True), (0.1, False), (0.29, False), (0.3, True), (0.4, True)])
def test_a_boost_too_low_for_the_turn_is_refused_with_the_flight_it_gives(height: float, accepted: bool) -> None:
    """A flight of √(0.34² + 8h/g) s must hold the 0.45 s turn and the 0.15 s landing margin."""
    reason = _refusal(Trajectory(kind="flip", height=height), SIM)
    assert (reason is None) == accepted, reason
    if not accepted:
        flight = feasibility.flight_time_s(height, SIM.gravity)
        assert reason is not None and f"gives {flight:.2f} s of flight" in reason and ">= 0.60 s" in reason


def test_a_boost_beyond_what_the_foot_can_add_is_refused() -> None:
    top = feasibility.boost_height_max_m(SIM)
    assert 0.3 < top < 0.5  # 455 N held over 5.1 cm of travel for 5.91 kg
    reason = _refusal(Trajectory(kind="flip", height=4.0), SIM)
    assert reason is not None and f"the foot can add at most {top:.2f} m" in reason, reason


def test_the_default_flip_request_is_filled_in_to_one_that_flies() -> None:
    """One place fills in the default (``starting_at``: the service and the lowlevel node both call it)."""
    sent = Setpoint(position=(0.0, 0.0), trajectory=Trajectory(kind="flip", axis="roll", at=1.0))
    flown = starting_at(sent, 2.5).trajectory
    assert flown is not None and flown.height == feasibility.FLIP_HEIGHT_DEFAULT_M and flown.t0 == 2.5
    assert feasibility.flip_height_needed_m(SIM.gravity) <= feasibility.FLIP_HEIGHT_DEFAULT_M
    assert feasibility.FLIP_HEIGHT_DEFAULT_M - feasibility.flip_height_needed_m(SIM.gravity) < 0.01
    assert feasibility.flip_refusal(flown, SIM) is None  # what is filled in passes the check
    explicit = Setpoint(position=(0.0, 0.0), trajectory=Trajectory(kind="flip", height=0.35, t0=1.0))
    assert starting_at(explicit, 2.5) is explicit  # nothing to fill in: the very object
    square = Trajectory(kind="square", t0=0.0)
    moved = starting_at(Setpoint(position=(0.0, 0.0), trajectory=square), 2.5).trajectory
    assert moved is not None and moved.t0 == 2.5 and moved.height == 0.0


def test_a_flip_the_limits_cannot_fly_never_reaches_the_lowlevel() -> None:
    """The service, which has the robot, refuses a flip the hardware limits cannot fly, so no plan names it
    and the lowlevel (which fires only what the plans name) boosts nothing and measures the tilt from upright;
    the sim limits accept it and its plans name the flip."""
    settings = load_service_settings().setpoints
    flip = Setpoint(position=(0.0, 0.0), trajectory=Trajectory(kind="flip", height=0.3, t0=1.0))
    reason = settings.refusal(flip, robot=HARDWARE)
    assert reason is not None and "the hardware limits allow 600" in reason
    assert settings.refusal(flip, robot=SIM) is None
    controller = LowlevelController(HARDWARE, load_lowlevel_config())
    hold = SetpointReference(Setpoint(position=(0.0, 0.0)))  # what the hardware service keeps flying
    assert hold.plan_fields(5.0) == {} and controller.flip.order is None
    assert np.array_equal(controller.reference_quat_wxyz(5.0), [1.0, 0.0, 0.0, 0.0])
    fields = SetpointReference(flip).plan_fields(4.2)  # armed at t0 + at = 4 s
    assert (fields["flip_phase"], fields["flip_trigger"], fields["flip_boost_height_m"]) == (
        "waiting",
        "prepare_at_liftoff",
        0.3,
    )


@pytest.mark.parametrize("kind", feasibility.MOVING_KINDS)
def test_a_flip_may_not_replace_a_moving_trajectory(kind: str) -> None:
    """The rule the service judges a setpoint by against the one it flies: no flip during a square or
    Lissajous (it would drop the path); a flip after a hold, a hold or another path after a path, are fine."""
    settings = load_service_settings().setpoints
    moving = Setpoint(position=(0.0, 0.0), trajectory=Trajectory(kind=kind, size=0.5))  # type: ignore[arg-type]
    flip = Setpoint(position=(0.0, 0.0), trajectory=Trajectory(kind="flip"))
    reason = settings.refusal(flip, robot=SIM, active=moving)
    assert reason is not None and reason.startswith(f"a flip during a {kind} trajectory is refused: send a hold")
    assert settings.refusal(flip, robot=SIM, active=Setpoint(position=(0.0, 0.0))) is None
    assert settings.refusal(flip, robot=SIM, active=flip) is None
    assert settings.refusal(Setpoint(position=(0.2, 0.0)), active=moving) is None
    assert settings.refusal(moving, active=moving) is None
    assert feasibility.sequence_refusal(None, flip.trajectory) is None
