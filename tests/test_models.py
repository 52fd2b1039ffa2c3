"""The generated URDF (Pinocchio) and MJCF (MuJoCo) describe the same robot as robot.toml.

Kinematics and inertias are compared body by body in the torso frame, then the
whole dynamics: mass matrix and bias forces for random states, after mapping
Pinocchio's coordinates onto MuJoCo's. Each comparison is shown to catch a
change made in only one of the models. The MuJoCo spring, hard stop and pull-only
cable motor are checked against their closed-form behaviour.
"""

from __future__ import annotations

import copy
import math
from typing import NamedTuple

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from core import modelgen
from core.params import Robot, load_robot

#: Agreement required between the two models' numbers (they are the same floats written twice).
TOL_MODEL = 1e-9
#: Agreement required of the mass matrix and bias forces (the brief's 1e-8).
TOL_DYNAMICS = 1e-8


class BodyInertia(NamedTuple):
    """A body's mass, centre of mass and 3×3 inertia about it, all in the torso frame."""

    mass: float
    com: np.ndarray
    inertia: np.ndarray


class JointFrame(NamedTuple):
    """A joint's placement in the torso frame and its axis (torso frame)."""

    translation: np.ndarray
    rotation: np.ndarray
    axis: np.ndarray
    kind: str


# --------------------------------------------------------------------------- extraction


def pin_from_text(urdf_text: str) -> pin.Model:
    return pin.buildModelFromXML(urdf_text, pin.JointModelFreeFlyer())


def mj_from_text(mjcf_text: str) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(mjcf_text)


def pin_body_name(model: pin.Model, joint_id: int) -> str:
    """Name of the link carried by a joint (its first BODY frame)."""
    for frame in model.frames:
        if frame.parentJoint == joint_id and frame.type == pin.FrameType.BODY:
            return str(frame.name)
    raise AssertionError(f"joint {model.names[joint_id]} carries no body")


def pin_bodies(model: pin.Model) -> dict[str, BodyInertia]:
    """Inertia of each moving body, in the torso frame (every joint's parent is the root joint)."""
    root = model.getJointId("root_joint")
    out = {}
    for jid in range(1, model.njoints):
        assert jid == root or model.parents[jid] == root, "the tree is the torso plus its children"
        placement = model.jointPlacements[jid] if jid != root else pin.SE3.Identity()
        rot = placement.rotation
        y = model.inertias[jid]
        out[pin_body_name(model, jid)] = BodyInertia(
            float(y.mass), placement.translation + rot @ y.lever, rot @ y.inertia @ rot.T
        )
    return out


def _quat_matrix(quat_wxyz: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat_wxyz, dtype=float))
    return mat.reshape(3, 3)


def mj_bodies(model: mujoco.MjModel) -> dict[str, BodyInertia]:
    """Inertia of each moving body, in the torso frame (the torso's children hang off it directly)."""
    torso = model.body(modelgen.TORSO_BODY).id
    out = {}
    for bid in range(1, model.nbody):
        assert bid == torso or model.body_parentid[bid] == torso, "the tree is the torso plus its children"
        rot_body = np.eye(3) if bid == torso else _quat_matrix(model.body_quat[bid])
        pos_body = np.zeros(3) if bid == torso else model.body_pos[bid]
        rot = rot_body @ _quat_matrix(model.body_iquat[bid])
        out[model.body(bid).name] = BodyInertia(
            float(model.body_mass[bid]),
            pos_body + rot_body @ model.body_ipos[bid],
            rot @ np.diag(model.body_inertia[bid]) @ rot.T,
        )
    return out


def pin_joints(model: pin.Model) -> dict[str, JointFrame]:
    """Placement and axis (torso frame) of every joint below the root."""
    data = model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))
    out = {}
    for jid in range(2, model.njoints):
        placement = model.jointPlacements[jid]
        subspace = np.asarray(data.joints[jid].S).reshape(6)  # [linear; angular] in the joint frame
        kind = "slide" if np.linalg.norm(subspace[:3]) > 0.5 else "hinge"
        local_axis = subspace[:3] if kind == "slide" else subspace[3:]
        out[str(model.names[jid])] = JointFrame(
            placement.translation.copy(), placement.rotation.copy(), placement.rotation @ local_axis, kind
        )
    return out


