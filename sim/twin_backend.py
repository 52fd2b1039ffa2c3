"""The ``twin`` backend: the MuJoCo twin stepped in-process, in real time or lockstep.

Robot time is the twin's simulated time. In real time (``realtime=True``) the
plant does not wait for the controller: :meth:`TwinBackend.wait_next` sleeps
until the next period and then advances the physics by however many 1 ms steps
wall-clock time requires (holding the last command, as a real drive would), at
most ``max_catchup`` at once — a stalled loop has physical consequences, and
they are counted in :attr:`TwinBackend.late_steps`. In lockstep
(``realtime=False``, for deterministic tests and ``archer sim run``) every cycle
is exactly one step and robot time is ``steps × dt``; after :meth:`TwinBackend.reset`
the first cycle reads the reset state itself, at robot time 0.

A scenario's sensor fault: while :attr:`TwinBackend.mocap_dropped` is set the
readings carry no mocap sample (the estimator's position goes invalid after its
``mocap_timeout``).

Until the drives are first enabled the twin holds the torso in place (the robot
"on its stand", :meth:`sim.twin.Twin.hold`); it is released when tracking starts
(:meth:`release`), so the robot never drops unactuated.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from typing import Any

import numpy as np

from core.params import Robot
from lowlevel.backends.base import Backend, BackendContext, FloatArray, SensorReading
from sim import sensors as twin_sensors
from sim.sensors import SensorConfig
from sim.twin import ModelError, TruthSample, Twin


def twin_reading(reading: twin_sensors.SensorReading) -> SensorReading:
    """The twin's sensor model output (:class:`sim.sensors.SensorReading`) as a backend's reading."""
    return SensorReading(
        t_s=reading.t,
        quat_wxyz=reading.imu_quat_wxyz,
        angular_velocity_body=reading.imu_gyro_body,
        wheel_angles_rad=reading.wheel_angles,
        wheel_speeds_rad_s=reading.wheel_speeds,
        foot_deflection_m=reading.foot_deflection,
        mocap=SensorReading.mocap_fix(reading.t, reading.mocap_position, reading.mocap_t),
    )


class TwinBackend(Backend):
    """Sensors from and commands to an in-process :class:`sim.twin.Twin`."""

    name = "twin"
    default_limits = "sim"
    can_respawn = True
    rate_source = "the twin's physics step"

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--seed", type=int, default=0, help="twin sensor-noise seed")

    @classmethod
    def from_args(cls, args: argparse.Namespace, robot: Robot, context: BackendContext) -> TwinBackend:
        """``--seed``; real time unless ``--lockstep`` (one physics step per cycle)."""
        return cls(robot, seed=int(args.seed), realtime=not args.lockstep)

    def __init__(
        self,
        robot: Robot,
        *,
        seed: int = 0,
        sensors: SensorConfig | None = None,
        model_error: ModelError | None = None,
        initial_position: tuple[float, float, float] = (0.0, 0.0, 0.55),
        realtime: bool = True,
        max_catchup: int = 50,
        clock: Any = time.monotonic,
    ) -> None:
        self.twin = Twin(robot, seed=seed, sensors=sensors, model_error=model_error)
        self.period_s = self.twin.dt
        self.realtime = realtime
        self.max_catchup = max_catchup
        self._clock = clock
        self.start_height_m = float(initial_position[2])
        self._reading: twin_sensors.SensorReading = self.twin.reset(position=initial_position)
        self.twin.hold(True)
        self._torques = np.zeros(3)
        self._foot_force = 0.0
        self._enabled = False
        self._wall0: float | None = None
        self._steps = 0
        self._at_reset = False
        self.late_steps = 0
        self.mocap_dropped = False

    def start(self) -> None:
        """Start the clock: robot time 0 is now."""
        self._wall0 = self._clock()
        self._steps = 0

    def reset(
        self,
        position: FloatArray | tuple[float, float, float],
        quat_wxyz: FloatArray | tuple[float, float, float, float],
        velocity_world: FloatArray | tuple[float, float, float],
        angular_velocity_body: FloatArray | tuple[float, float, float],
    ) -> None:
        """Put the twin at a state (world m, wxyz, world m/s, body rad/s) at robot time 0
        (:meth:`sim.twin.Twin.reset`; held while the backend holds it); in lockstep the next
        :meth:`wait_next` reads this state at t = 0 instead of stepping."""
        self._reading = self.twin.reset(
            position=position,
            quat_wxyz=quat_wxyz,
            velocity_world=velocity_world,
            angular_velocity_body=angular_velocity_body,
        )
        if self.twin.held:
            self.twin.hold(True)
        self._steps = 0
        self._at_reset = not self.realtime

    def respawn(self, position_xy: tuple[float, float]) -> None:
        """Stand the robot up at ``position_xy`` (world m): upright, at rest, at the start height
        (``initial_position``'s z), held on its stand until :meth:`release`; robot time goes on (the
        twin's clock is kept, the sensors restart with an empty mocap delay line), so the next
        :meth:`wait_next` steps from the new state."""
        t = self.twin.t
        x, y = position_xy
        self.twin.reset(position=(float(x), float(y), self.start_height_m))
        self.twin.data.time = t
        self.twin.sensors.reset()
        self.twin.hold(True)

    def release(self) -> None:
        """Let the torso go (tracking has started)."""
        self.twin.hold(False)

    def wait_next(self) -> float:
        """Advance the physics to the next period (sleeping in real time); robot time, s."""
        if self._wall0 is None:
            self.start()
        assert self._wall0 is not None
        if self._at_reset:
            self._at_reset = False
            return 0.0
        n = 1
        if self.realtime:
            target = self._wall0 + (self._steps + 1) * self.period_s
            delay = target - self._clock()
            if delay > 0.0:
                time.sleep(delay)
            due = int((self._clock() - self._wall0) / self.period_s)
            n = min(max(due - self._steps, 1), self.max_catchup)
            self.late_steps += n - 1
        for _ in range(n):
            self._reading = self.twin.step(self._torques, self._foot_force)
        self._steps += n
        # Lockstep: exactly steps × dt (MuJoCo's accumulated time is off by ulps, enough to tip a
        # comparison of plan times and make a run differ from the same run clocked by k dt).
        return self.twin.t if self.realtime else self._steps * self.period_s

    def read(self) -> SensorReading:
        """The twin's sensors of this step (without its mocap sample while :attr:`mocap_dropped`)."""
        reading = twin_reading(self._reading)
        if self.mocap_dropped and reading.mocap is not None:
            return dataclasses.replace(reading, mocap=None)
        return reading

    def write(self, wheel_torques_nm: FloatArray, foot_force_n: float) -> None:
        """Command for the coming period(s); zero whenever the drives are not enabled."""
        if self._enabled:
            self._torques = np.asarray(wheel_torques_nm, dtype=float).copy()
            self._foot_force = float(foot_force_n)
        else:
            self._torques = np.zeros(3)
            self._foot_force = 0.0

    def set_enabled(self, enabled: bool) -> None:
        self._enabled = bool(enabled)
        if not enabled:
            self._torques = np.zeros(3)
            self._foot_force = 0.0

    def quick_stop(self) -> None:
        self.set_enabled(False)

    def poll_faults(self) -> list[tuple[str, str]]:
        return []

    def truth(self) -> TruthSample:
        return self.twin.truth()

    def close(self) -> None:
        self.set_enabled(False)
