r"""The mocap bridge's sample pipeline: every frame of the ``motioncapture`` library checked, then published or not.

``archer mocap`` (:mod:`lowlevel.mocap_process`) reads frames of a motion-capture system through the
maintained ``motioncapture`` package (libmotioncapture), and hands each frame's view of the rigid body
to :meth:`SamplePipeline.process`, which transforms it to archer's world and the torso origin
(:mod:`lowlevel.mocap_frames`) and runs the checks below. A sample that fails a check is **not
published** on ``mocap`` (the lowlevel reads every ``mocap`` sample as a measurement and has no
notion of a bad one); a sample that passed every check it could run but not all of them is
published with a bit in :attr:`core.messages.Mocap.flags` (information for the recorder, the
dashboard and a lowlevel that wants to refuse it; the lowlevel does not read the flags today).

======================  ==========================  ===========================  ============================
check                   bound (configs/mocap.toml)  reaction                     counter (``mocap/status``)
======================  ==========================  ===========================  ============================
body not visible [1]_   —                           drop; state "occluded"       ``dropped.occluded``
pose not finite / not   quaternion norm 1 ± 1e-3    drop                         ``dropped.invalid``
unit
stream stops            ``rate.stall_timeout_s``    state "stalled" (nothing     ``dropped.stall`` (events)
                        without any frame           to drop)
jump [2]_               ``checks.jump_max_m`` ×     drop; state "jump_hold"      ``dropped.jump``,
                        periods                                                  ``flagged.reacquired``
orientation vs IMU [3]_ ``checks.tilt_max_deg``     drop; ``imu_check``          ``dropped.orientation``
                                                    "disagrees"
no IMU to compare [4]_  ``checks.imu_max_age_s``    publish, flagged             ``flagged.orientation_``
                                                    ``ORIENTATION_UNCHECKED``;   ``unchecked``
                                                    ``imu_check`` "no_state"
======================  ==========================  ===========================  ============================

.. [1] libmotioncapture leaves a body its system did not track in this frame out of
   ``rigidBodies`` (OptiTrack's tracking-valid bit, Vicon's occluded flags, Qualisys' NaN).
.. [2] The torso origin moved more than ``jump_max_m`` × max(1, periods since the last accepted
   sample at ``rate.expected_hz``) from it — or, for a frame that arrived less than half a period
   after the previous one, × ``checks.backlog_frames``: libmotioncapture's ``waitForNextFrame``
   returns the newest frame in the socket, so frames the network held and released together
   (a latency that drops) reach the bridge as one frame that skipped the others, with the motion
   of all of them and almost no time between arrivals. The bridge then holds (drops) until a sample is back
   within :data:`JUMP_RETURN_FACTOR` × ``jump_max_m`` of the last accepted one (a glitch), or the
   jumped track has stayed self-consistent (each sample within the bound of the previous one) for
   ``checks.jump_reacquire_s``: the body really is there, the sample is accepted with
   ``MOCAP_FLAG_REACQUIRED``.
.. [3] The angle between the world's up direction seen in the body by mocap and by the IMU
   (the lowlevel's ``state.quat_wxyz``), yaw-free: a wrong ``frame.up_axis`` or ``frame.body_axes``.
.. [4] No lowlevel ``state`` newer than ``imu_max_age_s`` (no lowlevel running): the check is
   skipped and the sample published with ``MOCAP_FLAG_ORIENTATION_UNCHECKED``.

What follows on the robot: a dropped or missing sample is a missing one for the lowlevel. Its
estimator flags the position invalid after ``estimator.mocap_timeout`` (0.1 s), and its canopen
backend faults ``mocap_lost`` after ``canopen.mocap.fault_timeout`` (0.25 s) without a sample
once one was seen: a fault once armed. Before arming the bridge's trouble is a warning: the
``hardware`` profile runs ``archer mocap`` as an optional process and its status says why. A
jumped track is re-anchored only after ``jump_reacquire_s`` (0.5 s) > 0.25 s, so an armed robot
faults before it would accept a relocated body.

Latency: the ``motioncapture`` Python binding (1.1) does not expose the library's latency estimate
(its C++ ``latency()`` is not bound), so each sample's ``latency`` is ``rate.system_latency_s``
(the system's own pipeline, configured) plus the time measured from the frame's arrival
(``waitForNextFrame`` returning) to its publication.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from core import messages
from lowlevel.mocap_config import MocapBridgeConfig
from lowlevel.mocap_frames import FrameAlignment, gravity_disagreement_rad, marker_point, tilt_rad

FloatArray = npt.NDArray[np.float64]

#: Reasons a sample is dropped (keys of ``MocapStatus.dropped``; ``stall`` counts stream stops).
DROP_REASONS = ("occluded", "invalid", "jump", "orientation", "stall")
#: Reasons a published sample carries a flag (keys of ``MocapStatus.flagged``).
FLAG_REASONS = ("orientation_unchecked", "reacquired")
#: Largest accepted deviation of a mocap quaternion's norm from 1.
QUAT_NORM_TOLERANCE = 1e-3
#: Frames (s) over which the frame rate is measured.
RATE_WINDOW_S = 1.0
#: Latencies kept for the percentiles.
LATENCY_WINDOW = 1000
#: A jump hold ends when a sample is back within this many ``jump_max_m`` of the last accepted one.
JUMP_RETURN_FACTOR = 2.0


@dataclass(frozen=True)
class BodyObservation:
    """One frame's view of the rigid body: ``t`` monotonic s the frame arrived; ``position_m`` its pivot
    in the mocap world and ``quat_wxyz`` ``q_MB`` (both None when the body is not in the frame)."""

    t: float
    position_m: FloatArray | None = None
    quat_wxyz: FloatArray | None = None


@dataclass(frozen=True)
class ImuReference:
    """The lowlevel's latest orientation (``state.quat_wxyz``, IMU-based) and ``t`` monotonic s it arrived."""

    quat_wxyz: FloatArray
    t: float


