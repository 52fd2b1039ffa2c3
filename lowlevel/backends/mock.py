"""The ``mock`` backend: scripted sensor readings, recorded commands, no physics.

For unit tests of :class:`lowlevel.loop.LowlevelLoop` (the supervisor's paths: drive enable and
quick stop on its transitions, zero torque outside RUNNING/SAFE, the fault latches cleared on a
reset). Deterministic: robot time is cycles × ``period_s``; :meth:`MockBackend.read` returns the
script's reading for the cycle (the last one once the script is exhausted, restamped at the
cycle's time), or an upright, still robot at ``position_world_m`` when there is no script, with a
mocap sample every cycle. Faults are injected with :meth:`MockBackend.inject_fault`.

Everything the loop does is recorded in call order: :attr:`MockBackend.writes` (the commands
written), :attr:`MockBackend.calls` (``"enable"``, ``"disable"``, ``"quick_stop"``,
``"release"``, ``"reset_faults"``, ``"start"``, ``"close"``).
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from core.params import Robot
from lowlevel.backends.base import Backend, BackendContext, FloatArray, MocapFix, SensorReading


@dataclass(frozen=True, slots=True)
class MockWrite:
    """One command written: the cycle's robot time (s), wheel torques (N·m), foot force (N), and
    whether the drives were enabled when it was written."""

    t_s: float
    wheel_torques_nm: FloatArray
    foot_force_n: float
    enabled: bool


def still_reading(t_s: float, position_world_m: Sequence[float] = (0.0, 0.0, 0.55)) -> SensorReading:
    """An upright robot at rest at ``position_world_m`` (m; the marker there too), a fresh mocap sample."""
    return SensorReading(
        t_s=t_s,
        quat_wxyz=np.array([1.0, 0.0, 0.0, 0.0]),
        angular_velocity_body=np.zeros(3),
        wheel_angles_rad=np.zeros(3),
        wheel_speeds_rad_s=np.zeros(3),
        foot_deflection_m=0.0,
        mocap=MocapFix(np.asarray(position_world_m, dtype=np.float64), t_s, 0.0),
    )


class MockBackend(Backend):
    """Scripted readings in, recorded commands out; see the module docstring."""

    name = "mock"

    def __init__(
        self,
        robot: Robot | None = None,
        *,
        readings: Sequence[SensorReading] = (),
        period_s: float = 0.001,
        position_world_m: Sequence[float] = (0.0, 0.0, 0.55),
    ) -> None:
        self.robot = robot
        self.period_s = period_s
        self.readings = list(readings)
        self.position_world_m = tuple(float(x) for x in position_world_m)
        self.cycles = 0
        self.enabled = False
        self.writes: list[MockWrite] = []
        self.calls: list[str] = []
        self._faults: list[tuple[str, str]] = []

    @classmethod
    def from_args(cls, args: argparse.Namespace, robot: Robot, context: BackendContext) -> MockBackend:
        """A still robot at the default position (no options)."""
        return cls(robot)

    @property
    def t_s(self) -> float:
        """Robot time of the current cycle, s."""
        return self.cycles * self.period_s

    def inject_fault(self, code: str, message: str) -> None:
        """A fault the next :meth:`poll_faults` reports."""
        self._faults.append((code, message))

    def start(self) -> None:
        self.calls.append("start")

    def wait_next(self) -> float:
        self.cycles += 1
        return self.t_s

    def read(self) -> SensorReading:
        if not self.readings:
            return still_reading(self.t_s, self.position_world_m)
        reading = self.readings[min(max(self.cycles - 1, 0), len(self.readings) - 1)]
        if reading.t_s == self.t_s:
            return reading
        mocap = reading.mocap
        if mocap is not None:
            mocap = MocapFix(mocap.position_world_m, self.t_s - mocap.latency_s, mocap.latency_s)
        return dataclasses.replace(reading, t_s=self.t_s, mocap=mocap)

    def write(self, wheel_torques_nm: FloatArray, foot_force_n: float) -> None:
        torques = np.asarray(wheel_torques_nm, dtype=np.float64).copy()
        self.writes.append(MockWrite(self.t_s, torques, float(foot_force_n), self.enabled))

    def set_enabled(self, enabled: bool) -> None:
        self.enabled = bool(enabled)
        self.calls.append("enable" if enabled else "disable")

    def quick_stop(self) -> None:
        self.enabled = False
        self.calls.append("quick_stop")

    def poll_faults(self) -> list[tuple[str, str]]:
        faults, self._faults = self._faults, []
        return faults

    def release(self) -> None:
        self.calls.append("release")

    def reset_faults(self) -> None:
        self.calls.append("reset_faults")

    def close(self) -> None:
        self.enabled = False
        self.calls.append("close")
