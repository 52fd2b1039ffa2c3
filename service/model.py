r"""The robot model of the MPC: Pinocchio 4 built from the generated URDF.

:class:`RobotModel` holds everything the model layer needs, built once from a
:class:`core.params.Robot`:

- the Pinocchio model (free-flyer root, ``core.modelgen.urdf``) and a scratch data;
- a copy of the model without gravity (used for products with ``M(q)⁻¹`` and their
  derivatives in the lift-off map);
- the 3D point contact of the foot used in stance (``"ground"`` mode): the
  ``foot_contact`` frame (``(0, 0, −r)`` in the foot joint frame) pinned, expressed
  ``LOCAL_WORLD_ALIGNED``, with zero Baumgarte gains;
- the joint indices, looked up by name (Pinocchio sorts URDF joints by name:
  never hard-code positions), and the permutation between Pinocchio's velocity
  order and the MPC state's order (``docs/mpc-interface.md``);
- the passive foot spring ``k`` (N/m, limits profile) and damper ``b`` (N·s/m).

Pinocchio coordinates (``nq = 14``, ``nv = 10``)::

    q = [p (3, world, m), quat (x, y, z, w), foot ℓ (m), (cos θᵢ, sin θᵢ) for wheel_1..3]
    v = [v_lin (3, body, m/s), ω (3, body, rad/s), ℓ̇ (m/s), θ̇₁..₃ (rad/s)]

(the wheels are unbounded revolute joints: two configuration entries each). The
order above is what Pinocchio produces for the generated URDF; every index used
in the code is the one the model reports.

Generalized force (N, N·m), Pinocchio velocity order::

    τ(q, v, u, f) = [0₆, −k ℓ − b ℓ̇ + f (foot), u₁, u₂, u₃ (wheels)]

with ``u`` the wheel torques (N·m, wheel_1..3) and ``f`` the cable force on the
foot (N, along +ℓ, i.e. compressing).
"""

from __future__ import annotations

from typing import Final, TypedDict

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from core import modelgen
from core.params import Robot
from service import layout
from service.errors import ModelError

FloatArray = np.ndarray

#: The two continuous modes of the hybrid system.
FLIGHT: Final = "flight"
GROUND: Final = "ground"
MODES: Final = (FLIGHT, GROUND)

#: The two impact maps: Δ_{f→g} (touchdown) and Δ_{g→f} (lift-off at the hard stop).
TOUCHDOWN: Final = "touchdown"
LIFTOFF: Final = "liftoff"
IMPACTS: Final = (TOUCHDOWN, LIFTOFF)


def quat_wxyz_to_xyzw(quat_wxyz: FloatArray) -> FloatArray:
    """Reorder a quaternion (w, x, y, z) → (x, y, z, w) (Pinocchio's free-flyer order)."""
    return np.array([quat_wxyz[1], quat_wxyz[2], quat_wxyz[3], quat_wxyz[0]], dtype=float)


def quat_xyzw_to_wxyz(quat_xyzw: FloatArray) -> FloatArray:
    """Reorder a quaternion (x, y, z, w) → (w, x, y, z)."""
    return np.array([quat_xyzw[3], quat_xyzw[0], quat_xyzw[1], quat_xyzw[2]], dtype=float)


def check_mode(mode: str, where: str) -> None:
    """Raise :class:`ModelError` unless ``mode`` is ``"flight"`` or ``"ground"``."""
    if mode not in MODES:
        raise ModelError(f"{where}: unknown mode {mode!r}; expected one of {MODES}")


class StateParts(TypedDict):
    """Named physical quantities of a Pinocchio state (see :meth:`RobotModel.split`)."""

    position: FloatArray
    quat_wxyz: FloatArray
    velocity_world: FloatArray
    velocity_body: FloatArray
    angular_velocity_body: FloatArray
    wheel_angles: FloatArray
    wheel_speeds: FloatArray
    foot_deflection: float
    foot_velocity: float


def _vector(x: ArrayLike, size: int, name: str, where: str) -> FloatArray:
    arr = np.asarray(x, dtype=float)
    if arr.shape != (size,):
        raise ModelError(f"{where}: {name} must have shape ({size},), got {arr.shape}")
    return arr