def mj_joints(model: mujoco.MjModel) -> dict[str, JointFrame]:
    """Placement (of the joint's body) and axis (torso frame) of every joint below the free joint."""
    kinds = {mujoco.mjtJoint.mjJNT_HINGE: "hinge", mujoco.mjtJoint.mjJNT_SLIDE: "slide"}
    out = {}
    for jid in range(model.njnt):
        jtype = mujoco.mjtJoint(model.jnt_type[jid])
        if jtype == mujoco.mjtJoint.mjJNT_FREE:
            continue
        bid = model.jnt_bodyid[jid]
        assert np.allclose(model.jnt_pos[jid], 0.0), "joints sit at their body's origin"
        rot = _quat_matrix(model.body_quat[bid])
        out[model.joint(jid).name] = JointFrame(
            model.body_pos[bid].copy(), rot, rot @ model.jnt_axis[jid], kinds[jtype]
        )
    return out


def model_mismatches(pin_model: pin.Model, mj_model: mujoco.MjModel, tol: float = TOL_MODEL) -> list[str]:
    """Every difference between the two models' bodies and joints (empty when they agree)."""
    problems = []
    total_pin, total_mj = pin.computeTotalMass(pin_model), float(np.sum(mj_model.body_mass))
    if abs(total_pin - total_mj) > tol:
        problems.append(f"total mass: pinocchio {total_pin} vs mujoco {total_mj}")
    pb, mb = pin_bodies(pin_model), mj_bodies(mj_model)
    if set(pb) != set(mb):
        problems.append(f"bodies: pinocchio {sorted(pb)} vs mujoco {sorted(mb)}")
    for name in sorted(set(pb) & set(mb)):
        a, b = pb[name], mb[name]
        if abs(a.mass - b.mass) > tol:
            problems.append(f"{name}: mass {a.mass} vs {b.mass}")
        if np.max(np.abs(a.com - b.com)) > tol:
            problems.append(f"{name}: centre of mass {a.com} vs {b.com}")
        if np.max(np.abs(a.inertia - b.inertia)) > tol:
            problems.append(f"{name}: inertia differs by {np.max(np.abs(a.inertia - b.inertia)):.3g}")
    pj, mjj = pin_joints(pin_model), mj_joints(mj_model)
    if set(pj) != set(mjj):
        problems.append(f"joints: pinocchio {sorted(pj)} vs mujoco {sorted(mjj)}")
    for name in sorted(set(pj) & set(mjj)):
        ja, jb = pj[name], mjj[name]
        if ja.kind != jb.kind:
            problems.append(f"{name}: joint type {ja.kind} vs {jb.kind}")
        if np.max(np.abs(ja.translation - jb.translation)) > tol:
            problems.append(f"{name}: placement {ja.translation} vs {jb.translation}")
        if np.max(np.abs(ja.rotation - jb.rotation)) > tol:
            problems.append(f"{name}: frame rotation differs by {np.max(np.abs(ja.rotation - jb.rotation)):.3g}")
        if np.max(np.abs(ja.axis - jb.axis)) > tol:
            problems.append(f"{name}: axis {ja.axis} vs {jb.axis}")
    return problems


# --------------------------------------------------------------------------- dynamics


class DynamicsError(NamedTuple):
    mass_matrix: float
    bias: float


