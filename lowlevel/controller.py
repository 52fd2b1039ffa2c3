r"""The lowlevel control step: estimate, track the plan (or hold), regulate the foot, limit.

:class:`LowlevelController` is a plain object a backend steps once per loop:
``step(reading, t) → Command``. Per step:

1. check the reading (finite, a usable quaternion); a bad one gives a **zero**
   command (no wheel torque, slack cable) with ``info.fault`` set — never an
   exception;
2. :class:`~lowlevel.estimator.Estimator` update (with the cable force of the
   previous command, which was in effect while the reading was taken);
3. desired attitude: the plan sampled at ``t`` (:class:`~lowlevel.plan_tracker.PlanTracker`,
   slerp / linear / zero-order hold) with its feed-forward; with no plan or a
   stale one, **attitude hold**: upright at the heading latched when the hold
   began, ``q_d = exp(ψ e_z)``, ``ω_d = 0``, no feed-forward;
4. ``τ = sat(−Aᵀ u_body + u_ff)`` with the wheel-speed limit
   (:mod:`lowlevel.attitude`), and the foot cable force (:mod:`lowlevel.foot`).

A flip is the plan's (:mod:`lowlevel.flip_order`): the newest fresh plan names the next
trigger, which the foot fires on this controller's own contact edges (the boosted hop before
the turn); during the plan's turn the tilt limit is measured from the plan's attitude
(:meth:`LowlevelController.reference_quat_wxyz`). The controller keeps no flip timer.

Loop statistics: the periods between the measured times ``t`` passed to
:meth:`step` (s), their p50/p99/max over the last ``stats_window`` periods (ms),
and the count of overruns (a period above ``overrun_factor`` nominal periods).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from core.errors import CoreError
from core.messages import Plan
from core.params import Robot
from core.so3 import quat_from_rpy_wxyz, quat_to_rpy_wxyz
from lowlevel.attitude import AttitudeController
from lowlevel.backends.base import SensorReading
from lowlevel.calibration import Calibration
from lowlevel.config import LowlevelConfig
from lowlevel.estimator import Estimate, Estimator
from lowlevel.flip_order import FlipFollow
from lowlevel.foot import FootController, FootPhase
from lowlevel.plan_tracker import PlanTracker

FloatArray = npt.NDArray[np.float64]
_FLOAT64 = np.dtype(np.float64)
ControlMode = Literal["plan", "hold", "fault"]


@dataclass(frozen=True, slots=True)
class CommandInfo:
    """Why a command is what it is.

    ``mode`` "plan" (tracking), "hold" (no usable plan: upright hold) or "fault"
    (bad input: zero command); ``fault`` the reason, else ``None``; ``plan_age``
    s (τ − plan.t) of the held plan or ``None``; ``saturated`` / ``speed_limited``
    whether the torque or wheel-speed limit acted; ``foot_phase``; ``contact`` the
    estimated contact; ``quat_desired_wxyz`` the attitude asked for.
    """

    mode: ControlMode
    fault: str | None
    plan_age: float | None
    saturated: bool
    speed_limited: bool
    foot_phase: FootPhase
    contact: bool
    quat_desired_wxyz: FloatArray


@dataclass(frozen=True, slots=True)
class Command:
    """Wheel torques ``wheel_torques_nm`` (3, N·m) and cable force ``foot_force_n`` (N, ≥ 0)."""

    wheel_torques_nm: FloatArray
    foot_force_n: float
    info: CommandInfo


@dataclass(frozen=True, slots=True)
class LoopStats:
    """Loop period percentiles (ms) over the window, overrun and cycle counts."""

    period_ms_p50: float
    period_ms_p99: float
    period_ms_max: float
    overruns: int
    cycles: int


def reading_fault(reading: SensorReading, t: float) -> str | None:
    """Why ``reading`` at time ``t`` cannot be used (non-finite, wrong shape, zero quaternion), or ``None``."""
    try:
        if not math.isfinite(float(t)):
            return f"non-finite loop time {t!r}"
        fields: tuple[tuple[str, object, int], ...] = (
            ("quat_wxyz", reading.quat_wxyz, 4),
            ("angular_velocity_body", reading.angular_velocity_body, 3),
            ("wheel_angles_rad", reading.wheel_angles_rad, 3),
            ("wheel_speeds_rad_s", reading.wheel_speeds_rad_s, 3),
            ("foot_deflection_m", reading.foot_deflection_m, 1),
        )
        checked: list[FloatArray] = []
        for name, value, n in fields:
            if n == 1 and type(value) is float:  # a number: what the array's check below finds of it
                if not math.isfinite(value):
                    return f"non-finite {name}: {[value]}"
                continue
            # A backend's float64 vector is checked as it is (no conversion, no copy), anything else converted.
            if type(value) is np.ndarray and value.dtype is _FLOAT64 and value.ndim == 1:
                arr = value
            else:
                arr = np.asarray(value, dtype=np.float64).reshape(-1)
            if arr.shape != (n,):
                return f"{name} has shape {arr.shape}, expected ({n},)"
            if not all(map(math.isfinite, arr.tolist())):
                return f"non-finite {name}: {arr.tolist()}"
            checked.append(arr)
        quat = checked[0]
        norm = math.sqrt(float(quat.dot(quat)))  # what np.linalg.norm computes for a 1-D vector
        if not 0.5 < norm < 1.5:
            return f"quat_wxyz is not a rotation (|q| = {norm:.3g})"
    except (TypeError, ValueError, AttributeError) as exc:
        return f"unreadable sensor reading: {exc}"
    return None


class LowlevelController:
    """Estimator + plan tracker + attitude law + foot regulator for one robot."""

    def __init__(self, robot: Robot, config: LowlevelConfig, *, calibration: Calibration | None = None) -> None:
        self.robot = robot
        self.config = config
        self.estimator = Estimator(robot, config.estimator, dt=config.dt, calibration=calibration)
        self.tracker = PlanTracker(config.plan_deadline)
        self.attitude = AttitudeController(
            config.attitude,
            robot.wheels.axes_matrix,
            robot.limits.wheel_torque_max,
            robot.limits.wheel_speed_max,
        )
        self.foot = FootController(robot, config.foot)
        self._periods_s: deque[float] = deque(maxlen=config.stats_window)
        #: The held plan's flip order and what the foot fired of it (:mod:`lowlevel.flip_order`).
        self.flip = FlipFollow()
        self.reset()

    def reference_quat_wxyz(self, t: float) -> FloatArray:
        """The orientation (w, x, y, z) the tilt limit measures from at robot time ``t`` (s): upright,
        or during the held plan's turn the planned turn at ``t`` (:meth:`FlipFollow.reference_quat_wxyz`)."""
        quat = self.flip.reference_quat_wxyz(float(t))
        return np.array([1.0, 0.0, 0.0, 0.0]) if quat is None else quat

    def reset(self) -> None:
        """Forget the estimate, the plan, the foot phase and the statistics."""
        self.estimator.reset()
        self.tracker.clear()
        self.foot.reset()
        self.flip.reset()
        self._periods_s.clear()
        self._t_prev: float | None = None
        self.overruns = 0
        self.cycles = 0
        self.faults = 0
        self._last_foot_force = 0.0
        self._hold_quat_wxyz: FloatArray | None = None
        self.last_command: Command | None = None

    @property
    def estimate(self) -> Estimate:
        """The latest state estimate (wire ``State`` field names)."""
        return self.estimator.estimate

    def set_plan(self, plan: Plan, received_t: float | None = None) -> None:
        """Hand over a new plan taken at robot time ``received_t`` (default ``plan.t``), with its flip order.

        A malformed one raises :class:`~lowlevel.errors.PlanError` and is not kept.
        """
        self.tracker.set_plan(plan, received_t)
        self.flip.set_plan(plan)

    def loop_stats(self) -> LoopStats:
        """Period p50/p99/max (ms) over the window, overruns and cycles since reset."""
        if not self._periods_s:
            return LoopStats(0.0, 0.0, 0.0, self.overruns, self.cycles)
        periods_ms = 1e3 * np.asarray(self._periods_s)
        p50, p99 = np.percentile(periods_ms, [50.0, 99.0])
        return LoopStats(float(p50), float(p99), float(np.max(periods_ms)), self.overruns, self.cycles)

    def _record_time(self, t: float) -> None:
        if self._t_prev is not None:
            period = t - self._t_prev
            self._periods_s.append(period)
            if period > self.config.overrun_factor * self.config.dt:
                self.overruns += 1
        self._t_prev = t
        self.cycles += 1

    def _zero(self, reason: str) -> Command:
        self.faults += 1
        self._last_foot_force = 0.0
        command = Command(
            wheel_torques_nm=np.zeros(3),
            foot_force_n=0.0,
            info=CommandInfo(
                mode="fault",
                fault=reason,
                plan_age=None,
                saturated=False,
                speed_limited=False,
                foot_phase=self.foot.phase,
                contact=self.estimator.estimate.contact,
                quat_desired_wxyz=np.array([1.0, 0.0, 0.0, 0.0]),
            ),
        )
        self.last_command = command
        return command

    def step(self, reading: SensorReading, t: float, *, track_plan: bool = True) -> Command:
        """One loop at measured robot time ``t`` (s); never raises on bad input.

        ``track_plan=False`` (the supervisor's SAFE state) holds the attitude with no
        feed-forward even when a fresh plan is held.
        """
        fault = reading_fault(reading, t)
        if fault is not None:
            if isinstance(t, int | float) and math.isfinite(t):
                self._record_time(float(t))
            return self._zero(fault)
        self._record_time(float(t))
        try:
            est = self.estimator.update(reading, float(t), self._last_foot_force)
            sample = self.tracker.sample(float(t)) if track_plan else None
            if sample is not None:
                self._hold_quat_wxyz = None
                quat_d, rate_d, u_ff = sample.quat_wxyz, sample.angular_velocity_body, sample.wheel_torques_nm
                mode: ControlMode = "plan"
            else:
                if self._hold_quat_wxyz is None:
                    self._hold_quat_wxyz = quat_from_rpy_wxyz(0.0, 0.0, quat_to_rpy_wxyz(est.quat_wxyz)[2])
                quat_d, rate_d, u_ff = self._hold_quat_wxyz, np.zeros(3), None
                mode = "hold"
            wheels = self.attitude.command(
                quat_d, rate_d, est.quat_wxyz, est.angular_velocity_body, est.wheel_speeds, u_ff
            )
            boost, boost_height_m = self.flip.boost(float(t), est.contact, fresh=sample is not None)
            foot = self.foot.update(
                float(t),
                est.contact,
                est.foot_deflection,
                est.foot_velocity,
                boost=boost,
                boost_height_m=boost_height_m,
            )
        except (ValueError, ArithmeticError, CoreError) as exc:
            return self._zero(f"control step failed: {exc}")
        if not (all(map(math.isfinite, wheels.wheel_torques_nm.tolist())) and math.isfinite(foot.force_n)):
            return self._zero("non-finite command computed")
        self._last_foot_force = foot.force_n
        command = Command(
            wheel_torques_nm=wheels.wheel_torques_nm,
            foot_force_n=foot.force_n,
            info=CommandInfo(
                mode=mode,
                fault=None,
                plan_age=self.tracker.age(float(t)),
                saturated=wheels.saturated,
                speed_limited=wheels.speed_limited,
                foot_phase=foot.phase,
                contact=est.contact,
                quat_desired_wxyz=np.asarray(quat_d, dtype=np.float64),
            ),
        )
        self.last_command = command
        return command