class RobotModel:
    """Pinocchio model, contact model and index bookkeeping of one robot.

    Attributes
    ----------
    robot: the parameters the model was built from.
    model, data: Pinocchio model (free-flyer root) and its scratch data.
    model_zero_gravity, data_zero_gravity: the same tree with gravity set to zero.
    nq, nv: Pinocchio's configuration (14) and velocity (10) sizes.
    nz, nu: the MPC state (20) and input (3) sizes.
    foot_joint_id, foot_frame_id: Pinocchio ids of the ``foot`` joint and ``foot_contact`` frame.
    foot_q, foot_v: index of ℓ in ``q`` and of ℓ̇ in ``v``.
    wheel_q: index of cos θᵢ in ``q`` (sin θᵢ follows), wheel_1..3.
    wheel_v: index of θ̇ᵢ in ``v``, wheel_1..3.
    perm: (10,) int: entry k is the Pinocchio velocity (and tangent) index of the MPC
        state's velocity entry ``z[10 + k]`` (and of the configuration tangent ``z[k]``).
    contact_models, contact_datas, prox_settings: the stance contact and the proximal
        solver settings used by ``constraintDynamics`` / ``impulseDynamics``.
    spring_stiffness: k, N/m.  spring_damping: b, N·s/m.
    gravity: g, m/s² (along −z world).
    """

    nz: Final[int] = layout.NZ
    nu: Final[int] = 3

    def __init__(self, robot: Robot) -> None:
        self.robot = robot
        self.model: pin.Model = pin.buildModelFromXML(modelgen.urdf(robot), pin.JointModelFreeFlyer())
        self.data: pin.Data = self.model.createData()
        self.model_zero_gravity: pin.Model = pin.Model(self.model)
        self.model_zero_gravity.gravity = pin.Motion.Zero()
        self.data_zero_gravity: pin.Data = self.model_zero_gravity.createData()
        self.nq: int = int(self.model.nq)
        self.nv: int = int(self.model.nv)
        if self.nv != 10 or self.nq != 14:
            raise ModelError(f"RobotModel: expected nq = 14, nv = 10 from the generated URDF, got {self.nq}, {self.nv}")

        self.foot_joint_id: int = int(self.model.getJointId(modelgen.FOOT_JOINT))
        self.foot_frame_id: int = int(self.model.getFrameId(modelgen.FOOT_CONTACT_FRAME))
        self.foot_q: int = int(self.model.idx_qs[self.foot_joint_id])
        self.foot_v: int = int(self.model.idx_vs[self.foot_joint_id])
        wheel_ids = [int(self.model.getJointId(name)) for name in modelgen.WHEEL_JOINTS]
        self.wheel_q: FloatArray = np.array([self.model.idx_qs[j] for j in wheel_ids], dtype=np.intp)
        self.wheel_v: FloatArray = np.array([self.model.idx_vs[j] for j in wheel_ids], dtype=np.intp)
        for j, name in zip(wheel_ids, modelgen.WHEEL_JOINTS, strict=True):
            if self.model.nqs[j] != 2 or self.model.nvs[j] != 1:
                raise ModelError(f"RobotModel: joint {name} is not an unbounded revolute joint (nq = 2, nv = 1)")
        self.perm: FloatArray = np.array([0, 1, 2, 3, 4, 5, *self.wheel_v, self.foot_v], dtype=np.intp)

        contact_placement = self.model.frames[self.foot_frame_id].placement
        if self.model.frames[self.foot_frame_id].parentJoint != self.foot_joint_id:
            raise ModelError("RobotModel: the foot_contact frame is not attached to the foot joint")
        contact = pin.RigidConstraintModel(
            pin.ContactType.CONTACT_3D,
            self.model,
            self.foot_joint_id,
            contact_placement,
            pin.ReferenceFrame.LOCAL_WORLD_ALIGNED,
        )
        contact.name = "foot_contact"
        self.contact_models = pin.StdVec_RigidConstraintModel()
        self.contact_models.append(contact)
        self.contact_datas = pin.StdVec_RigidConstraintData()
        self.contact_datas.append(contact.createData())
        # mu = 0: the 3×3 contact Delassus matrix is full rank, one exact Cholesky solve.
        self.prox_settings = pin.ProximalSettings(1e-12, 0.0, 1)
        pin.initConstraintDynamics(self.model, self.data, self.contact_models, self.contact_datas)

        self.spring_stiffness: float = float(robot.limits.spring_stiffness)
        self.spring_damping: float = float(robot.foot.spring_damping)
        self.gravity: float = float(robot.gravity)

    # ------------------------------------------------------------------ coordinates
    def q_from(
        self,
        position: ArrayLike,
        quat_wxyz: ArrayLike,
        wheel_angles: ArrayLike,
        foot_deflection: float,
    ) -> FloatArray:
        """Pinocchio configuration (nq,) from position (world, m), torso quaternion (w, x, y, z;
        normalized here), wheel angles θ₁..₃ (rad) and foot deflection ℓ (m)."""
        p = _vector(position, 3, "position", "RobotModel.q_from")
        quat = _vector(quat_wxyz, 4, "quat_wxyz", "RobotModel.q_from")
        theta = _vector(wheel_angles, 3, "wheel_angles", "RobotModel.q_from")
        norm = float(np.linalg.norm(quat))
        if not norm > 1e-9:
            raise ModelError(f"RobotModel.q_from: quat_wxyz {quat} has zero norm")
        q = np.empty(self.nq)
        q[layout.Q_POS] = p
        q[layout.Q_QUAT] = quat_wxyz_to_xyzw(quat / norm)
        q[self.foot_q] = float(foot_deflection)
        q[self.wheel_q] = np.cos(theta)
        q[self.wheel_q + 1] = np.sin(theta)
        return q

    def v_from(
        self,
        velocity_body: ArrayLike,
        angular_velocity_body: ArrayLike,
        wheel_speeds: ArrayLike,
        foot_velocity: float,
    ) -> FloatArray:
        """Pinocchio velocity (nv,) from the torso linear velocity (body frame, m/s), angular
        velocity (body frame, rad/s), wheel rates θ̇₁..₃ (rad/s) and ℓ̇ (m/s)."""
        v = np.empty(self.nv)
        v[layout.V_LIN] = _vector(velocity_body, 3, "velocity_body", "RobotModel.v_from")
        v[layout.V_OMEGA] = _vector(angular_velocity_body, 3, "angular_velocity_body", "RobotModel.v_from")
        v[self.wheel_v] = _vector(wheel_speeds, 3, "wheel_speeds", "RobotModel.v_from")
        v[self.foot_v] = float(foot_velocity)
        return v

    def check_qv(self, q: ArrayLike, v: ArrayLike, where: str) -> tuple[FloatArray, FloatArray]:
        """``(q, v)`` as float arrays of shapes (nq,), (nv,); :class:`ModelError` otherwise."""
        return _vector(q, self.nq, "q", where), _vector(v, self.nv, "v", where)

    def rotation(self, q: FloatArray) -> FloatArray:
        """R(q) (3×3): torso orientation, body → world."""
        return pin.Quaternion(q[layout.Q_QUAT]).toRotationMatrix()

    def split(self, q: FloatArray, v: FloatArray) -> StateParts:
        """Named physical quantities of ``(q, v)``: ``position`` (world, m), ``quat_wxyz``,
        ``velocity_world`` = R v_lin (m/s), ``velocity_body``, ``angular_velocity_body`` (rad/s),
        ``wheel_angles`` (rad, in (−π, π]), ``wheel_speeds`` (rad/s), ``foot_deflection`` ℓ (m),
        ``foot_velocity`` ℓ̇ (m/s)."""
        q, v = self.check_qv(q, v, "RobotModel.split")
        rot = self.rotation(q)
        return StateParts(
            position=q[layout.Q_POS].copy(),
            quat_wxyz=quat_xyzw_to_wxyz(q[layout.Q_QUAT]),
            velocity_world=rot @ v[layout.V_LIN],
            velocity_body=v[layout.V_LIN].copy(),
            angular_velocity_body=v[layout.V_OMEGA].copy(),
            wheel_angles=np.arctan2(q[self.wheel_q + 1], q[self.wheel_q]),
            wheel_speeds=v[self.wheel_v].copy(),
            foot_deflection=float(q[self.foot_q]),
            foot_velocity=float(v[self.foot_v]),
        )

    def generalized_force(self, q: FloatArray, v: FloatArray, u: FloatArray, foot_force_n: float) -> FloatArray:
        """τ(q, v, u, f) (nv,): wheel torques ``u`` (N·m), spring −k ℓ, damper −b ℓ̇ and cable force
        ``f`` (N) on the foot; zero on the free-flyer."""
        tau = np.zeros(self.nv)
        tau[self.wheel_v] = u
        tau[self.foot_v] = (
            -self.spring_stiffness * q[self.foot_q] - self.spring_damping * v[self.foot_v] + float(foot_force_n)
        )
        return tau

    # ------------------------------------------------------------------ foot kinematics
    def foot_contact_position(self, q: FloatArray) -> FloatArray:
        """World position (m) of the foot contact point (bottom of the foot sphere)."""
        q = _vector(q, self.nq, "q", "RobotModel.foot_contact_position")
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, self.foot_frame_id).translation.copy()

    def foot_contact_velocity(self, q: FloatArray, v: FloatArray) -> FloatArray:
        """World velocity (m/s) of the foot contact point (the frame origin's velocity,
        ``LOCAL_WORLD_ALIGNED``)."""
        q, v = self.check_qv(q, v, "RobotModel.foot_contact_velocity")
        pin.forwardKinematics(self.model, self.data, q, v)
        return pin.getFrameVelocity(
            self.model, self.data, self.foot_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        ).linear.copy()