def random_state(model: pin.Model, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """Pinocchio (q, v) far above the ground, and the joint angles by name."""
    q = pin.neutral(model)
    v = np.zeros(model.nv)
    q[:3] = rng.uniform([-5.0, -5.0, 5.0], [5.0, 5.0, 10.0])
    quat = rng.normal(size=4)
    q[3:7] = quat / np.linalg.norm(quat)  # x, y, z, w
    v[:3] = rng.normal(0.0, 2.0, 3)
    v[3:6] = rng.normal(0.0, 5.0, 3)
    angles = {}
    for jid in range(2, model.njoints):
        name, iq, iv = str(model.names[jid]), model.idx_qs[jid], model.idx_vs[jid]
        if name == modelgen.FOOT_JOINT:
            angles[name] = float(rng.uniform(0.001, 0.099))
            q[iq] = angles[name]
            v[iv] = rng.normal(0.0, 1.0)
        else:
            angles[name] = float(rng.uniform(-math.pi, math.pi))
            q[iq : iq + 2] = math.cos(angles[name]), math.sin(angles[name])  # continuous joint: (cos, sin)
            v[iv] = rng.normal(0.0, 100.0)
    return q, v, angles


def dynamics_error(
    pin_model: pin.Model, mj_model: mujoco.MjModel, rng: np.random.Generator, n_states: int
) -> DynamicsError:
    """Largest |M_pin − Tᵀ M_mj T| and |nle_pin − Tᵀ (b_mj + M_mj Ṫ v)| over random states.

    v_mj = T v_pin, T = blockdiag(R, I₃, P): MuJoCo's free-joint linear velocity is
    in the world frame, Pinocchio's in the body frame; P matches joints by name.
    Differentiating, a_mj = T a_pin + Ṫ v_pin with Ṫ v_pin = [R (ω × v_body), 0, …];
    substituting into M_mj a_mj + b_mj = τ_mj and projecting with Tᵀ (τ_pin = Tᵀ τ_mj,
    power is invariant) gives M_pin = Tᵀ M_mj T and nle_pin = Tᵀ (b_mj + M_mj Ṫ v_pin).
    """
    mj = copy.copy(mj_model)
    mj.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    data_mj = mujoco.MjData(mj)
    data_pin = pin_model.createData()
    torso = mj.body(modelgen.TORSO_BODY).id
    free = next(j for j in range(mj.njnt) if mj.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE)
    fq, fv = mj.jnt_qposadr[free], mj.jnt_dofadr[free]
    worst_m = worst_b = 0.0
    mass_mj = np.zeros((mj.nv, mj.nv))
    for _ in range(n_states):
        q, v, angles = random_state(pin_model, rng)
        data_mj.qpos[fq : fq + 3] = q[:3]
        data_mj.qpos[fq + 3 : fq + 7] = q[6], q[3], q[4], q[5]
        t = np.zeros((mj.nv, pin_model.nv))
        t[fv + 3 : fv + 6, 3:6] = np.eye(3)
        for name, angle in angles.items():
            jid_pin, jid_mj = pin_model.getJointId(name), mj.joint(name).id
            data_mj.qpos[mj.jnt_qposadr[jid_mj]] = angle
            t[mj.jnt_dofadr[jid_mj], pin_model.idx_vs[jid_pin]] = 1.0
        mujoco.mj_kinematics(mj, data_mj)
        rot = data_mj.xmat[torso].reshape(3, 3)
        t[fv : fv + 3, 0:3] = rot
        data_mj.qvel[:] = t @ v
        mujoco.mj_forward(mj, data_mj)
        mujoco.mj_fullM(mj, data_mj, mass_mj)
        t_dot_v = np.zeros(mj.nv)
        t_dot_v[fv : fv + 3] = rot @ np.cross(v[3:6], v[:3])
        mass_expected = t.T @ mass_mj @ t
        bias_expected = t.T @ (data_mj.qfrc_bias + mass_mj @ t_dot_v)
        mass_pin = pin.crba(pin_model, data_pin, q)
        mass_pin = np.triu(mass_pin) + np.triu(mass_pin, 1).T  # crba fills the upper triangle
        bias_pin = pin.nonLinearEffects(pin_model, data_pin, q, v)
        worst_m = max(worst_m, float(np.max(np.abs(mass_pin - mass_expected))))
        worst_b = max(worst_b, float(np.max(np.abs(bias_pin - bias_expected))))
    return DynamicsError(worst_m, worst_b)


# --------------------------------------------------------------------------- the models agree


def test_both_texts_parse(pin_model, mj_model) -> None:
    assert pin_model.model.nq == 14 and pin_model.model.nv == 10  # free flyer 7/6, 3 wheels (cos, sin), foot
    assert mj_model.nq == 11 and mj_model.nv == 10


def test_total_mass(robot: Robot, pin_model, mj_model) -> None:
    assert robot.total_mass == pytest.approx(5.91, abs=1e-12)
    assert pin.computeTotalMass(pin_model.model) == pytest.approx(robot.total_mass, abs=1e-12)
    assert float(np.sum(mj_model.body_mass)) == pytest.approx(robot.total_mass, abs=1e-12)


def test_bodies_and_joints_agree(pin_model, mj_model) -> None:
    assert model_mismatches(pin_model.model, mj_model) == []


def test_bodies_match_params(robot: Robot, pin_model) -> None:
    bodies = pin_bodies(pin_model.model)
    torso = bodies[modelgen.TORSO_BODY]
    assert torso.mass == robot.torso.mass
    np.testing.assert_allclose(torso.com, 0.0, atol=TOL_MODEL)
    np.testing.assert_allclose(torso.inertia, np.diag(robot.torso.inertia_diag), atol=TOL_MODEL)
    foot = bodies[modelgen.FOOT_BODY]
    assert foot.mass == robot.foot.mass
    np.testing.assert_allclose(foot.com, [0.0, 0.0, robot.foot.rest_offset_z], atol=TOL_MODEL)
    np.testing.assert_allclose(foot.inertia, np.diag(robot.foot.inertia_diag), atol=TOL_MODEL)
    for name, pos, axis in zip(modelgen.WHEEL_JOINTS, robot.wheels.positions, robot.wheels.axes, strict=True):
        wheel = bodies[f"{name}_link"]
        a = np.asarray(axis)
        ixx, _, izz = robot.wheels.inertia_diag  # symmetric wheel: ixx = iyy
        assert wheel.mass == robot.wheels.mass
        np.testing.assert_allclose(wheel.com, pos, atol=TOL_MODEL)
        np.testing.assert_allclose(wheel.inertia, ixx * np.eye(3) + (izz - ixx) * np.outer(a, a), atol=TOL_MODEL)


def test_joints_match_params(robot: Robot, pin_model, mj_model) -> None:
    for joints in (pin_joints(pin_model.model), mj_joints(mj_model)):
        for name, pos, axis in zip(modelgen.WHEEL_JOINTS, robot.wheels.positions, robot.wheels.axes, strict=True):
            assert joints[name].kind == "hinge"
            np.testing.assert_allclose(joints[name].translation, pos, atol=TOL_MODEL)
            np.testing.assert_allclose(joints[name].axis, axis, atol=TOL_MODEL)
            np.testing.assert_allclose(joints[name].rotation @ [0.0, 0.0, 1.0], axis, atol=TOL_MODEL)
        foot = joints[modelgen.FOOT_JOINT]
        assert foot.kind == "slide"
        np.testing.assert_allclose(foot.translation, [0.0, 0.0, robot.foot.rest_offset_z], atol=TOL_MODEL)
        np.testing.assert_allclose(foot.axis, [0.0, 0.0, 1.0], atol=TOL_MODEL)
    # The wheel axes, columns of axes_matrix, are the orthogonal triad of the data sheet.
    np.testing.assert_allclose(robot.wheels.axes_matrix.T @ robot.wheels.axes_matrix, np.eye(3), atol=1.5e-3)


def test_mass_matrix_and_bias_agree_for_random_states(pin_model, mj_model) -> None:
    err = dynamics_error(pin_model.model, mj_model, np.random.default_rng(20230529), n_states=100)
    assert err.mass_matrix < TOL_DYNAMICS, err
    assert err.bias < TOL_DYNAMICS, err


def test_coordinate_map_is_not_trivial(pin_model, mj_model) -> None:
    """Dropping the Ṫ term or the body→world rotation breaks the agreement: both are needed."""
    model = pin_model.model
    mj = copy.copy(mj_model)
    data_mj, data_pin = mujoco.MjData(mj), model.createData()
    q, v, angles = random_state(model, np.random.default_rng(1))
    data_mj.qpos[:3] = q[:3]
    data_mj.qpos[3:7] = q[6], q[3], q[4], q[5]
    for name, angle in angles.items():
        data_mj.qpos[mj.jnt_qposadr[mj.joint(name).id]] = angle
    data_mj.qvel[:3] = v[:3]  # body-frame velocity given as if it were world-frame
    data_mj.qvel[3:6] = v[3:6]
    for name in angles:
        data_mj.qvel[mj.jnt_dofadr[mj.joint(name).id]] = v[model.idx_vs[model.getJointId(name)]]
    mujoco.mj_forward(mj, data_mj)
    bias_pin = pin.nonLinearEffects(model, data_pin, q, v)
    perm = [mj.jnt_dofadr[mj.joint(str(model.names[j])).id] for j in range(2, model.njoints)]
    order = list(range(6)) + perm
    assert np.max(np.abs(bias_pin - data_mj.qfrc_bias[order])) > 1e-3


# --------------------------------------------------------------------------- the comparison catches one-sided changes


def _rotated_axes_override(robot: Robot, angle: float) -> str:
    """``wheels.axes=…`` with the whole triad rotated about torso z (still a valid orthogonal triad)."""
    c, s = math.cos(angle), math.sin(angle)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    rows = [", ".join(repr(float(x)) for x in rz @ np.asarray(a)) for a in robot.wheels.axes]
    return "wheels.axes=[" + ", ".join(f"[{r}]" for r in rows) + "]"


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        ("wheels.mass=0.33", "wheel_1_link: mass"),
        ("torso.mass=4.56", "torso: mass"),
        ("wheels.inertia_diag=[0.00056, 0.00056, 0.00112]", "wheel_2_link: inertia"),
        ("torso.inertia_diag=[0.04131, 0.04094, 0.02210]", "torso: inertia"),
        ("foot.rest_offset_z=-0.359", "foot: placement"),
        ("axes", "wheel_3: axis"),
    ],
)
def test_comparison_catches_a_change_in_one_model(robot: Robot, pin_model, override: str, expected: str) -> None:
    text = _rotated_axes_override(robot, 0.01) if override == "axes" else override
    changed = load_robot("sim", overrides=(text,))
    mj_changed = mj_from_text(modelgen.mjcf(changed))
    problems = model_mismatches(pin_model.model, mj_changed)
    assert any(p.startswith(expected) for p in problems), problems
    err = dynamics_error(pin_model.model, mj_changed, np.random.default_rng(7), n_states=5)
    assert max(err) > 100 * TOL_DYNAMICS, err


