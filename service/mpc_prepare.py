r"""What one MPC update computes from its state and reference before the SQP: the initial state
(Pinocchio q, v and R(q)) from the measured state, with its checks (:func:`initial_state`), and the
references of a constant orientation, kept across updates while it stays the same
(:class:`ConstantOrientation`).

The initial state. A state whose fields have their usual form (float arrays or sequences of the
right sizes, real scalars: the wire ``State`` and the benchmark's plant state) is read once into
Python floats (:func:`state_floats`, also what the schedule is built from) and converted in floats
(:func:`pinocchio_state`): the arithmetic of the array path, in the same order, so the same bits
(tested). Any other form, and any non-finite or zero-quaternion state, goes through the array path
(:func:`checked_initial_state`), which raises :class:`MpcError` naming the field.

Constant orientations. A hold or a setpoint samples the same unit orientation q̄ at every knot, so
its knots' orientations (N+1, 4), body rates ω_ref = 0 and chart bases (``"per_node"``: q̄ at every
knot, no chart change) depend only on q̄ and N. They are computed once per (q̄, N) and shared, read-only, by the updates
that sample that q̄ (a new setpoint or a new horizon computes them again).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from service.config import ScheduleConfig
from service.errors import ServiceError
from service.model import RobotModel
from service.schedule import Schedule, StateLike, build_schedule, schedule_from_floats

#: The measured state's fields the MPC reads, in the order their checks run.
STATE_FIELDS = (
    "t",
    "position",
    "quat_wxyz",
    "velocity",
    "angular_velocity_body",
    "wheel_angles",
    "wheel_speeds",
    "foot_deflection",
    "foot_velocity",
)


class MpcError(ServiceError, ValueError):
    """An invalid input to the MPC (a non-finite state); the message names the field."""


class ConstantOrientation:
    """The knots' orientations (N+1, 4; q̄ normalized) and body rates (N+1, 3; zero) of a reference
    whose sampled orientation is the same q̄ (w, x, y, z) at every knot, cached for the last
    (q̄, N); the arrays are read-only (shared between updates)."""

    def __init__(self) -> None:
        self._key: tuple[bytes, int] | None = None
        self._quats = np.empty((0, 4))
        self._rates = np.empty((0, 3))
        self._sampled: tuple[bytes, int] | None = None  # the last constant samples' bytes and knots
        #: how often the arrays were computed (a new q̄ or N)
        self.computed = 0

    def arrays(self, quat_wxyz: np.ndarray, knots: int) -> tuple[np.ndarray, np.ndarray]:
        """``(quats (knots, 4), rates (knots, 3))`` for the constant orientation ``quat_wxyz`` (4,)."""
        key = (quat_wxyz.tobytes(), knots)
        if key != self._key:
            quats = (quat_wxyz / np.linalg.norm(quat_wxyz))[None].repeat(knots, axis=0)
            rates = np.zeros((knots, 3))
            quats.flags.writeable = False
            rates.flags.writeable = False
            self._key, self._quats, self._rates = key, quats, rates
            self._sampled = None
            self.computed += 1
        return self._quats, self._rates

    def of_samples(self, quats_wxyz: np.ndarray, knots: int) -> tuple[np.ndarray, np.ndarray] | None:
        """:meth:`arrays` of sampled orientations (rows (w, x, y, z)) if they are all the same, else
        None. Samples with the bytes of the last constant ones (a hold sampled again) return their
        arrays without comparing rows."""
        sampled = (quats_wxyz.tobytes(), knots)
        if sampled != self._sampled:
            if not (quats_wxyz == quats_wxyz[0]).all():
                return None
            self.arrays(quats_wxyz[0], knots)
            self._sampled = sampled
        return self._quats, self._rates


#: The measured state's vector fields the MPC reads and their sizes (the scalars are ``t``,
#: ``foot_deflection`` and ``foot_velocity``).
STATE_VECTORS = (
    ("position", 3),
    ("quat_wxyz", 4),
    ("velocity", 3),
    ("angular_velocity_body", 3),
    ("wheel_angles", 3),
    ("wheel_speeds", 3),
)


_FLOAT64 = np.dtype(np.float64)


def _floats(value: object, size: int) -> list[float] | None:
    """``value`` as ``size`` Python floats if it is a float64 array of shape (size,) or a list/tuple of
    ``size`` reals; None for anything else."""
    if type(value) is np.ndarray:
        return value.tolist() if value.shape == (size,) and value.dtype is _FLOAT64 else None
    if type(value) in (tuple, list) and len(value) == size:  # type: ignore[arg-type]
        try:
            return [float(x) for x in value]  # type: ignore[attr-defined]
        except (TypeError, ValueError):
            return None
    return None


def _scalar(value: object) -> float | None:
    return float(value) if isinstance(value, (float, int)) and not isinstance(value, bool) else None


class StateFloats(NamedTuple):
    """A measured state's fields as Python floats (see :func:`state_floats`)."""

    position: list[float]
    quat_wxyz: list[float]
    velocity: list[float]
    angular_velocity_body: list[float]
    wheel_angles: list[float]
    wheel_speeds: list[float]
    foot_deflection: float
    foot_velocity: float