@dataclass(frozen=True)
class Verdict:
    """What :meth:`SamplePipeline.process` decided: ``reason`` None (publish) or a drop reason of
    :data:`DROP_REASONS`; ``flags`` the ``MOCAP_FLAG_*`` bits of a published sample; ``marker_m`` the wire
    point (W, m), ``torso_m`` / ``quat_wxyz`` the torso pose (W) when the body was visible and valid;
    ``tilt_error_rad`` the gravity disagreement with the IMU (None when not compared)."""

    reason: str | None
    flags: int = 0
    marker_m: FloatArray | None = None
    torso_m: FloatArray | None = None
    quat_wxyz: FloatArray | None = None
    tilt_error_rad: float | None = None

    @property
    def accepted(self) -> bool:
        return self.reason is None


def observe(rigid_bodies: Mapping[str, Any], name: str, t: float) -> BodyObservation:
    """The body ``name`` in a ``motioncapture`` frame (``mc.rigidBodies``: name → RigidBody with
    ``position`` [3] and ``rotation`` w, x, y, z), arrived at ``t``."""
    body = rigid_bodies.get(name)
    if body is None:
        return BodyObservation(t=t)
    r = body.rotation
    return BodyObservation(
        t=t,
        position_m=np.asarray(body.position, dtype=np.float64).reshape(3),
        quat_wxyz=np.array([r.w, r.x, r.y, r.z], dtype=np.float64),
    )