def test_comparison_catches_an_edited_urdf_axis(robot: Robot, mj_model) -> None:
    """A wheel axis changed in the URDF text only (the MJCF untouched)."""
    text = modelgen.urdf(robot)
    start = text.index('<joint name="wheel_2"')
    end = text.index("</joint>", start)
    joint = text[start:end]
    edited = text[:start] + joint.replace('<axis xyz="0 0 1"/>', '<axis xyz="0 0.01 0.99995"/>') + text[end:]
    assert edited != text
    problems = model_mismatches(pin_from_text(edited), mj_model)
    assert any(p.startswith("wheel_2: axis") for p in problems), problems
    err = dynamics_error(pin_from_text(edited), mj_model, np.random.default_rng(8), n_states=5)
    assert err.mass_matrix > 100 * TOL_DYNAMICS, err


# --------------------------------------------------------------------------- MJCF contents


def test_mjcf_options_floor_and_actuators(robot: Robot, robot_hw: Robot, mj_model) -> None:
    assert mj_model.opt.timestep == 0.001
    np.testing.assert_allclose(mj_model.opt.gravity, [0.0, 0.0, -robot.gravity])
    floor = mj_model.geom("floor")
    assert floor.type[0] == mujoco.mjtGeom.mjGEOM_PLANE and floor.bodyid[0] == 0
    for r, mj in ((robot, mj_model), (robot_hw, mj_from_text(modelgen.mjcf(robot_hw)))):
        names = [mj.actuator(i).name for i in range(mj.nu)]
        assert names == [*modelgen.WHEEL_MOTORS, modelgen.FOOT_MOTOR]
        for motor, joint in zip(names, [*modelgen.WHEEL_JOINTS, modelgen.FOOT_JOINT], strict=True):
            act = mj.actuator(motor)
            assert act.trntype[0] == mujoco.mjtTrn.mjTRN_JOINT and act.trnid[0] == mj.joint(joint).id
            assert act.gear[0] == 1.0 and act.ctrllimited[0] == 1
        wheel_range = [-r.limits.wheel_torque_max, r.limits.wheel_torque_max]
        for motor in modelgen.WHEEL_MOTORS:
            np.testing.assert_array_equal(mj.actuator(motor).ctrlrange, wheel_range)
        np.testing.assert_array_equal(mj.actuator(modelgen.FOOT_MOTOR).ctrlrange, [0.0, r.foot.cable_force_max])
        foot = mj.joint(modelgen.FOOT_JOINT)
        np.testing.assert_array_equal(foot.range, robot.foot.travel)
        assert foot.stiffness[0] == r.limits.spring_stiffness
    assert robot.limits.wheel_torque_max == 15.0 and robot_hw.limits.wheel_torque_max == 1.5
    assert robot.foot.cable_force_max == pytest.approx(480.0)