def state_floats(state: StateLike) -> StateFloats | None:
    """The state's fields as floats when every one has its usual form (float arrays or sequences of the
    sizes in :data:`STATE_VECTORS`, real scalars) and all are finite with a quaternion of norm ≥ 1e-6;
    None otherwise (the caller's checked path then names the bad field)."""
    vectors = []
    total = 0.0
    for name, size in STATE_VECTORS:
        vector = _floats(getattr(state, name), size)
        if vector is None:
            return None
        vectors.append(vector)
        total += sum(vector)
    t, deflection, foot_velocity = _scalar(state.t), _scalar(state.foot_deflection), _scalar(state.foot_velocity)
    if t is None or deflection is None or foot_velocity is None:
        return None
    if not math.isfinite(total + t + deflection + foot_velocity):  # a NaN or ±inf anywhere makes it non-finite
        return None
    position, quat, velocity, rates, angles, speeds = vectors
    w, x, y, z = quat
    if math.sqrt(w * w + x * x + y * y + z * z) < 1e-6:
        return None
    return StateFloats(position, quat, velocity, rates, angles, speeds, deflection, foot_velocity)


def _unit(w: float, x: float, y: float, z: float) -> tuple[float, float, float, float]:
    """``q / |q|`` with ``|q| = sqrt(q · q)`` summed in order (NumPy's 4-element dot)."""
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    return w / norm, x / norm, y / norm, z / norm


def rotation_rows_xyzw(x: float, y: float, z: float, w: float) -> list[list[float]]:
    """R (rows) of a unit quaternion (x, y, z, w), body → world, as Eigen's ``toRotationMatrix``
    evaluates it: with ``t = 2 (x, y, z)``, ``R₀₀ = 1 − (t_y y + t_z z)``, ``R₀₁ = t_y x − t_z w``, …"""
    tx, ty, tz = 2.0 * x, 2.0 * y, 2.0 * z
    twx, twy, twz = tx * w, ty * w, tz * w
    txx, txy, txz = tx * x, ty * x, tz * x
    tyy, tyz, tzz = ty * y, tz * y, tz * z
    return [
        [1.0 - (tyy + tzz), txy - twz, txz + twy],
        [txy + twz, 1.0 - (txx + tzz), tyz - twx],
        [txz - twy, tyz + twx, 1.0 - (txx + tyy)],
    ]