class SamplePipeline:
    """The checks of the module docstring, with their counters; not thread-safe (the caller locks).

    ``marker_offset_torso_m`` the wire's marker point in the torso frame (``robot.toml``
    ``sensors.mocap_marker_offset``).
    """

    def __init__(self, config: MocapBridgeConfig, marker_offset_torso_m: FloatArray) -> None:
        self.config = config
        f = config.frame
        self.alignment = FrameAlignment.create(
            up_axis=f.up_axis,
            yaw_offset_deg=f.yaw_offset_deg,
            origin_offset_m=f.origin_offset_m,
            body_axes=f.body_axes,
            pivot_offset_torso_m=f.pivot_offset_torso_m,
        )
        self.marker_offset_torso_m = np.asarray(marker_offset_torso_m, dtype=np.float64)
        self.frames = 0
        self.published = 0
        self.dropped = dict.fromkeys(DROP_REASONS, 0)
        self.flagged = dict.fromkeys(FLAG_REASONS, 0)
        self.imu_check: messages.MocapImuCheck = "no_state"
        self.last: Verdict | None = None
        self._frame_times: deque[float] = deque()
        self._latencies_s: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._t_last_frame: float | None = None
        self._bunched = False  # this frame came less than half a period after the previous one
        self._visible = False
        self._stalled = False
        self._accepted_p: FloatArray | None = None
        self._accepted_t = 0.0
        self._hold = False
        self._reacquired = False
        self._track_p = np.zeros(3)
        self._track_t = 0.0
        self._track_start = 0.0

    # ------------------------------------------------------------------ samples

    def process(self, obs: BodyObservation, imu: ImuReference | None) -> Verdict:
        """Check one frame's observation (``imu`` the latest lowlevel orientation, None without one)."""
        self.frames += 1
        last, half_period = self._t_last_frame, 0.5 / self.config.rate.expected_hz
        self._bunched = last is not None and obs.t - last < half_period
        self._t_last_frame = obs.t
        self._stalled = False
        self._frame_times.append(obs.t)
        while self._frame_times and obs.t - self._frame_times[0] > RATE_WINDOW_S:
            self._frame_times.popleft()
        verdict = self._check(obs, imu)
        if verdict.torso_m is not None:
            self.last = verdict
        if verdict.reason is None:
            self.published += 1
            for bit, name in (
                (messages.MOCAP_FLAG_ORIENTATION_UNCHECKED, "orientation_unchecked"),
                (messages.MOCAP_FLAG_REACQUIRED, "reacquired"),
            ):
                if verdict.flags & bit:
                    self.flagged[name] += 1
        else:
            self.dropped[verdict.reason] += 1
        return verdict

    def _check(self, obs: BodyObservation, imu: ImuReference | None) -> Verdict:
        if obs.position_m is None or obs.quat_wxyz is None:
            self._visible = False
            return Verdict("occluded")
        p, q = obs.position_m, obs.quat_wxyz
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            self._visible = False
            return Verdict("invalid")
        if abs(float(np.linalg.norm(q)) - 1.0) > QUAT_NORM_TOLERANCE:
            self._visible = False
            return Verdict("invalid")
        self._visible = True
        torso, q_wt = self.alignment.torso_pose(p, q)
        marker = marker_point(torso, q_wt, self.marker_offset_torso_m)
        flags = 0
        tilt_error: float | None = None
        if imu is None or obs.t - imu.t > self.config.checks.imu_max_age_s:
            self.imu_check = "no_state"
            flags |= messages.MOCAP_FLAG_ORIENTATION_UNCHECKED
        else:
            tilt_error = gravity_disagreement_rad(q_wt, imu.quat_wxyz)
            if tilt_error > math.radians(self.config.checks.tilt_max_deg):
                self.imu_check = "disagrees"
                return Verdict("orientation", 0, marker, torso, q_wt, tilt_error)
            self.imu_check = "agrees"
        if not self._jump_ok(torso, obs.t):
            return Verdict("jump", 0, marker, torso, q_wt, tilt_error)
        if self._reacquired:
            flags |= messages.MOCAP_FLAG_REACQUIRED
        return Verdict(None, flags, marker, torso, q_wt, tilt_error)

    def _bound(self, dt: float) -> float:
        """The largest displacement ``dt`` s (arrival times) after a sample: ``jump_max_m`` per period,
        and ``backlog_frames`` periods for a bunched frame (the library may have skipped frames)."""
        checks = self.config.checks
        periods = max(1.0, dt * self.config.rate.expected_hz)
        if self._bunched:
            periods = max(periods, float(checks.backlog_frames))
        return checks.jump_max_m * periods

    def _jump_ok(self, torso: FloatArray, t: float) -> bool:
        """The jump check; sets ``_reacquired`` when a held track is accepted."""
        self._reacquired = False
        if self._accepted_p is None:
            return self._accept(torso, t)
        if not self._hold:
            if float(np.linalg.norm(torso - self._accepted_p)) <= self._bound(t - self._accepted_t):
                return self._accept(torso, t)
            self._hold = True
            self._track_p, self._track_t, self._track_start = torso, t, t
            return False
        if float(np.linalg.norm(torso - self._accepted_p)) <= JUMP_RETURN_FACTOR * self.config.checks.jump_max_m:
            self._hold = False
            return self._accept(torso, t)
        if float(np.linalg.norm(torso - self._track_p)) <= self._bound(t - self._track_t):
            self._track_p, self._track_t = torso, t
            if t - self._track_start >= self.config.checks.jump_reacquire_s:
                self._hold = False
                self._reacquired = True
                return self._accept(torso, t)
            return False
        self._track_p, self._track_t, self._track_start = torso, t, t
        return False

    def _accept(self, torso: FloatArray, t: float) -> bool:
        self._accepted_p, self._accepted_t = torso, t
        return True

    def record_latency(self, latency_s: float) -> None:
        """One published sample's latency, s."""
        self._latencies_s.append(latency_s)

    # ------------------------------------------------------------------ status

    def state(self, now: float, *, error: str = "") -> messages.MocapBridgeState:
        """The bridge's state at monotonic ``now`` (counts a stall once, when it begins)."""
        if error:
            return "error"
        if self._t_last_frame is None:
            return "connecting"
        if now - self._t_last_frame > self.config.rate.stall_timeout_s:
            if not self._stalled:
                self._stalled = True
                self.dropped["stall"] += 1
            return "stalled"
        if self._hold:
            return "jump_hold"
        if not self._visible:
            return "occluded"
        return "streaming"

    def rate_hz(self) -> float:
        """Frames per second over the last :data:`RATE_WINDOW_S` (0 with fewer than two)."""
        times = self._frame_times
        if len(times) < 2 or times[-1] <= times[0]:
            return 0.0
        return (len(times) - 1) / (times[-1] - times[0])

    def status(self, now: float, *, t: float, seq: int, error: str = "") -> messages.MocapStatus:
        """The ``mocap/status`` message at monotonic ``now`` (``t`` its robot-time stamp)."""
        state = self.state(now, error=error)
        lat = np.asarray(self._latencies_s, dtype=np.float64)
        p50, p99 = (float(v) for v in np.percentile(lat, [50, 99])) if lat.size else (0.0, 0.0)
        last = self.last
        tilt_error = None if last is None or last.tilt_error_rad is None else math.degrees(last.tilt_error_rad)
        return messages.MocapStatus(
            t=t,
            seq=seq,
            state=state,
            system=self.config.system,
            rigid_body=self.config.rigid_body,
            frames=self.frames,
            published=self.published,
            dropped=dict(self.dropped),
            flagged=dict(self.flagged),
            rate_hz=0.0 if state == "stalled" else self.rate_hz(),
            latency_ms_p50=1e3 * p50,
            latency_ms_p99=1e3 * p99,
            imu_check=self.imu_check,
            tilt_error_deg=tilt_error,
            position=None if last is None or last.torso_m is None else messages.as_vec3(last.torso_m),
            tilt_deg=None if last is None or last.quat_wxyz is None else math.degrees(tilt_rad(last.quat_wxyz)),
            error=error,
        )
