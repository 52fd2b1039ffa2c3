"""The mocap bridge's pure parts: frame transforms, and each check's reaction in the sample pipeline.

Inputs come from the real `motioncapture` library's `mock` system where it can produce the case
(a body at a pose, a body missing from the frame), pure observations otherwise (non-finite poses,
a stream that stops). The process over Zenoh: tests/test_mocap_process.py.
"""

from __future__ import annotations

import math
from typing import Any

import motioncapture
import numpy as np
import pytest

from core import messages
from core.params import load_robot
from core.so3 import quat_from_rpy_wxyz, quat_mul_wxyz
from lowlevel.mocap_bridge import BodyObservation, ImuReference, SamplePipeline, observe
from lowlevel.mocap_config import MocapBridgeConfig, load_mocap_config
from lowlevel.mocap_frames import (
    FrameAlignment,
    axis_angle_quat_wxyz,
    gravity_disagreement_rad,
    marker_point,
    tilt_rad,
)

MARKER = np.asarray(load_robot("hardware").sensors.mocap_marker_offset, dtype=np.float64)
UPRIGHT = np.array([1.0, 0.0, 0.0, 0.0])
PERIOD = 1.0 / 120.0


def _config(*overrides: str) -> MocapBridgeConfig:
    return load_mocap_config(overrides=("mocap.system=mock", *overrides))


def _same_rotation(q_a: np.ndarray, q_b: np.ndarray) -> bool:
    return bool(abs(abs(float(np.dot(q_a, q_b))) - 1.0) < 1e-9)


# --------------------------------------------------------------------------- frame transforms


def test_y_up_system_maps_its_y_to_archer_z() -> None:
    a = FrameAlignment.create(up_axis="y")
    p, q = a.torso_pose(np.array([1.0, 2.0, 3.0]), UPRIGHT)
    np.testing.assert_allclose(p, [1.0, -3.0, 2.0], atol=1e-12)  # (x, y, z)_M → (x, −z, y)_W
    # A body whose axes are the torso's and read identity in a Y-up world lies on its back.
    assert tilt_rad(q) == pytest.approx(math.pi / 2)


