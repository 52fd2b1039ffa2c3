"""Reference trajectories: corners, continuity, analytic derivatives, the flip's continuous quaternion path."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from core import trajectory as tr
from core.messages import Setpoint, Trajectory


def _sp(traj: Trajectory | None, position: tuple[float, float] = (0.3, -0.4)) -> Setpoint:
    return Setpoint(position=position, trajectory=traj)


def _finite_difference(
    f: Callable[[Setpoint, np.ndarray], np.ndarray], sp: Setpoint, times: np.ndarray, h: float = 1e-6
) -> np.ndarray:
    return (f(sp, times + h) - f(sp, times - h)) / (2.0 * h)


def test_no_trajectory_holds_the_setpoint() -> None:
    sp = _sp(None)
    times = np.linspace(-5.0, 50.0, 101)
    np.testing.assert_array_equal(tr.reference_positions(sp, times), np.tile([0.3, -0.4], (101, 1)))
    np.testing.assert_array_equal(tr.reference_velocities_xy(sp, times), np.zeros((101, 2)))
    np.testing.assert_array_equal(tr.reference_quats_wxyz(sp, times), np.tile([1.0, 0.0, 0.0, 0.0], (101, 1)))
    np.testing.assert_array_equal(tr.reference_angular_velocities_body(sp, times), np.zeros((101, 3)))


def test_a_held_setpoint_samples_as_the_hold_trajectory_about_its_position() -> None:
    """Without a trajectory the setpoint is sampled without building one: the same arrays as the
    hold trajectory about its position, and the same refusal of bad times."""
    sp = _sp(None, position=(-1.25, 0.5))
    hold = Trajectory(kind="hold", center=(-1.25, 0.5))
    for times in (np.linspace(-5.0, 50.0, 101), 3.0, np.zeros(0)):
        np.testing.assert_array_equal(tr.reference_positions(sp, times), tr.trajectory_positions(hold, times))
        np.testing.assert_array_equal(tr.reference_velocities_xy(sp, times), tr.trajectory_velocities_xy(hold, times))
        np.testing.assert_array_equal(tr.reference_quats_wxyz(sp, times, 1.0), tr.trajectory_quats_wxyz(hold, times))
        np.testing.assert_array_equal(
            tr.reference_angular_velocities_body(sp, times, 1.0), tr.trajectory_angular_velocities_body(hold, times)
        )
    for sample in (
        tr.reference_positions,
        tr.reference_velocities_xy,
        tr.reference_quats_wxyz,
        tr.reference_angular_velocities_body,
    ):
        with pytest.raises(ValueError, match="times"):
            sample(sp, [0.0, float("nan")])
        with pytest.raises(ValueError, match="times"):
            sample(sp, np.zeros((2, 2)))


def test_hold_trajectory_holds_its_center() -> None:
    sp = _sp(Trajectory(kind="hold", center=(1.0, 2.0)))
    pos = tr.reference_positions(sp, np.array([0.0, 3.0, 1e4]))
    np.testing.assert_array_equal(pos, [[1.0, 2.0]] * 3)


def test_square_hits_its_corners_at_quarter_periods() -> None:
    traj = Trajectory(kind="square", size=1.5, period=20.0, center=(0.5, -1.0), t0=7.0)
    corners = np.array([[1.5, 1.5], [-1.5, 1.5], [-1.5, -1.5], [1.5, -1.5], [1.5, 1.5]]) + np.array([0.5, -1.0])
    times = 7.0 + 5.0 * np.arange(5)
    np.testing.assert_allclose(tr.trajectory_positions(traj, times), corners, atol=1e-12)
    # Periodic, also before t0.
    np.testing.assert_allclose(tr.trajectory_positions(traj, times - 40.0), corners, atol=1e-12)
    # Halfway along the first edge.
    np.testing.assert_allclose(tr.trajectory_positions(traj, [9.5]), [[0.5, 0.5]], atol=1e-12)


def test_square_is_continuous_at_constant_speed() -> None:
    traj = Trajectory(kind="square", size=1.0, period=8.0)
    sp = _sp(traj)
    times = np.linspace(-3.0, 20.0, 23001)
    pos = tr.reference_positions(sp, times)
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    speed = 8.0 * traj.size / traj.period
    assert np.max(step) <= speed * (times[1] - times[0]) * (1 + 1e-9)
    vel = tr.reference_velocities_xy(sp, times)
    np.testing.assert_allclose(np.linalg.norm(vel, axis=1), speed)
    # Away from the corners the velocity is the derivative of the position.
    mid = np.array([1.0, 3.0, 5.0, 7.0, 9.3])
    fd = _finite_difference(tr.reference_positions, sp, mid)
    np.testing.assert_allclose(fd, tr.reference_velocities_xy(sp, mid), atol=1e-6)
    # Outgoing edge at a corner: leaving (+1, +1) towards (-1, +1).
    np.testing.assert_allclose(tr.reference_velocities_xy(sp, [0.0]), [[-speed, 0.0]])


def test_lissajous_shape_and_derivative() -> None:
    traj = Trajectory(kind="lissajous", size=0.8, period=10.0, center=(1.0, 0.0), t0=2.0)
    sp = _sp(traj)
    times = np.linspace(0.0, 25.0, 777)
    pos = tr.reference_positions(sp, times)
    tau = times - 2.0
    np.testing.assert_allclose(pos[:, 0], 1.0 + 0.8 * np.sin(2 * np.pi * tau / 10.0))
    np.testing.assert_allclose(pos[:, 1], 0.8 * np.sin(4 * np.pi * tau / 10.0))
    np.testing.assert_allclose(tr.reference_positions(sp, [2.0]), [[1.0, 0.0]], atol=1e-15)
    np.testing.assert_allclose(
        tr.reference_velocities_xy(sp, times), _finite_difference(tr.reference_positions, sp, times), atol=1e-6
    )
    assert np.all(np.abs(pos - [1.0, 0.0]) <= 0.8 + 1e-12)


def test_non_flip_trajectories_stay_upright() -> None:
    for kind in ("hold", "square", "lissajous"):
        q = tr.reference_quats_wxyz(_sp(Trajectory(kind=kind)), np.linspace(0, 10, 11))
        np.testing.assert_array_equal(q, np.tile([1.0, 0.0, 0.0, 0.0], (11, 1)))


@pytest.mark.parametrize(("axis", "index"), [("pitch", 2), ("roll", 1)])
def test_flip_quaternion_is_a_continuous_unit_path_to_minus_identity(axis: str, index: int) -> None:
    traj = Trajectory(kind="flip", axis=axis, at=3.0, t0=1.0, center=(0.2, 0.1))  # type: ignore[arg-type]
    sp = _sp(traj)
    start = 4.0
    times = np.linspace(0.0, 8.0, 8001)
    q = tr.reference_quats_wxyz(sp, times)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert np.max(np.linalg.norm(np.diff(q, axis=0), axis=1)) < 0.02
    others = [i for i in range(1, 4) if i != index]
    np.testing.assert_array_equal(q[:, others], 0.0)
    before, after = times < start, times > start + tr.FLIP_DURATION_S
    np.testing.assert_allclose(q[before], np.tile([1.0, 0.0, 0.0, 0.0], (before.sum(), 1)))
    np.testing.assert_allclose(q[after], np.tile([-1.0, 0.0, 0.0, 0.0], (after.sum(), 1)), atol=1e-12)
    # Halfway through, the torso is upside down.
    np.testing.assert_allclose(np.abs(tr.reference_quats_wxyz(sp, [start + tr.FLIP_DURATION_S / 2])[0, index]), 1.0)
    # Position held at the center.
    np.testing.assert_array_equal(tr.reference_positions(sp, times), np.tile([0.2, 0.1], (times.size, 1)))
    omega = tr.reference_angular_velocities_body(sp, times)
    assert np.all(omega[:, index - 1] >= 0.0)
    np.testing.assert_array_equal(omega[:, [i - 1 for i in others]], 0.0)


def test_flip_angle_profile_is_monotone_smooth_and_complete() -> None:
    traj = Trajectory(kind="flip", at=1.0)
    times = np.linspace(0.0, 3.0, 30001)
    theta = tr.flip_angle(traj, times)
    assert np.all(np.diff(theta) >= 0.0)
    assert theta[0] == 0.0
    assert theta[-1] == pytest.approx(2 * math.pi, abs=1e-12)
    assert tr.flip_angle(traj, [1.0 + tr.FLIP_DURATION_S])[0] == pytest.approx(2 * math.pi, abs=1e-12)
    rate = tr.flip_angle_rate(traj, times)
    h = 1e-6
    fd = (tr.flip_angle(traj, times + h) - tr.flip_angle(traj, times - h)) / (2 * h)
    np.testing.assert_allclose(rate, fd, atol=1e-4)
    # Minimum jerk: zero rate at both ends, peak rate 1.875 × the mean rate at mid-flip.
    assert tr.flip_angle_rate(traj, [1.0, 1.0 + tr.FLIP_DURATION_S]) == pytest.approx([0.0, 0.0], abs=1e-12)
    peak = tr.flip_angle_rate(traj, [1.0 + tr.FLIP_DURATION_S / 2])[0]
    assert peak == pytest.approx(1.875 * 2 * math.pi / tr.FLIP_DURATION_S)
    # The body rate is the derivative of the quaternion path: dq/dt = ½ q ⊗ (0, ω).
    sp = _sp(Trajectory(kind="flip", axis="pitch", at=1.0))
    mid = np.array([1.1, 1.2, 1.3])
    dq = _finite_difference(tr.reference_quats_wxyz, sp, mid)
    q = tr.reference_quats_wxyz(sp, mid)
    omega_y = tr.reference_angular_velocities_body(sp, mid)[:, 1]
    np.testing.assert_allclose(dq[:, 2], 0.5 * q[:, 0] * omega_y, atol=1e-6)
    np.testing.assert_allclose(dq[:, 0], -0.5 * q[:, 2] * omega_y, atol=1e-6)


def test_scalar_time_and_bad_times() -> None:
    sp = _sp(Trajectory(kind="lissajous"))
    assert tr.reference_positions(sp, 0.0).shape == (1, 2)
    with pytest.raises(ValueError, match="times"):
        tr.reference_positions(sp, np.zeros((2, 2)))
    with pytest.raises(ValueError, match="times"):
        tr.reference_quats_wxyz(sp, [0.0, float("nan")])


def test_flip_profile_takes_an_explicit_start_and_never_starts_at_infinity() -> None:
    traj = Trajectory(kind="flip", at=1.0)
    times = np.array([0.0, 5.0, 5.0 + tr.FLIP_DURATION_S / 2, 9.0])
    theta = tr.flip_angle(traj, times, flip_start=5.0)
    np.testing.assert_allclose(theta, [0.0, 0.0, math.pi, 2 * math.pi], atol=1e-12)
    angle, rate = tr.flip_profile(times, math.inf)
    np.testing.assert_array_equal(angle, 0.0)
    np.testing.assert_array_equal(rate, 0.0)
    q = tr.trajectory_quats_wxyz(traj, times, flip_start=5.0)
    np.testing.assert_allclose(q[2], [0.0, 0.0, 1.0, 0.0], atol=1e-12)
    with pytest.raises(ValueError, match="duration"):
        tr.flip_profile(times, 0.0, duration=0.0)


def _feed(timer: tr.FlipTimer, events: list[tuple[float, bool]], dt: float = 0.001) -> None:
    """Observe a contact signal that switches to each (t, contact) at t, sampled every ``dt`` s."""
    t, contact = 0.0, False
    for t_next, c_next in events:
        while t < t_next - 1e-12:
            timer.observe(t, contact)
            t += dt
        contact = c_next
    timer.observe(t, contact)


HOPS = [(0.3, True), (0.37, False), (0.7, True), (0.77, False), (1.1, True), (1.17, False), (1.5, True)]


def test_flip_timer_without_boost_turns_at_the_first_liftoff_after_at() -> None:
    timer = tr.FlipTimer(Trajectory(kind="flip", at=0.5))
    _feed(timer, HOPS)
    assert timer.t_start == pytest.approx(0.77)  # not at 0.5 s (mid-flight) nor the lift-off at 0.37 s
    assert timer.t_prepare is None and timer.t_boost is None
    assert (
        timer.phase(0.4) == "idle" and timer.phase(0.8) == "turn" and timer.phase(0.771 + tr.FLIP_DURATION_S) == "done"
    )
    # upright until the lift-off, the turn from there
    q = timer.quats_wxyz([0.76, 0.77 + tr.FLIP_DURATION_S / 2])
    np.testing.assert_allclose(q, [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]], atol=1e-12)
    assert timer.angular_velocities_body([0.9])[0, 1] > 0.0


def test_flip_timer_with_boost_prepares_boosts_then_turns() -> None:
    timer = tr.FlipTimer(Trajectory(kind="flip", at=0.5, height=0.3))
    phases = []
    t, contact = 0.0, False
    for t_next, c_next in HOPS:
        while t < t_next - 1e-12:
            timer.observe(t, contact)
            phases.append(timer.phase(t))
            t += 0.001
        contact = c_next
    assert (timer.t_prepare, timer.t_boost, timer.t_start) == pytest.approx((0.77, 1.1, 1.17))
    assert phases[400] == "idle"  # t = 0.4: before `at`
    assert phases[600] == "waiting"  # armed, in stance/flight before a lift-off
    assert phases[900] == "prepare"  # the flight after the lift-off at 0.77 s
    assert phases[1150] == "boost"  # the stance after it
    assert phases[1300] == "turn"
    assert timer.start == pytest.approx(1.17) and timer.end == pytest.approx(1.17 + tr.FLIP_DURATION_S)
    # observations out of time order are ignored; the latched start does not move
    timer.observe(0.2, True)
    timer.observe(2.0, False)
    assert timer.t_start == pytest.approx(1.17)


def test_flip_timer_ignores_a_contact_flicker_in_flight_but_not_a_persistent_edge() -> None:
    """A starved estimator's false touchdown 40 ms into the prepare flight, for 15 ms, is not
    the boost stance (the turn would start a hop early); a real (persistent) edge still counts."""
    flicker = [(0.3, True), (0.37, False), (0.41, True), (0.425, False), (0.7, True), (0.77, False), (1.1, True)]
    timer = tr.FlipTimer(Trajectory(kind="flip", at=0.2, height=0.3))
    _feed(timer, flicker)
    assert (timer.t_prepare, timer.t_boost, timer.t_start) == pytest.approx((0.37, 0.7, 0.77))
    # the same short flight with a contact that stays: a touchdown, dated at its first sample
    timer = tr.FlipTimer(Trajectory(kind="flip", at=0.2, height=0.3))
    _feed(timer, [(0.3, True), (0.37, False), (0.41, True), (0.6, False), (0.9, True)])
    assert (timer.t_prepare, timer.t_boost, timer.t_start) == pytest.approx((0.37, 0.41, 0.6))


def test_flip_timer_never_starts_without_hopping_and_rejects_other_kinds() -> None:
    timer = tr.FlipTimer(Trajectory(kind="flip", at=0.0))
    for i in range(1000):
        timer.observe(0.001 * i, True)  # standing on the ground: no lift-off
    assert timer.t_start is None and timer.start == math.inf
    np.testing.assert_array_equal(timer.quats_wxyz([0.5, 5.0]), [[1.0, 0.0, 0.0, 0.0]] * 2)
    with pytest.raises(ValueError, match="flip"):
        tr.FlipTimer(Trajectory(kind="square"))
