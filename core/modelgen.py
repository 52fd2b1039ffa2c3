"""Generate the URDF (Pinocchio, dashboard) and MJCF (MuJoCo) from one :class:`Robot`.

Both describe the same tree:

- ``torso``: the floating base (URDF: Pinocchio's free-flyer root; MJCF: a free
  joint), mass and inertia about the torso origin;
- ``wheel_1..3``: revolute joints about each wheel's spin axis, placed at the
  wheel centre; the wheel frame is the minimal rotation taking torso ``z`` onto
  the spin axis, so the joint axis is the local ``z`` in both files;
- ``foot``: a prismatic joint along torso ``z`` at ``rest_offset_z``; the
  coordinate is the deflection ℓ (compression positive, foot moving up), range
  ``travel``; a contact sphere at the foot origin. In the MJCF the joint carries
  the spring (stiffness of the limits profile, rest at ℓ = 0) and its damper,
  and a pull-only ``foot_cable`` motor (force in N along ℓ, ``[0, F_max]``).
  Its range is the hard stop, made as stiff as MuJoCo's constraint solver
  allows at the step size (see :data:`FOOT_LIMIT_SOLIMP` and
  :func:`foot_limit_solref`).

Pure functions of the parameters: strings in, strings out.
"""

from __future__ import annotations

import math

import numpy as np

from core.params import Robot

#: Joint names shared by both models (and by everything indexing joints).
WHEEL_JOINTS = ("wheel_1", "wheel_2", "wheel_3")
FOOT_JOINT = "foot"
TORSO_BODY = "torso"
FOOT_BODY = "foot_link"
FOOT_CONTACT_FRAME = "foot_contact"
WHEEL_MOTORS = ("wheel_1_motor", "wheel_2_motor", "wheel_3_motor")
FOOT_MOTOR = "foot_cable"

#: Impedance of the foot's travel limits (MuJoCo ``solimplimit``: d0, d_width, width, mid, power).
#: Near-rigid (d → 0.999 within 1 mm) so the stop is an inelastic impact, as in the MPC's lift-off map.
FOOT_LIMIT_SOLIMP = (0.99, 0.999, 0.001, 0.5, 2.0)

# Visual-only sizes (no mass): what the dashboard and viewers draw.
_WHEEL_VISUAL_RADIUS = 0.045
_WHEEL_VISUAL_LENGTH = 0.012
_LEG_VISUAL_RADIUS = 0.008


def wheel_frame_rotation(axis: np.ndarray) -> np.ndarray:
    """Minimal rotation R (3×3) with R @ e_z = axis (axis a unit vector)."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    ez = np.array([0.0, 0.0, 1.0])
    c = float(ez @ a)
    v = np.cross(ez, a)
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = v / s
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + s * kx + (1.0 - c) * (kx @ kx)


def foot_limit_solref(timestep: float) -> tuple[float, float]:
    """MuJoCo ``solreflimit`` of the foot's travel limits: time constant 2·dt, critically damped.

    2·dt is the stiffest time constant MuJoCo accepts without clamping. With the
    default (0.02 s) a foot released from full compression overshoots its hard
    stop by ~8 cm at a 1 ms step; with this one the overshoot is bounded by about
    one step of travel at the impact speed (the stop is only seen once crossed).
    """
    return 2.0 * timestep, 1.0


def _rpy(r: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    roll = math.atan2(r[2, 1], r[2, 2])
    pitch = math.asin(max(-1.0, min(1.0, -r[2, 0])))
    yaw = math.atan2(r[1, 0], r[0, 0])
    return roll, pitch, yaw


def _quat_wxyz(r: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a rotation matrix with w ≥ 0 (axis-angle route)."""
    angle = math.acos(max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0)))
    if angle < 1e-12:
        return 1.0, 0.0, 0.0, 0.0
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2.0 * math.sin(angle))
    s = math.sin(angle / 2.0)
    return math.cos(angle / 2.0), axis[0] * s, axis[1] * s, axis[2] * s


def _f(*xs: float) -> str:
    return " ".join(repr(float(x)) for x in xs)


def _urdf_inertial(mass: float, diag: tuple[float, float, float]) -> str:
    return (
        f'    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="{mass!r}"/>'
        f'<inertia ixx="{diag[0]!r}" ixy="0" ixz="0" iyy="{diag[1]!r}" iyz="0" izz="{diag[2]!r}"/></inertial>\n'
    )


