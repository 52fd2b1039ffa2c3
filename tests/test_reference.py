"""The MPC's references: one flip profile, and the setpoint's flip turning at the observed lift-off."""

from __future__ import annotations

import numpy as np

from core import trajectory
from core.messages import Setpoint, State, Trajectory
from service.reference import FlipReference, SetpointReference


def test_flip_reference_uses_the_one_flip_profile() -> None:
    ref = FlipReference((0.0, 0.0), t_start=1.0)
    times = np.linspace(0.5, 2.0, 151)
    np.testing.assert_allclose(ref.angle(times), trajectory.flip_profile(times, 1.0)[0])
    traj = Trajectory(kind="flip", axis="pitch", at=1.0)
    np.testing.assert_allclose(ref.sample(times)[2], trajectory.trajectory_quats_wxyz(traj, times), atol=1e-12)


def _state(t: float, contact: bool = False) -> State:
    zero = (0.0, 0.0, 0.0)
    return State(
        t=t,
        position=(0.0, 0.0, 0.5),
        quat_wxyz=(1.0, 0.0, 0.0, 0.0),
        velocity=zero,
        angular_velocity_body=zero,
        contact=contact,
        wheel_angles=zero,
        wheel_speeds=zero,
        foot_deflection=0.0,
        foot_velocity=0.0,
    )


def test_setpoint_flip_turns_at_the_liftoff_its_states_show() -> None:
    setpoint = Setpoint(position=(0.0, 0.0), trajectory=Trajectory(kind="flip", at=2.0))
    ref = SetpointReference(setpoint)
    probe = np.array([2.05, 2.3])
    for t, contact in ((1.9, True), (2.0, True), (2.1, True), (2.2, False), (2.21, False)):
        np.testing.assert_allclose(ref.sample(probe)[2][0], [1.0, 0.0, 0.0, 0.0])  # upright until then
        ref.observe(_state(t, contact))
    assert ref.flip is not None and ref.flip.t_start == 2.2
    half = 2.2 + trajectory.FLIP_DURATION_S / 2
    np.testing.assert_allclose(ref.sample(np.array([half]))[2][0], [0.0, 0.0, 1.0, 0.0], atol=1e-12)
    # other setpoints ignore the states
    hold = SetpointReference(Setpoint(position=(0.5, 0.0)))
    hold.observe(_state(3.0))
    assert hold.flip is None
    np.testing.assert_allclose(hold.sample(np.array([3.0]))[0][0], [0.5, 0.0, 0.5])
