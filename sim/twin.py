"""The MuJoCo twin of the robot: physics, actuator limits, disturbances, sensors, ground truth.

The model is :func:`core.modelgen.mjcf` of the robot (1 ms step, implicit-fast
integrator), optionally of a robot differing from the controller's model
(:class:`ModelError`: the torso mass and inertia, the spring stiffness and the motors'
torque constant scaled). Per
:meth:`Twin.step`:

1. wheel torques (N·m, wheel_1..3, about each wheel's spin axis; the torso
   receives ``−τ_i a_i``) are clamped to ``±wheel_torque_max``; a wheel already
   at or beyond ``wheel_speed_max`` (rad/s, relative to the torso) gets no torque
   that would speed it up further (``τ_i θ̇_i > 0`` → ``τ_i = 0``: the motor's
   back-EMF saturation);
2. the foot cable force (N, along +ℓ, compressing the spring) is clamped to
   ``[0, cable_force_max]``: the cable can only pull;
3. the active disturbance forces (world frame, N) are summed and applied at the
   torso's centre of mass (``xfrc_applied``);
4. ``mj_step``, then collision detection at the new state (for the truth
   ``contact`` flag) and the sensor models.

State conventions (``docs/CONVENTIONS.md``): position world m, quaternion wxyz
body → world, linear velocity world m/s, angular velocity body rad/s (MuJoCo's
free joint stores exactly these), wheel angles/speeds relative to the torso,
foot deflection ℓ m (compression positive).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated

import msgspec
import mujoco
import numpy as np
import numpy.typing as npt

from core import messages, modelgen
from core.params import Robot
from sim.errors import TwinError
from sim.sensors import SensorConfig, SensorModel, SensorReading

FloatArray = npt.NDArray[np.float64]
PositiveScale = Annotated[float, msgspec.Meta(gt=0.0, le=10.0)]


class ModelError(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """How the twin's robot differs from the controller's: multiplicative scales (1 = none).

    ``torso_mass_scale`` (torso mass), ``torso_inertia_scale`` (the torso's principal
    inertias), ``spring_stiffness_scale`` (the foot spring), ``wheel_torque_scale`` (the
    motors' torque constant: a wheel delivers ``scale`` × the torque it was commanded after
    the ±``wheel_torque_max`` clamp, as a motor whose Kt differs from the drive's setting).
    """

    torso_mass_scale: PositiveScale = 1.0
    torso_inertia_scale: PositiveScale = 1.0
    spring_stiffness_scale: PositiveScale = 1.0
    wheel_torque_scale: PositiveScale = 1.0


@dataclass(frozen=True, slots=True)
class Disturbance:
    """A force ``force_world`` (N, world frame) on the torso CoM for ``t_start ≤ t < t_end`` (s)."""

    t_start: float
    t_end: float
    force_world: FloatArray

    def active(self, t: float) -> bool:
        """True when the force acts at time ``t`` (s)."""
        return self.t_start <= t < self.t_end


@dataclass(frozen=True, slots=True)
class TruthSample:
    """The twin's exact state at time ``t`` (s), with the wire ``Truth`` field names.

    ``position`` torso origin world m; ``quat_wxyz`` body → world; ``velocity``
    world m/s; ``angular_velocity_body`` rad/s; ``contact`` foot sphere touching
    the floor (MuJoCo contacts); ``wheel_angles`` rad, ``wheel_speeds`` rad/s
    (relative to the torso); ``foot_deflection`` ℓ m, ``foot_velocity`` ℓ̇ m/s;
    ``wheel_torques_applied`` N·m and ``foot_force_applied`` N after the limits;
    ``disturbance_force_world`` N, the sum of the active disturbances.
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
    wheel_torques_applied: FloatArray
    foot_force_applied: float
    disturbance_force_world: FloatArray

    def to_message(self, seq: int = 0) -> messages.Truth:
        """The wire ``Truth`` (quaternion renormalized, deflection clipped to the wire's range)."""
        return messages.Truth(
            t=float(self.t),
            seq=seq,
            position=messages.as_vec3(self.position),
            quat_wxyz=messages.as_quat_wxyz(self.quat_wxyz / np.linalg.norm(self.quat_wxyz)),
            velocity=messages.as_vec3(self.velocity),
            angular_velocity_body=messages.as_vec3(self.angular_velocity_body),
            contact=bool(self.contact),
            wheel_angles=messages.as_vec3(self.wheel_angles),
            wheel_speeds=messages.as_vec3(self.wheel_speeds),
            foot_deflection=float(np.clip(self.foot_deflection, *messages.FOOT_DEFLECTION_RANGE_M)),
            foot_velocity=float(self.foot_velocity),
        )


def robot_with_model_error(robot: Robot, model_error: ModelError) -> Robot:
    """``robot`` with its torso mass, torso inertia and spring stiffness scaled by ``model_error``."""
    torso = msgspec.structs.replace(
        robot.torso,
        mass=robot.torso.mass * model_error.torso_mass_scale,
        inertia_diag=tuple(i * model_error.torso_inertia_scale for i in robot.torso.inertia_diag),
    )
    limits = msgspec.structs.replace(
        robot.limits, spring_stiffness=robot.limits.spring_stiffness * model_error.spring_stiffness_scale
    )
    return msgspec.structs.replace(robot, torso=torso, limits=limits)


def _vector(name: str, value: object, n: int) -> FloatArray:
    """``value`` as a finite float array of shape (n,), else :class:`TwinError` naming ``name``."""
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (n,) or not all(map(math.isfinite, arr.tolist())):
        raise TwinError(f"Twin: {name} must be {n} finite numbers, got {value!r}")
    return arr


class Twin:
    """The simulated robot: ``reset``, then ``step(wheel_torques_nm, foot_force_n)`` every 1 ms.

    ``robot`` is the controller's model; the twin simulates
    :func:`robot_with_model_error` of it. ``gravity=False`` zeroes gravity (for
    attitude tests of a free-floating robot). ``seed`` seeds the sensor noise.
    """

    def __init__(
        self,
        robot: Robot,
        *,
        seed: int = 0,
        sensors: SensorConfig | None = None,
        model_error: ModelError | None = None,
        gravity: bool = True,
        timestep: float = 0.001,
    ) -> None:
        self.nominal_robot = robot
        self.model_error = model_error if model_error is not None else ModelError()
        self.robot = robot_with_model_error(robot, self.model_error)
        self.model = mujoco.MjModel.from_xml_string(modelgen.mjcf(self.robot, timestep=timestep))
        if not gravity:
            self.model.opt.gravity[:] = 0.0
        self.data = mujoco.MjData(self.model)
        self.dt = float(self.model.opt.timestep)
        self.sensor_config = sensors if sensors is not None else SensorConfig()
        self.sensors = SensorModel(self.robot, self.sensor_config, dt=self.dt, seed=seed)

        m = self.model
        root = m.joint("root")
        self._qadr_root = int(root.qposadr[0])
        self._vadr_root = int(root.dofadr[0])
        self._qadr_wheels = np.array([int(m.joint(n).qposadr[0]) for n in modelgen.WHEEL_JOINTS])
        self._vadr_wheels = np.array([int(m.joint(n).dofadr[0]) for n in modelgen.WHEEL_JOINTS])
        self._wheel_dofs = tuple(int(a) for a in self._vadr_wheels)
        self._qadr_foot = int(m.joint(modelgen.FOOT_JOINT).qposadr[0])
        self._vadr_foot = int(m.joint(modelgen.FOOT_JOINT).dofadr[0])
        self._act_wheels = np.array([int(m.actuator(n).id) for n in modelgen.WHEEL_MOTORS])
        self._act_foot = int(m.actuator(modelgen.FOOT_MOTOR).id)
        self._torso_body = int(m.body(modelgen.TORSO_BODY).id)
        self._foot_geom = int(m.geom("foot_geom").id)
        self._floor_geom = int(m.geom("floor").id)

        self.wheel_torque_max = float(self.robot.limits.wheel_torque_max)
        self.wheel_speed_max = float(self.robot.limits.wheel_speed_max)
        self.cable_force_max = float(self.robot.foot.cable_force_max)
        self.disturbances: list[Disturbance] = []
        self._applied_torques = np.zeros(3)
        self._applied_foot_force = 0.0
        self._applied_disturbance = np.zeros(3)
        self._contact = False
        self._held_root: FloatArray | None = None
        self._hold_rotates = False
        self.reset()

    @property
    def t(self) -> float:
        """Simulated time, s (0 at the last reset)."""
        return float(self.data.time)

    @property
    def total_mass(self) -> float:
        """Mass of the simulated robot, kg (including any model error)."""
        return float(np.sum(self.model.body_mass))

    def reset(
        self,
        position: FloatArray | tuple[float, float, float] = (0.0, 0.0, 0.5),
        quat_wxyz: FloatArray | tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0),
        velocity_world: FloatArray | tuple[float, float, float] = (0.0, 0.0, 0.0),
        angular_velocity_body: FloatArray | tuple[float, float, float] = (0.0, 0.0, 0.0),
        foot_deflection: float = 0.0,
    ) -> SensorReading:
        """Put the robot at a state (world m, wxyz, world m/s, body rad/s, ℓ m), wheels at rest, t = 0.

        Disturbances are kept; the sensors restart from their seed. Returns the
        first sensor reading.
        """
        p = _vector("reset position", position, 3)
        q = _vector("reset quat_wxyz", quat_wxyz, 4)
        norm = float(np.linalg.norm(q))
        if norm < 1e-9:
            raise TwinError(f"Twin.reset: quat_wxyz must be non-zero, got {quat_wxyz!r}")
        v = _vector("reset velocity_world", velocity_world, 3)
        w = _vector("reset angular_velocity_body", angular_velocity_body, 3)
        lo, hi = self.robot.foot.travel
        if not (lo <= foot_deflection <= hi):
            raise TwinError(f"Twin.reset: foot_deflection {foot_deflection!r} m outside the travel [{lo}, {hi}]")
        mujoco.mj_resetData(self.model, self.data)
        d = self.data
        d.qpos[self._qadr_root : self._qadr_root + 3] = p
        d.qpos[self._qadr_root + 3 : self._qadr_root + 7] = q / norm
        d.qpos[self._qadr_foot] = foot_deflection
        d.qvel[self._vadr_root : self._vadr_root + 3] = v
        d.qvel[self._vadr_root + 3 : self._vadr_root + 6] = w
        mujoco.mj_forward(self.model, d)
        self._applied_torques = np.zeros(3)
        self._applied_foot_force = 0.0
        self._applied_disturbance = np.zeros(3)
        self._contact = self._foot_touching()
        self.sensors.reset()
        return self._measure()

    @property
    def held(self) -> bool:
        """True while the torso is held in place ("on the stand": see :meth:`hold`)."""
        return self._held_root is not None

    def hold(self, held: bool = True, *, rotate: bool = False) -> None:
        """Hold the torso at its current pose with zero velocity (``True``) or let it go (``False``).

        While held, wheels and foot move freely but the floating base is restored after
        every step — the simulated counterpart of the robot on its stand before an
        operator releases it. ``rotate``: only the position (and linear velocity) is held, the
        torso turns freely about its origin — a gimbal stand.
        """
        r = self._qadr_root
        self._held_root = self.data.qpos[r : r + 7].copy() if held else None
        self._hold_rotates = rotate

    def add_disturbance(self, t_start: float, t_end: float, force_world: FloatArray | tuple[float, ...]) -> None:
        """Push the torso CoM with ``force_world`` (N, world frame) for ``t_start ≤ t < t_end`` (s)."""
        if not (math.isfinite(t_start) and math.isfinite(t_end) and t_end > t_start):
            raise TwinError(f"Twin.add_disturbance: need finite t_start < t_end, got {t_start!r}, {t_end!r}")
        self.disturbances.append(Disturbance(float(t_start), float(t_end), _vector("force_world", force_world, 3)))

    def clear_disturbances(self) -> None:
        """Remove every disturbance."""
        self.disturbances.clear()

    def limit_wheel_torques(self, wheel_torques_nm: FloatArray) -> FloatArray:
        """The torques the motors deliver: clamp to ±``wheel_torque_max`` (N·m), times the model error's
        ``wheel_torque_scale``, none speeding up a wheel at or beyond ``wheel_speed_max`` (rad/s)."""
        # Per wheel in floats: np.clip / np.where's bits for finite torques, without their wrappers.
        lim, scale, speed_max = self.wheel_torque_max, self.model_error.wheel_torque_scale, self.wheel_speed_max
        qvel = self.data.qvel
        out = []
        for value, adr in zip(np.asarray(wheel_torques_nm, dtype=np.float64).tolist(), self._wheel_dofs, strict=True):
            tau = min(max(value, -lim), lim)
            if scale != 1.0:
                tau = tau * scale
            speed = float(qvel[adr])
            out.append(0.0 if abs(speed) >= speed_max and tau * speed > 0.0 else tau)
        return np.array(out, dtype=np.float64)

    def step(self, wheel_torques_nm: FloatArray | tuple[float, ...], foot_force_n: float) -> SensorReading:
        """Apply the (limited) actuation and disturbances for one step of ``dt`` s; the new sensor reading.

        Raises:
            TwinError: a command is not finite or has the wrong shape.
        """
        tau = self.limit_wheel_torques(_vector("wheel_torques_nm", wheel_torques_nm, 3))
        f = float(foot_force_n)
        if not math.isfinite(f):
            raise TwinError(f"Twin.step: foot_force_n must be finite, got {foot_force_n!r}")
        f = min(max(f, 0.0), self.cable_force_max)
        t = self.t
        force = np.zeros(3)
        for disturbance in self.disturbances:
            if disturbance.active(t):
                force += disturbance.force_world
        d = self.data
        d.ctrl[self._act_wheels] = tau
        d.ctrl[self._act_foot] = f
        d.xfrc_applied[self._torso_body, :3] = force
        self._applied_torques = tau
        self._applied_foot_force = f
        self._applied_disturbance = force
        mujoco.mj_step(self.model, d)
        if self._held_root is not None:
            r, v = self._qadr_root, self._vadr_root
            if self._hold_rotates:  # position and linear velocity only
                d.qpos[r : r + 3] = self._held_root[:3]
                d.qvel[v : v + 3] = 0.0
            else:
                d.qpos[r : r + 7] = self._held_root
                d.qvel[v : v + 6] = 0.0
        mujoco.mj_fwdPosition(self.model, d)
        self._contact = self._foot_touching()
        return self._measure()

    def _foot_touching(self) -> bool:
        """True when MuJoCo reports a contact between the foot sphere and the floor."""
        d = self.data
        if d.ncon == 0:
            return False
        contact = d.contact  # read once: each attribute read builds new array views
        geom1, geom2, dist = contact.geom1, contact.geom2, contact.dist
        for i in range(d.ncon):
            g1, g2 = int(geom1[i]), int(geom2[i])
            if {g1, g2} == {self._foot_geom, self._floor_geom} and dist[i] <= 0.0:
                return True
        return False

    def _measure(self) -> SensorReading:
        qpos, qvel = self.data.qpos, self.data.qvel  # each MjData attribute read builds a new array view
        r = self._qadr_root
        return self.sensors.measure(
            self.t,
            qpos[r : r + 3],
            qpos[r + 3 : r + 7],
            qvel[self._vadr_root + 3 : self._vadr_root + 6],
            qpos[self._qadr_wheels],
            qvel[self._vadr_wheels],
            float(qpos[self._qadr_foot]),
        )

    def truth(self) -> TruthSample:
        """The exact state now (copies)."""
        qpos, qvel = self.data.qpos, self.data.qvel
        r, v = self._qadr_root, self._vadr_root
        return TruthSample(
            t=self.t,
            position=qpos[r : r + 3].copy(),
            quat_wxyz=qpos[r + 3 : r + 7].copy(),
            velocity=qvel[v : v + 3].copy(),
            angular_velocity_body=qvel[v + 3 : v + 6].copy(),
            contact=self._contact,
            wheel_angles=qpos[self._qadr_wheels],  # fancy indexing copies
            wheel_speeds=qvel[self._vadr_wheels],
            foot_deflection=float(qpos[self._qadr_foot]),
            foot_velocity=float(qvel[self._vadr_foot]),
            wheel_torques_applied=self._applied_torques.copy(),
            foot_force_applied=self._applied_foot_force,
            disturbance_force_world=self._applied_disturbance.copy(),
        )
