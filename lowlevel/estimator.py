r"""State estimation from the robot's sensors (IMU, mocap, encoders); never from the twin's truth.

- **Orientation, rate**: the IMU quaternion (normalized, wxyz) and the gyro minus
  the configured bias ``gyro_bias_body`` (rad/s), after the robot's calibration (when given:
  :meth:`lowlevel.calibration.Calibration.correct_imu`, its bias and mounting alignment).
- **Foot**: ℓ from the encoder; ℓ̇ by differencing ℓ over the loop period and a
  first-order low-pass of time constant ``foot_velocity_tau`` s.
- **Contact** from the foot deflection, with hysteresis. The cable may hold the
  spring compressed in flight, so the test is on the *excess* deflection, the
  part that the spring, its damper and the known cable force ``f`` (the last
  command) do not explain — the ground force over the leg stiffness k̂ (below):

      ε = ℓ + (b ℓ̇ − f) / k̂,    contact ← ε > contact_on,    no contact ← ε < contact_off.

  With the cable slack (``f = 0``) this is ``ℓ + b ℓ̇/k̂ > threshold``. A new
  contact is not declared within ``contact_min_flight`` s of the last lift-off:
  the foot rebounding off its hard stop right after lift-off makes ε ring by up
  to ≈ 2.6 mm (measured in the twin), close to ``contact_on``.
- **Leg stiffness k̂**, learned in flight. ε needs the ratio of the cable force to the
  deflection it holds, and the model's ``k`` is not that ratio on a real leg (the data
  sheet lists four stiffnesses; the cable force is a motor current through a pulley and a
  stretch factor). With the spring 10 % softer than the model, a pre-load of 30 mm held
  by ``f = k ℓ*`` leaves ε ≈ ℓ* (k/k_true − 1) ≈ 3.3 mm in *flight*, above
  ``contact_on``: the detector fired ≈ 5 times per real touchdown, the foot let go of its
  pre-load in mid-air and the MPC planned stance in flight (``model_error.toml`` fell at
  20–25 s, drifting in a growing xy spiral). So in flight, while the foot is off its hard
  stop (ℓ ≥ ``STIFFNESS_MIN_DEFLECTION_M``), past the lift-off rebound
  (``contact_min_flight``), not turning fast (``STIFFNESS_MAX_TILT_RATE``: a flip's
  centrifugal pull on the foot) and clear of the ground by mocap (foot contact point at least
  ``STIFFNESS_GROUND_CLEARANCE_M`` above z = 0, the ground the MPC's schedule assumes), the
  leg's relative dynamics ``μ ℓ̈ = f − k ℓ − b ℓ̇`` give one sample ``y = f − b ℓ̇ − μ ℓ̈``
  of ``k ℓ``, and k̂ is their recursive least-squares fit with exponential forgetting:

      S_ℓℓ ← λ S_ℓℓ + ℓ²,   S_yℓ ← λ S_yℓ + y ℓ,   k̂ = S_yℓ / S_ℓℓ,   λ = exp(−dt / STIFFNESS_MEMORY_S),

  started from the model's k with the weight of ``STIFFNESS_PRIOR_S`` s of samples at
  ``STIFFNESS_PRIOR_DEFLECTION_M`` and kept within ``STIFFNESS_BOUNDS`` × k. The clearance
  gate keeps a ground contact the detector missed from teaching a softer k̂ (which would
  hide the contact further). Without mocap there are no samples: k̂ stays the model's k.
  k̂ replaces k in ε and in the stance leg force (``Estimate.spring_stiffness``).
- **Position, velocity** of the torso origin (world m, m/s): an α-β filter on
  mocap with latency compensation. Between samples the estimate is propagated
  each loop: in flight ballistically (``a = −g e_z``); in stance with the leg
  force along the leg, ``a = −g e_z + R e_z k̂ ε / m``, and the velocity pulled
  (time constant ``stance_velocity_tau``) towards the leg kinematics of a pinned
  foot, ``v_kin = −R (ω × d + ℓ̇ e_z)``, ``d = (0, 0, z_foot + ℓ − r_foot)``.
  A mocap sample of the marker taken at ``t_s`` (the reading's
  :class:`~lowlevel.backends.base.MocapFix`, stamped by the backend) is converted to the torso origin with the
  orientation estimated at ``t_s``, ``p_s = p_marker − R(q(t_s)) r_marker``, and
  compared with the estimate kept in the history at ``t_s``:
  ``e = p_s − p̂(t_s)``. The correction ``δp = α e``, ``δv = β e / T_mocap`` is
  applied at ``t_s`` and carried forward to every later history entry and to now
  with the linear propagation model: ``p(t_i) += δp + δv (t_i − t_s)``,
  ``v(t_i) += δv``. So a delayed sample corrects the present, not the past.
- **Wheels**: the encoder angles and speeds as read.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from core import messages
from core.params import Robot
from core.so3 import quat_normalize_wxyz, quat_rotate_floats_wxyz, quat_rotate_wxyz
from lowlevel.backends.base import SensorReading
from lowlevel.calibration import Calibration
from lowlevel.config import EstimatorConfig

FloatArray = npt.NDArray[np.float64]

#: Forgetting time of the leg-stiffness fit, s of flight samples (≈ 3 hops of samples).
STIFFNESS_MEMORY_S = 1.0
#: Weight of the model's stiffness at the start, as this many s of samples at the prior deflection.
#: Small, so a first flight (≈ 50 ms of samples before the pre-load is in) already corrects it.
STIFFNESS_PRIOR_S = 0.005
#: Deflection (m) the prior's weight is counted at (a typical pre-load).
STIFFNESS_PRIOR_DEFLECTION_M = 0.03
#: Samples only with the foot this far (m) off its hard stop (the stop's force is not in the model).
STIFFNESS_MIN_DEFLECTION_M = 0.01
#: Samples only with the foot contact point this high (m) above the ground, by the mocap estimate.
STIFFNESS_GROUND_CLEARANCE_M = 0.02
#: Samples only below this body rate about the torso's x and y axes (rad/s): turning at ω the foot
#: feels a centrifugal pull μ ω² |z_foot| along the leg (≈ 90 N at a flip's 26 rad/s, 0.5 N here).
STIFFNESS_MAX_TILT_RATE = 2.0
#: k̂ stays within these multiples of the model's stiffness.
STIFFNESS_BOUNDS = (0.5, 2.0)


@dataclass(frozen=True, slots=True)
class Estimate:
    """The estimated state at robot time ``t`` (s), with the wire ``State`` field names.

    ``position`` torso origin world m, ``quat_wxyz`` body → world, ``velocity``
    world m/s, ``angular_velocity_body`` rad/s, ``contact`` foot on the ground,
    ``wheel_angles`` rad, ``wheel_speeds`` rad/s, ``foot_deflection`` m,
    ``foot_velocity`` m/s; ``position_valid`` False before the first mocap sample
    or after ``mocap_timeout`` s without one (the loop's supervisor then leaves RUNNING
    for SAFE: :meth:`lowlevel.supervisor.Supervisor.position_check`); ``excess_deflection`` ε m (the
    contact statistic); ``spring_stiffness`` k̂ N/m, the leg stiffness learned in flight.
    """

    t: float
    position: FloatArray
    quat_wxyz: FloatArray
    velocity: FloatArray
    angular_velocity_body: FloatArray
    contact: bool
    wheel_angles: FloatArray
    wheel_speeds: FloatArray
    foot_deflection: float
    foot_velocity: float
    position_valid: bool
    excess_deflection: float
    spring_stiffness: float = math.nan

    def to_message(self, seq: int = 0) -> messages.State:
        """The wire ``State`` message of this estimate."""
        return messages.State(
            seq=seq,
            t=self.t,
            position=messages.as_vec3(self.position),
            quat_wxyz=messages.as_quat_wxyz(self.quat_wxyz),
            velocity=messages.as_vec3(self.velocity),
            angular_velocity_body=messages.as_vec3(self.angular_velocity_body),
            contact=self.contact,
            wheel_angles=messages.as_vec3(self.wheel_angles),
            wheel_speeds=messages.as_vec3(self.wheel_speeds),
            foot_deflection=self.foot_deflection,
            foot_velocity=self.foot_velocity,
        )


def _cross(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float]:
    """``a × b`` of two 3-vectors in floats: the products and differences of ``np.cross`` (same bits)
    without its ~20 µs of argument handling."""
    a0, a1, a2 = a
    b0, b1, b2 = b
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


def _frozen(values: FloatArray) -> FloatArray:
    """``values`` made read-only, not copied: an :class:`Estimate` is shared by all who ask for it, and
    the estimator's state vectors are replaced, never written into (a write into one raises)."""
    values.flags.writeable = False
    return values