def pinocchio_state(rm: RobotModel, s: StateFloats) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pinocchio ``(q, v)`` and R(q) (3, 3) of a checked state, in floats: the arithmetic of
    ``RobotModel.q_from`` (the quaternion normalized twice, as ``Mpc.initial_state`` and ``q_from``
    each do), ``R(q)ᵀ v_world`` and ``RobotModel.v_from``."""
    w, x, y, z = _unit(*s.quat_wxyz)
    w, x, y, z = _unit(w, x, y, z)
    q = [0.0] * rm.nq
    q[0:3] = s.position
    q[3:7] = (x, y, z, w)
    q[rm.foot_q] = s.foot_deflection
    for index, angle in zip(rm.wheel_q.tolist(), s.wheel_angles, strict=True):
        q[index] = math.cos(angle)
        q[index + 1] = math.sin(angle)
    rows = rotation_rows_xyzw(x, y, z, w)
    vx, vy, vz = s.velocity
    r0, r1, r2 = rows
    v = [0.0] * rm.nv
    v[0:3] = [r0[j] * vx + r1[j] * vy + r2[j] * vz for j in range(3)]
    v[3:6] = s.angular_velocity_body
    for index, speed in zip(rm.wheel_v.tolist(), s.wheel_speeds, strict=True):
        v[index] = speed
    v[rm.foot_v] = s.foot_velocity
    return np.array(q), np.array(v), np.array(rows)


def checked_initial_state(rm: RobotModel, state: StateLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`initial_state` for any state (fields of any array-like form), in arrays; the reference of
    its float path. Raises :class:`MpcError` naming the first non-finite field or a zero quaternion."""
    values = [np.asarray(getattr(state, name), dtype=float) for name in STATE_FIELDS]
    flat = np.concatenate([value.ravel() for value in values])
    if not np.isfinite(flat).all():
        for name, value in zip(STATE_FIELDS, values, strict=True):  # name the first bad field
            if not np.all(np.isfinite(value)):
                raise MpcError(f"Mpc.update: state.{name} = {value.tolist()} is not finite")
    _, position, quat, velocity, omega, wheel_angles, wheel_speeds, deflection, foot_velocity = values
    norm = math.sqrt(float(quat @ quat)) if quat.shape == (4,) else float(np.linalg.norm(quat))
    if norm < 1e-6:
        raise MpcError(f"Mpc.update: state.quat_wxyz = {quat.tolist()} has zero norm")
    q = rm.q_from(position, quat / norm, wheel_angles, float(deflection))
    rot = rm.rotation(q)
    v = rm.v_from(rot.T @ velocity, omega, wheel_speeds, float(foot_velocity))
    return q, v, rot


def initial_state(rm: RobotModel, state: StateLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pinocchio ``(q, v)`` of a measured state (the world velocity rotated into the body frame,
    ``v_body = R(q)ᵀ v``) and R(q) (3, 3). A state in its usual form (:func:`state_floats`) takes
    the float path (:func:`pinocchio_state`); any other goes through :func:`checked_initial_state`,
    which raises :class:`MpcError` for a non-finite field or a zero quaternion."""
    floats = state_floats(state)
    if floats is None:
        return checked_initial_state(rm, state)
    return pinocchio_state(rm, floats)


def initial_state_and_schedule(
    rm: RobotModel, cfg: ScheduleConfig, state: StateLike, horizon: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[float], Schedule]:
    """:func:`initial_state` ``(q, v, R(q))``, the wheel speeds (rad/s) and the schedule
    (:func:`service.schedule.build_schedule`) of one update, from one reading of the state's
    fields; raises :class:`MpcError` (an invalid state) before anything is built from it."""
    floats = state_floats(state)
    if floats is None:  # an unusual form, or invalid (raises MpcError naming the field)
        q, v, rot = checked_initial_state(rm, state)
        return q, v, rot, v[rm.wheel_v].tolist(), build_schedule(state, rm.robot, cfg, horizon)
    q, v, rot = pinocchio_state(rm, floats)
    sched = schedule_from_floats(
        float(state.t),
        floats.quat_wxyz,
        floats.position[2],
        floats.velocity,
        floats.angular_velocity_body,
        floats.foot_deflection,
        floats.foot_velocity,
        bool(state.contact),
        rm.robot,
        cfg,
        horizon,
    )
    return q, v, rot, floats.wheel_speeds, sched