# --------------------------------------------------------------------------- spring, hard stop, cable


class FootRun(NamedTuple):
    foot: np.ndarray  # ℓ after each step, m
    min_torso_z: float


def run_foot(
    robot: Robot, *, steps: int, deflection: float, cable: float, contact: bool, overrides: tuple[str, ...] = ()
) -> FootRun:
    """Step the MJCF upright from rest with foot deflection ``deflection`` and cable control ``cable``.

    With ``contact`` the foot sphere starts touching the floor; without, the robot
    starts 10 m up with contacts disabled (flight).
    """
    variant = load_robot(robot.profile, overrides=overrides) if overrides else robot
    model = mj_from_text(modelgen.mjcf(variant))
    data = mujoco.MjData(model)
    foot_adr = model.jnt_qposadr[model.joint(modelgen.FOOT_JOINT).id]
    if contact:
        data.qpos[2] = -variant.foot.rest_offset_z - deflection + variant.foot.contact_radius
    else:
        model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
        data.qpos[2] = 10.0
    data.qpos[foot_adr] = deflection
    data.ctrl[model.actuator(modelgen.FOOT_MOTOR).id] = cable
    foot = np.empty(steps)
    min_z = math.inf
    for i in range(steps):
        mujoco.mj_step(model, data)
        foot[i] = data.qpos[foot_adr]
        min_z = min(min_z, float(data.qpos[2]))
    return FootRun(foot, min_z)