class Estimator:
    """The lowlevel's estimator; :meth:`update` once per loop with the sensor reading."""

    def __init__(
        self, robot: Robot, config: EstimatorConfig, *, dt: float, calibration: Calibration | None = None
    ) -> None:
        self.config = config
        #: The IMU's bias and mounting alignment (:mod:`lowlevel.calibration`), applied before ``gyro_bias_body``.
        self.calibration = calibration
        self.gravity = float(robot.gravity)
        self.mass = float(robot.total_mass)
        self.model_stiffness = float(robot.limits.spring_stiffness)
        self.damping = float(robot.foot.spring_damping)
        foot_mass = float(robot.foot.mass)
        self.reduced_mass = foot_mass * (self.mass - foot_mass) / self.mass
        self._stiffness_decay = math.exp(-dt / STIFFNESS_MEMORY_S)
        self._stiffness_bounds = (
            STIFFNESS_BOUNDS[0] * self.model_stiffness,
            STIFFNESS_BOUNDS[1] * self.model_stiffness,
        )
        self.foot_offset_z = float(robot.foot.rest_offset_z - robot.foot.contact_radius)
        self.marker_offset_body = np.asarray(robot.sensors.mocap_marker_offset, dtype=np.float64)
        self.gyro_bias_body = np.asarray(config.gyro_bias_body, dtype=np.float64)
        self.dt = float(dt)
        self._n_history = max(2, math.ceil(config.history / dt) + 2)
        self._hist_t = np.full(self._n_history, -math.inf)
        self._hist_p = np.zeros((self._n_history, 3))
        self._hist_v = np.zeros((self._n_history, 3))
        self._hist_q = np.zeros((self._n_history, 4))
        self.mocap_rejected = 0
        self.reset()

    def reset(self) -> None:
        """Forget everything: no position until the next mocap sample, no contact."""
        self._estimate: Estimate | None = None
        self._t: float | None = None
        self._p = np.zeros(3)
        self._v = np.zeros(3)
        self._q = np.array([1.0, 0.0, 0.0, 0.0])
        self._omega = np.zeros(3)
        self._deflection = 0.0
        self._deflection_rate = 0.0
        self._deflection_acc = 0.0
        self._excess = 0.0
        prior = (STIFFNESS_PRIOR_S / self.dt) * STIFFNESS_PRIOR_DEFLECTION_M**2
        self._s_ll = prior
        self._s_yl = prior * self.model_stiffness
        self.stiffness = self.model_stiffness
        self.stiffness_samples = 0
        self._contact = False
        self._t_liftoff = -math.inf
        self._wheel_angles = np.zeros(3)
        self._wheel_speeds = np.zeros(3)
        self._position_init = False
        self._t_last_mocap = -math.inf
        self._hist_t[:] = -math.inf
        self._head = 0

    @property
    def estimate(self) -> Estimate:
        """The latest estimate: read-only copies of the state, built once per :meth:`update` / :meth:`reset`
        (the loop, its supervisor and the publisher each ask for it every cycle)."""
        if self._estimate is None:
            t = self._t if self._t is not None else 0.0
            self._estimate = Estimate(
                t=t,
                position=_frozen(self._p),
                quat_wxyz=_frozen(self._q),
                velocity=_frozen(self._v),
                angular_velocity_body=_frozen(self._omega),
                contact=self._contact,
                wheel_angles=_frozen(self._wheel_angles),
                wheel_speeds=_frozen(self._wheel_speeds),
                foot_deflection=self._deflection,
                foot_velocity=self._deflection_rate,
                position_valid=self.position_valid(t),
                excess_deflection=self._excess,
                spring_stiffness=self.stiffness,
            )
        return self._estimate

    def position_valid(self, t: float) -> bool:
        """Whether the position is valid at robot time ``t`` s: a mocap sample was fused, the last
        one at most ``mocap_timeout`` s before ``t`` (the loop's supervisor acts on it)."""
        return self._position_init and (t - self._t_last_mocap) <= self.config.mocap_timeout

    def mocap_age(self, t: float) -> float:
        """Seconds from the last fused mocap sample to robot time ``t`` (inf before the first)."""
        return t - self._t_last_mocap if self._position_init else math.inf

    def update(self, reading: SensorReading, t: float, foot_force_n: float) -> Estimate:
        """Fold in one reading at robot time ``t`` (s); ``foot_force_n`` the cable force in effect (N).

        The reading must be finite (the controller checks before calling).
        """
        cfg = self.config
        self._estimate = None
        dt = 0.0 if self._t is None else t - self._t
        quat_wxyz = np.asarray(reading.quat_wxyz, dtype=np.float64)
        omega = np.asarray(reading.angular_velocity_body, dtype=np.float64)
        if self.calibration is not None:
            quat_wxyz, omega = self.calibration.correct_imu(quat_wxyz, omega)
        self._q = quat_normalize_wxyz(quat_wxyz)
        self._omega = omega - self.gyro_bias_body
        self._wheel_angles = np.array(
            reading.wheel_angles_rad, dtype=np.float64
        )  # a copy: the reading is the backend's
        self._wheel_speeds = np.array(reading.wheel_speeds_rad_s, dtype=np.float64)

        deflection = float(reading.foot_deflection_m)
        if dt > 0.0:
            raw_rate = (deflection - self._deflection) / dt
            gain = dt / (cfg.foot_velocity_tau + dt)
            previous_rate = self._deflection_rate
            self._deflection_rate += gain * (raw_rate - self._deflection_rate)
            raw_acc = (self._deflection_rate - previous_rate) / dt
            self._deflection_acc += gain * (raw_acc - self._deflection_acc)
        self._deflection = deflection
        if not self._contact and t - self._t_liftoff >= cfg.contact_min_flight:
            self._learn_stiffness(t, foot_force_n)
        self._excess = deflection + (self.damping * self._deflection_rate - foot_force_n) / self.stiffness
        if self._contact and self._excess < cfg.contact_off:
            self._contact = False
            self._t_liftoff = t
        elif not self._contact and self._excess > cfg.contact_on and t - self._t_liftoff >= cfg.contact_min_flight:
            self._contact = True

        if self._position_init and dt > 0.0:
            self._propagate(dt)
        self._t = t
        self._push_history()
        if reading.mocap is not None:
            self._fuse_mocap(np.asarray(reading.mocap.position_world_m, dtype=np.float64), reading.mocap.t_s, t)
        return self.estimate

    def _learn_stiffness(self, t: float, foot_force_n: float) -> None:
        """One flight sample of the leg stiffness fit (module doc), if the foot is free and clear."""
        ell = self._deflection
        if ell < STIFFNESS_MIN_DEFLECTION_M or not self.position_valid(t):
            return
        if math.hypot(self._omega[0], self._omega[1]) > STIFFNESS_MAX_TILT_RATE:
            return
        r33 = 1.0 - 2.0 * (self._q[1] ** 2 + self._q[2] ** 2)
        if self._p[2] + r33 * (self.foot_offset_z + ell) < STIFFNESS_GROUND_CLEARANCE_M:
            return
        y = foot_force_n - self.damping * self._deflection_rate - self.reduced_mass * self._deflection_acc
        decay = self._stiffness_decay
        self._s_ll = decay * self._s_ll + ell * ell
        self._s_yl = decay * self._s_yl + y * ell
        lo, hi = self._stiffness_bounds
        self.stiffness = min(max(self._s_yl / self._s_ll, lo), hi)
        self.stiffness_samples += 1

    def _propagate(self, dt: float) -> None:
        """Advance p̂, v̂ by ``dt`` s: ballistic in flight, leg force and leg kinematics in stance."""
        # Per component in floats, the operations (and order) of the array formulas
        # p + v dt + ½ a dt², v + a dt and, in stance, v + γ (v_kin − v).
        acc = [0.0, 0.0, -self.gravity]
        if self._contact:
            leg_force = max(0.0, self.stiffness * self._excess)
            leg_acc = quat_rotate_floats_wxyz(self._q, 0.0, 0.0, leg_force / self.mass)
            acc = [a + b for a, b in zip(acc, leg_acc, strict=True)]
        p, v = self._p.tolist(), self._v.tolist()
        position = [pi + vi * dt + 0.5 * ai * dt * dt for pi, vi, ai in zip(p, v, acc, strict=True)]
        velocity = [vi + ai * dt for vi, ai in zip(v, acc, strict=True)]
        if self._contact and self.config.stance_velocity_tau > 0.0:
            c0, c1, c2 = _cross(self._omega.tolist(), (0.0, 0.0, self.foot_offset_z + self._deflection))
            leg = quat_rotate_floats_wxyz(self._q, c0 + 0.0, c1 + 0.0, c2 + self._deflection_rate)
            gain = dt / (self.config.stance_velocity_tau + dt)
            velocity = [vi + gain * (-li - vi) for vi, li in zip(velocity, leg, strict=True)]
        self._p = np.array(position)
        self._v = np.array(velocity)

    def _push_history(self) -> None:
        i = self._head
        self._hist_t[i] = self._t if self._t is not None else 0.0
        self._hist_p[i] = self._p
        self._hist_v[i] = self._v
        self._hist_q[i] = self._q
        self._head = (i + 1) % self._n_history

    def _fuse_mocap(self, marker_world: FloatArray, t_sample: float, t_now: float) -> None:
        """α-β correction from a marker sample taken at ``t_sample`` (s), carried forward to ``t_now``."""
        cfg = self.config
        if not (np.isfinite(marker_world).all() and math.isfinite(t_sample)) or t_sample > t_now + 1e-9:
            self.mocap_rejected += 1
            return
        valid = np.isfinite(self._hist_t) & (self._hist_t <= t_sample + 1e-9)
        if not valid.any():
            if self._position_init:
                self.mocap_rejected += 1
                return
            index = (self._head - 1) % self._n_history
        else:
            candidates = np.where(valid, self._hist_t, -math.inf)
            index = int(np.argmax(candidates))
        q_sample = self._hist_q[index]
        measured = marker_world - quat_rotate_wxyz(q_sample, self.marker_offset_body)
        self._t_last_mocap = t_now
        if not self._position_init:
            self._p = measured
            self._v = np.zeros(3)
            self._position_init = True
            self._hist_t[:] = -math.inf
            self._push_history()
            return
        error = measured - self._hist_p[index]
        delta_p = cfg.mocap_alpha * error
        delta_v = (cfg.mocap_beta / cfg.mocap_period) * error
        later = np.isfinite(self._hist_t) & (self._hist_t >= self._hist_t[index])
        lag = np.where(later, self._hist_t - self._hist_t[index], 0.0)
        self._hist_p[later] += delta_p + np.outer(lag[later], delta_v)
        self._hist_v[later] += delta_v
        self._p = self._p + delta_p + delta_v * (t_now - self._hist_t[index])
        self._v = self._v + delta_v