def urdf(robot: Robot) -> str:
    """The URDF text. Load in Pinocchio with ``JointModelFreeFlyer()`` as root."""
    t, w, f = robot.torso, robot.wheels, robot.foot
    leg_len = -f.rest_offset_z - t.collision_half_height
    out = [f'<?xml version="1.0"?>\n<robot name="{robot.robot.id}">\n']
    out.append(f'  <link name="{TORSO_BODY}">\n')
    out.append(_urdf_inertial(t.mass, t.inertia_diag))
    out.append(
        f'    <visual><geometry><cylinder radius="{t.collision_radius!r}" length="{2 * t.collision_half_height!r}"/>'
        '</geometry><material name="torso"><color rgba="0.85 0.45 0.1 1"/></material></visual>\n'
        f'    <collision><geometry><cylinder radius="{t.collision_radius!r}" '
        f'length="{2 * t.collision_half_height!r}"/></geometry></collision>\n  </link>\n'
    )
    for name, pos, axis in zip(WHEEL_JOINTS, w.positions, w.axes, strict=True):
        rpy = _rpy(wheel_frame_rotation(np.asarray(axis)))
        out.append(f'  <link name="{name}_link">\n')
        out.append(_urdf_inertial(w.mass, w.inertia_diag))
        out.append(
            f'    <visual><geometry><cylinder radius="{_WHEEL_VISUAL_RADIUS}" length="{_WHEEL_VISUAL_LENGTH}"/>'
            '</geometry><material name="wheel"><color rgba="0.2 0.2 0.25 1"/></material></visual>\n  </link>\n'
        )
        out.append(
            f'  <joint name="{name}" type="continuous"><parent link="{TORSO_BODY}"/><child link="{name}_link"/>'
            f'<origin xyz="{_f(*pos)}" rpy="{_f(*rpy)}"/><axis xyz="0 0 1"/>'
            f'<limit effort="{robot.limits.wheel_torque_max!r}" velocity="{robot.limits.wheel_speed_max!r}"/></joint>\n'
        )
    out.append(f'  <link name="{FOOT_BODY}">\n')
    out.append(_urdf_inertial(f.mass, f.inertia_diag))
    out.append(
        f'    <visual><origin xyz="0 0 {leg_len / 2!r}"/><geometry><cylinder radius="{_LEG_VISUAL_RADIUS}" '
        f'length="{leg_len!r}"/></geometry><material name="leg"><color rgba="0.7 0.7 0.75 1"/></material></visual>\n'
        f'    <visual><geometry><sphere radius="{f.contact_radius!r}"/></geometry>'
        '<material name="foot"><color rgba="0.1 0.1 0.1 1"/></material></visual>\n'
        f'    <collision><geometry><sphere radius="{f.contact_radius!r}"/></geometry></collision>\n  </link>\n'
    )
    out.append(
        f'  <joint name="{FOOT_JOINT}" type="prismatic"><parent link="{TORSO_BODY}"/><child link="{FOOT_BODY}"/>'
        f'<origin xyz="0 0 {f.rest_offset_z!r}" rpy="0 0 0"/><axis xyz="0 0 1"/>'
        f'<limit lower="{f.travel[0]!r}" upper="{f.travel[1]!r}" effort="{f.cable_force_max!r}" velocity="10"/>'
        "</joint>\n"
    )
    out.append(f'  <link name="{FOOT_CONTACT_FRAME}"/>\n')
    out.append(
        f'  <joint name="{FOOT_CONTACT_FRAME}_joint" type="fixed"><parent link="{FOOT_BODY}"/>'
        f'<child link="{FOOT_CONTACT_FRAME}"/><origin xyz="0 0 {-f.contact_radius!r}" rpy="0 0 0"/></joint>\n'
    )
    out.append("</robot>\n")
    return "".join(out)