def _reduced_mass(robot: Robot) -> float:
    """Mass of the foot–rest-of-robot relative motion in flight."""
    rest = robot.total_mass - robot.foot.mass
    return robot.foot.mass * rest / robot.total_mass


@pytest.mark.parametrize("profile", ["sim", "hardware"])
def test_static_compression_standing(profile: str) -> None:
    """Standing on the foot, ℓ settles to (m_total − m_foot) g / k (damping raised to settle in 3 s)."""
    robot = load_robot(profile)
    expected = (robot.total_mass - robot.foot.mass) * robot.gravity / robot.limits.spring_stiffness
    run = run_foot(robot, steps=3000, deflection=0.0, cable=0.0, contact=True, overrides=("foot.spring_damping=100.0",))
    settled = float(np.mean(run.foot[-500:]))
    assert settled == pytest.approx(expected, rel=0.02)
    assert float(np.ptp(run.foot[-500:])) < 0.01 * expected  # really at rest, not oscillating
    assert run.min_torso_z > 0.3  # still standing


@pytest.mark.parametrize("profile", ["sim", "hardware"])
def test_static_compression_nominal_damping(profile: str) -> None:
    """With the real (light) damping, dropped onto its foot uncompressed, the average ℓ over the
    last 0.5 s of 6 s is also within 2 %."""
    robot = load_robot(profile)
    expected = (robot.total_mass - robot.foot.mass) * robot.gravity / robot.limits.spring_stiffness
    run = run_foot(robot, steps=6000, deflection=0.0, cable=0.0, contact=True)
    assert float(np.mean(run.foot[-500:])) == pytest.approx(expected, rel=0.02)
    assert run.min_torso_z > 0.3