def test_yaw_offset_and_origin_offset() -> None:
    a = FrameAlignment.create(yaw_offset_deg=90.0, origin_offset_m=(0.5, 0.0, 0.0))
    np.testing.assert_allclose(a.torso_pose(np.array([1.0, 0.0, 0.0]), UPRIGHT)[0], [0.5, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(a.torso_pose(np.array([0.0, 1.0, 0.0]), UPRIGHT)[0], [-0.5, 0.0, 0.0], atol=1e-12)
    # Y-up then 90° of yaw: (1, 2, 3) → (1, −3, 2) → (3, 1, 2).
    b = FrameAlignment.create(up_axis="y", yaw_offset_deg=90.0)
    np.testing.assert_allclose(b.torso_pose(np.array([1.0, 2.0, 3.0]), UPRIGHT)[0], [3.0, 1.0, 2.0], atol=1e-12)
    # The orientation turns with the axes: a body facing the mocap +x faces archer's +y.
    _, q = a.torso_pose(np.zeros(3), UPRIGHT)
    assert _same_rotation(q, axis_angle_quat_wxyz((0.0, 0.0, 1.0), math.pi / 2))


def test_body_pivot_offset_to_torso_origin() -> None:
    a = FrameAlignment.create(pivot_offset_torso_m=(0.0, 0.0, 0.1016))
    p, _ = a.torso_pose(np.array([0.0, 0.0, 0.6016]), UPRIGHT)
    np.testing.assert_allclose(p, [0.0, 0.0, 0.5], atol=1e-12)
    # Pitched 90° about y the torso's z points along the world's +x: the pivot is 0.1016 m in +x of the origin.
    pitched = axis_angle_quat_wxyz((0.0, 1.0, 0.0), math.pi / 2)
    p, q = a.torso_pose(np.array([1.0, 0.0, 0.5]), pitched)
    np.testing.assert_allclose(p, [1.0 - 0.1016, 0.0, 0.5], atol=1e-12)
    # The wire carries the marker point of robot.toml: the pivot again when they are the same point.
    np.testing.assert_allclose(marker_point(p, q, MARKER), [1.0, 0.0, 0.5], atol=1e-12)


def test_body_axes_of_the_mocap_world() -> None:
    """Motive's default body (axes of the Y-up world, made with the robot upright facing +x)."""
    a = FrameAlignment.create(up_axis="y", body_axes="mocap_world")
    _, q = a.torso_pose(np.zeros(3), UPRIGHT)
    assert _same_rotation(q, UPRIGHT)
    # A turn about the mocap's z (archer's −y) by 0.3 rad is a pitch of −0.3 rad about archer's y.
    _, q = a.torso_pose(np.zeros(3), axis_angle_quat_wxyz((0.0, 0.0, 1.0), 0.3))
    assert _same_rotation(q, axis_angle_quat_wxyz((0.0, 1.0, 0.0), -0.3))


def test_frame_round_trips() -> None:
    rng = np.random.default_rng(7)
    for _ in range(200):
        a = FrameAlignment.create(
            up_axis=str(rng.choice(["y", "z"])),
            yaw_offset_deg=float(rng.uniform(-180, 180)),
            origin_offset_m=tuple(rng.uniform(-3, 3, 3)),
            body_axes=str(rng.choice(["torso", "mocap_world"])),
            pivot_offset_torso_m=tuple(rng.uniform(-0.2, 0.2, 3)),
        )
        p = rng.uniform(-2, 2, 3)
        q = quat_from_rpy_wxyz(*rng.uniform(-math.pi, math.pi, 3))
        p_m, q_m = a.mocap_pose(p, q)
        p_back, q_back = a.torso_pose(p_m, q_m)
        np.testing.assert_allclose(p_back, p, atol=1e-12)
        assert _same_rotation(q_back, q)


def test_gravity_disagreement_ignores_yaw() -> None:
    tilted = axis_angle_quat_wxyz((1.0, 0.0, 0.0), math.radians(30.0))
    assert math.degrees(gravity_disagreement_rad(tilted, UPRIGHT)) == pytest.approx(30.0)
    yawed = quat_mul_wxyz(axis_angle_quat_wxyz((0.0, 0.0, 1.0), 2.0), tilted)
    assert math.degrees(gravity_disagreement_rad(yawed, tilted)) == pytest.approx(0.0, abs=1e-6)


# --------------------------------------------------------------------------- checks, from the real mock


def _mock_observations(body: str, pose: str, n: int, t0: float = 0.0) -> list[BodyObservation]:
    """``n`` frames of the library's mock with ``body(x,y,z,qw,qx,qy,qz)``, read as the bridge reads
    them, dated one period apart from ``t0`` (the mock's own timing is a sleep)."""
    mc = motioncapture.connect("mock", {"rigid_bodies": f"{body}({pose})", "frequency": "1000"})
    out = []
    for i in range(n):
        mc.waitForNextFrame()
        obs = observe(mc.rigidBodies, "archer", t0 + i * PERIOD)
        out.append(obs)
    return out


def _feed(pipeline: SamplePipeline, obs: list[BodyObservation], imu_quat: np.ndarray | None = None) -> list[Any]:
    return [pipeline.process(o, None if imu_quat is None else ImuReference(imu_quat, o.t - 0.001)) for o in obs]


def test_occluded_body_is_dropped_and_counted() -> None:
    pipeline = SamplePipeline(_config(), MARKER)
    verdicts = _feed(pipeline, _mock_observations("other", "0,0,0.6016,1,0,0,0", 5))
    assert [v.reason for v in verdicts] == ["occluded"] * 5
    assert pipeline.published == 0 and pipeline.dropped["occluded"] == 5
    assert pipeline.state(4 * PERIOD) == "occluded"
    status = pipeline.status(4 * PERIOD, t=0.0, seq=1)
    assert status.state == "occluded" and status.dropped["occluded"] == 5 and status.position is None


def test_non_finite_pose_is_dropped() -> None:
    pipeline = SamplePipeline(_config(), MARKER)
    v = pipeline.process(BodyObservation(t=0.0, position_m=np.array([np.nan, 0, 0]), quat_wxyz=UPRIGHT), None)
    assert v.reason == "invalid" and pipeline.dropped["invalid"] == 1 and pipeline.published == 0


def test_stream_that_stops_is_stalled_once() -> None:
    pipeline = SamplePipeline(_config(), MARKER)
    obs = _mock_observations("archer", "0,0,0.6016,1,0,0,0", 3)
    _feed(pipeline, obs)
    t_last = obs[-1].t
    stall = pipeline.config.rate.stall_timeout_s
    assert pipeline.state(t_last + 0.5 * stall) == "streaming"
    assert pipeline.state(t_last + 2.0 * stall) == "stalled"
    assert pipeline.state(t_last + 3.0 * stall) == "stalled"
    assert pipeline.dropped["stall"] == 1  # one stop, counted once
    status = pipeline.status(t_last + 3.0 * stall, t=0.0, seq=1)
    assert status.state == "stalled" and status.rate_hz == 0.0
    pipeline.process(BodyObservation(t=t_last + 4.0 * stall, position_m=obs[0].position_m, quat_wxyz=UPRIGHT), None)
    assert pipeline.state(t_last + 4.0 * stall) == "streaming"


def test_half_metre_jump_is_dropped_then_the_glitch_ends() -> None:
    pipeline = SamplePipeline(_config(), MARKER)
    here = _mock_observations("archer", "0,0,0.6016,1,0,0,0", 10)
    there = _mock_observations("archer", "0.5,0,0.6016,1,0,0,0", 3, t0=10 * PERIOD)
    back = _mock_observations("archer", "0.01,0,0.6016,1,0,0,0", 2, t0=13 * PERIOD)
    verdicts = _feed(pipeline, here + there + back, UPRIGHT)
    assert [v.reason for v in verdicts] == [None] * 10 + ["jump"] * 3 + [None] * 2
    assert all(v.flags == 0 for v in verdicts if v.accepted)
    assert pipeline.dropped["jump"] == 3 and pipeline.published == 12


def test_jumped_track_is_accepted_after_the_reacquire_time() -> None:
    pipeline = SamplePipeline(_config(), MARKER)
    reacquire = pipeline.config.checks.jump_reacquire_s
    here = _mock_observations("archer", "0,0,0.6016,1,0,0,0", 5)
    n_there = int(reacquire / PERIOD) + 3
    there = _mock_observations("archer", "0.5,0,0.6016,1,0,0,0", n_there, t0=5 * PERIOD)
    verdicts = _feed(pipeline, here + there, UPRIGHT)
    held = verdicts[5:]
    first = next(i for i, v in enumerate(held) if v.accepted)
    assert all(v.reason == "jump" for v in held[:first])
    assert held[first].flags & messages.MOCAP_FLAG_REACQUIRED
    assert there[first].t - there[0].t == pytest.approx(reacquire, abs=1.5 * PERIOD)
    assert all(v.accepted and v.flags == 0 for v in held[first + 1 :])
    assert pipeline.flagged["reacquired"] == 1
    # While held the state said so.
    p2 = SamplePipeline(_config(), MARKER)
    _feed(p2, here + there[:2], UPRIGHT)
    assert p2.state(there[1].t) == "jump_hold"


def test_flipped_up_axis_disagrees_with_the_imu() -> None:
    # The robot stands upright in a Y-up system (body axes the torso's): the body reads R_x(−90°).
    q_mb = axis_angle_quat_wxyz((1.0, 0.0, 0.0), -math.pi / 2)
    pose = "0,0.6016,0," + ",".join(f"{v:.9g}" for v in q_mb)
    obs = _mock_observations("archer", pose, 3)
    right = SamplePipeline(_config("mocap.frame.up_axis=y"), MARKER)
    verdicts = _feed(right, obs, UPRIGHT)
    assert all(v.accepted and v.flags == 0 for v in verdicts) and right.imu_check == "agrees"
    np.testing.assert_allclose(verdicts[-1].torso_m, [0.0, 0.0, 0.5], atol=1e-6)
    wrong = SamplePipeline(_config("mocap.frame.up_axis=z"), MARKER)
    verdicts = _feed(wrong, obs, UPRIGHT)
    assert [v.reason for v in verdicts] == ["orientation"] * 3
    assert wrong.dropped["orientation"] == 3 and wrong.published == 0 and wrong.imu_check == "disagrees"
    assert verdicts[-1].tilt_error_rad == pytest.approx(math.pi / 2, abs=1e-6)
    # Without the IMU the same samples go out, flagged as unchecked.
    blind = SamplePipeline(_config("mocap.frame.up_axis=z"), MARKER)
    verdicts = _feed(blind, obs, None)
    assert all(v.accepted and v.flags == messages.MOCAP_FLAG_ORIENTATION_UNCHECKED for v in verdicts)
    assert blind.flagged["orientation_unchecked"] == 3 and blind.imu_check == "no_state"


def test_an_old_state_is_not_compared() -> None:
    pipeline = SamplePipeline(_config("mocap.frame.up_axis=z"), MARKER)
    tilted = axis_angle_quat_wxyz((1.0, 0.0, 0.0), math.pi / 2)
    stale = ImuReference(tilted, -10.0)
    v = pipeline.process(BodyObservation(t=0.0, position_m=np.array([0, 0, 0.6]), quat_wxyz=UPRIGHT), stale)
    assert v.accepted and v.flags == messages.MOCAP_FLAG_ORIENTATION_UNCHECKED


def test_old_mocap_payload_decodes_with_no_flags() -> None:
    msg = messages.decode(b'{"position": [0.0, 0.0, 0.6], "latency": 0.01}', messages.Mocap)
    assert msg.flags == 0
    with pytest.raises(messages.WireError):
        messages.decode(b'{"position": [0.0, 0.0, 0.6], "flags": 64}', messages.Mocap)


def _moving(
    n: int, speed_m_s: float, t0: float = 0.0, skip: int = 0, arrival: float | None = None
) -> list[BodyObservation]:
    """``n`` frames of a body rising at ``speed_m_s``, one period apart from ``t0``; with ``skip``, one more
    frame ``skip`` periods of motion after the last, arriving ``arrival`` s after it."""
    obs = [
        BodyObservation(
            t=t0 + i * PERIOD, position_m=np.array([0.0, 0.0, 0.6016 + speed_m_s * i * PERIOD]), quat_wxyz=UPRIGHT
        )
        for i in range(n)
    ]
    if skip:
        z = 0.6016 + speed_m_s * (n - 1 + skip) * PERIOD
        t = obs[-1].t + (PERIOD if arrival is None else arrival)
        obs.append(BodyObservation(t=t, position_m=np.array([0.0, 0.0, z]), quat_wxyz=UPRIGHT))
    return obs


def test_a_drained_backlog_is_not_a_jump_but_a_jump_still_is() -> None:
    """libmotioncapture returns the newest frame of a backlog: after a latency drop of 50 ms the bridge
    sees a frame with 6 periods of motion (1.5 m/s: 7.5 cm) 0.5 ms after the previous one. Bunched
    like that it is within ``backlog_frames`` periods and accepted; the same step at the normal
    cadence, or a 0.5 m step bunched, is a jump."""
    backlog = SamplePipeline(_config(), MARKER)
    verdicts = _feed(backlog, _moving(10, 1.5, skip=6, arrival=0.0005), UPRIGHT)
    assert [v.reason for v in verdicts] == [None] * 11 and backlog.dropped["jump"] == 0
    on_time = SamplePipeline(_config(), MARKER)
    assert _feed(on_time, _moving(10, 1.5, skip=6), UPRIGHT)[-1].reason == "jump"
    far = _moving(10, 1.5, skip=6, arrival=0.0005)
    far[-1] = BodyObservation(t=far[-1].t, position_m=far[-2].position_m + np.array([0.5, 0.0, 0.0]), quat_wxyz=UPRIGHT)
    bunched_jump = SamplePipeline(_config(), MARKER)
    assert _feed(bunched_jump, far, UPRIGHT)[-1].reason == "jump"
    tight = SamplePipeline(_config("mocap.checks.backlog_frames=1"), MARKER)
    assert _feed(tight, _moving(10, 1.5, skip=6, arrival=0.0005), UPRIGHT)[-1].reason == "jump"