def mjcf(robot: Robot, *, timestep: float = 0.001) -> str:
    """The MJCF text: the robot on a ground plane, 1 ms step, motors in N·m / N."""
    t, w, f, lim = robot.torso, robot.wheels, robot.foot, robot.limits
    leg_len = -f.rest_offset_z - t.collision_half_height
    z0 = -f.rest_offset_z + f.contact_radius + 0.2
    out = [
        f'<mujoco model="{robot.robot.id}">\n',
        '  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>\n',
        f'  <option timestep="{timestep!r}" gravity="0 0 {-robot.gravity!r}" integrator="implicitfast"/>\n',
        '  <visual><global offwidth="1280" offheight="720"/></visual>\n',
        "  <asset>\n"
        '    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.27 0.3" rgb2="0.32 0.34 0.37" '
        'width="512" height="512"/>\n'
        '    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>\n'
        "  </asset>\n",
        "  <worldbody>\n",
        '    <light pos="0 0 4" dir="0 0 -1" directional="true"/>\n',
        '    <geom name="floor" type="plane" size="20 20 0.1" material="grid" friction="1.0 0.005 0.0001"/>\n',
        f'    <body name="{TORSO_BODY}" pos="0 0 {z0!r}">\n',
        '      <freejoint name="root"/>\n',
        f'      <inertial pos="0 0 0" mass="{t.mass!r}" diaginertia="{_f(*t.inertia_diag)}"/>\n',
        f'      <geom name="torso_geom" type="cylinder" size="{t.collision_radius!r} {t.collision_half_height!r}" '
        'rgba="0.85 0.45 0.1 1"/>\n',
        '      <site name="imu" pos="0 0 0"/>\n',
        f'      <site name="mocap_marker" pos="{_f(*robot.sensors.mocap_marker_offset)}" size="0.01"/>\n',
    ]
    for name, pos, axis in zip(WHEEL_JOINTS, w.positions, w.axes, strict=True):
        q = _quat_wxyz(wheel_frame_rotation(np.asarray(axis)))
        out.append(
            f'      <body name="{name}_link" pos="{_f(*pos)}" quat="{_f(*q)}">\n'
            f'        <joint name="{name}" type="hinge" axis="0 0 1"/>\n'
            f'        <inertial pos="0 0 0" mass="{w.mass!r}" diaginertia="{_f(*w.inertia_diag)}"/>\n'
            f'        <geom type="cylinder" size="{_WHEEL_VISUAL_RADIUS} {_WHEEL_VISUAL_LENGTH / 2}" '
            'contype="0" conaffinity="0" rgba="0.2 0.2 0.25 1"/>\n'
            "      </body>\n"
        )
    out.append(
        f'      <body name="{FOOT_BODY}" pos="0 0 {f.rest_offset_z!r}">\n'
        f'        <joint name="{FOOT_JOINT}" type="slide" axis="0 0 1" range="{_f(*f.travel)}" '
        f'stiffness="{lim.spring_stiffness!r}" springref="0" damping="{f.spring_damping!r}" '
        f'solreflimit="{_f(*foot_limit_solref(timestep))}" solimplimit="{_f(*FOOT_LIMIT_SOLIMP)}"/>\n'
        f'        <inertial pos="0 0 0" mass="{f.mass!r}" diaginertia="{_f(*f.inertia_diag)}"/>\n'
        f'        <geom type="capsule" fromto="0 0 0 0 0 {leg_len!r}" size="{_LEG_VISUAL_RADIUS}" '
        'contype="0" conaffinity="0" rgba="0.7 0.7 0.75 1"/>\n'
        f'        <geom name="foot_geom" type="sphere" size="{f.contact_radius!r}" rgba="0.1 0.1 0.1 1" '
        'condim="3" friction="1.0 0.005 0.0001"/>\n'
        f'        <site name="{FOOT_CONTACT_FRAME}" pos="0 0 {-f.contact_radius!r}" size="0.005"/>\n'
        "      </body>\n"
        "    </body>\n"
        "  </worldbody>\n"
        "  <actuator>\n"
    )
    for name, motor in zip(WHEEL_JOINTS, WHEEL_MOTORS, strict=True):
        out.append(
            f'    <motor name="{motor}" joint="{name}" gear="1" ctrlrange="{-lim.wheel_torque_max!r} '
            f'{lim.wheel_torque_max!r}"/>\n'
        )
    out.append(f'    <motor name="{FOOT_MOTOR}" joint="{FOOT_JOINT}" gear="1" ctrlrange="0 {f.cable_force_max!r}"/>\n')
    out.append("  </actuator>\n")
    out.append(
        "  <sensor>\n"
        '    <framequat name="imu_quat" objtype="site" objname="imu"/>\n'
        '    <gyro name="imu_gyro" site="imu"/>\n'
        '    <accelerometer name="imu_accel" site="imu"/>\n'
        '    <framepos name="mocap_pos" objtype="site" objname="mocap_marker"/>\n'
        "  </sensor>\n"
    )
    out.append("</mujoco>\n")
    return "".join(out)