def _flight_impact_speed(robot: Robot, deflection: float) -> float:
    """Speed at which a foot released from rest at ``deflection`` reaches its stop in flight, m/s."""
    return math.sqrt(robot.limits.spring_stiffness / _reduced_mass(robot)) * deflection


@pytest.mark.parametrize("profile", ["sim", "hardware"])
def test_hard_stop_at_lift_off_speed(profile: str) -> None:
    """Released in flight from the standing compression (the foot meets its stop at ~1 m/s, about
    the relative speed at a lift-off): ℓ never goes below −1 mm and returns to 0."""
    robot = load_robot(profile)
    start = (robot.total_mass - robot.foot.mass) * robot.gravity / robot.limits.spring_stiffness
    assert _flight_impact_speed(robot, start) < 1.2
    run = run_foot(robot, steps=1000, deflection=start, cable=0.0, contact=False)
    assert float(np.min(run.foot)) >= -1e-3
    assert abs(float(np.mean(run.foot[-100:]))) < 1e-5


@pytest.mark.parametrize("profile", ["sim", "hardware"])
@pytest.mark.parametrize("fraction", [0.3, 1.0])
def test_hard_stop_overshoot_is_at_most_one_step(profile: str, fraction: float) -> None:
    """Released from a larger compression (full travel: 17.7 m/s sim, 12.9 m/s hardware at the stop),
    the stop is only seen once crossed: the overshoot stays within one 1 ms step of travel at the
    impact speed (plus 0.1 mm of softness), and ℓ returns to 0."""
    robot = load_robot(profile)
    start = fraction * robot.foot.travel[1]
    step_travel = _flight_impact_speed(robot, start) * 0.001
    run = run_foot(robot, steps=1000, deflection=start, cable=0.0, contact=False)
    assert float(np.min(run.foot)) >= -(step_travel + 1e-4)
    assert abs(float(np.mean(run.foot[-100:]))) < 1e-5


@pytest.mark.parametrize("profile", ["sim", "hardware"])
def test_full_cable_force_holds_within_travel(profile: str) -> None:
    """Full cable pull held in flight: ℓ settles at F/k and never exceeds travel max + 1 mm once the
    step response has been damped (raised damping); with the real damping the overshoot into the
    upper stop is bounded by one step of travel at the impact speed."""
    robot = load_robot(profile)
    force = robot.foot.cable_force_max
    travel_max = robot.foot.travel[1]
    damped = run_foot(
        robot, steps=2000, deflection=0.0, cable=force, contact=False, overrides=("foot.spring_damping=100.0",)
    )
    assert float(np.max(damped.foot)) <= travel_max + 1e-3
    assert float(np.mean(damped.foot[-500:])) == pytest.approx(force / robot.limits.spring_stiffness, rel=0.02)
    nominal = run_foot(robot, steps=2000, deflection=0.0, cable=force, contact=False)
    mu, k = _reduced_mass(robot), robot.limits.spring_stiffness
    energy_at_stop = force * travel_max - 0.5 * k * travel_max**2  # J, if the stop is reached at all
    impact_speed = math.sqrt(2.0 * max(energy_at_stop, 0.0) / mu)
    assert float(np.max(nominal.foot)) <= travel_max + impact_speed * 0.001 + 1e-3


@pytest.mark.parametrize("profile", ["sim", "hardware"])
def test_cable_cannot_push(profile: str) -> None:
    """A negative cable command is clamped to 0 (ctrlrange lower bound): ℓ does not go negative."""
    robot = load_robot(profile)
    run = run_foot(robot, steps=500, deflection=0.0, cable=-robot.foot.cable_force_max, contact=False)
    assert float(np.min(run.foot)) >= -1e-6
    assert float(np.max(np.abs(run.foot))) < 1e-6
