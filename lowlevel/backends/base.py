"""The interface every lowlevel backend implements, and the one reading they all return.

One loop cycle is::

    t = backend.wait_next()      # block until the next period; robot time, s
    reading = backend.read()     # this cycle's sensors: a SensorReading
    ...                          # estimate, supervise, control
    backend.write(torques, foot_force)

``set_enabled(True)`` brings the drives to operation (CiA 402 *operation
enabled*), ``set_enabled(False)`` disables them, ``quick_stop()`` is the fault
reaction. Whatever the backend, ``write`` with torque disabled must not move a
motor. ``poll_faults()`` returns the faults seen since the last call (drive EMCY,
sensor loss, bus errors) as ``(code, message)`` pairs.

The rest has defaults here, so the loop calls them on any backend: :meth:`Backend.release`
(tracking started: let go of a held robot; no-op), :meth:`Backend.reset_faults` (the operator's
reset: clear the fault latches; no-op), :meth:`Backend.drive_statuses` (the CiA 402 drives'
states; none), :meth:`Backend.truth` (ground truth; None) and :attr:`Backend.can_tap` (the CAN
frames for ``lowlevel/can``; None).

Each backend also says how the ``archer lowlevel`` command builds it: its own options
(:meth:`Backend.add_arguments`), its construction from them (:meth:`Backend.from_args`, given a
:class:`BackendContext` with what the command owns, such as the mocap source) and its default
limits profile (:attr:`Backend.default_limits`). :mod:`lowlevel.backends` chooses one by name.
"""

from __future__ import annotations

import argparse
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import numpy.typing as npt

from core.params import Robot
from lowlevel.errors import LowlevelError

if TYPE_CHECKING:
    from core import messages
    from lowlevel.can_tap import CanTap
    from lowlevel.mocap_source import MocapSource

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class MocapFix:
    """One motion-capture sample delivered with a reading.

    ``position_world_m`` the marker's position (world frame, m); ``t_s`` the robot time (s) it was
    taken; ``latency_s`` how old it is at the reading that delivers it (the reading's ``t_s`` minus
    ``t_s``, s, ≥ 0).
    """

    position_world_m: FloatArray
    t_s: float
    latency_s: float


@dataclass(frozen=True, slots=True)
class SensorReading:
    """What a backend's sensors report for the cycle at robot time ``t_s`` (s).

    ``quat_wxyz`` the IMU's torso orientation (body → world, wxyz); ``angular_velocity_body`` the
    IMU's rate (body frame, rad/s); ``wheel_angles_rad`` (rad) and ``wheel_speeds_rad_s`` (rad/s)
    the wheels relative to the torso, wheel_1..3; ``foot_deflection_m`` the foot's compression ℓ
    (m, positive compressed); ``mocap`` the motion-capture sample delivered this cycle, or None
    when none arrived.
    """

    t_s: float
    quat_wxyz: FloatArray
    angular_velocity_body: FloatArray
    wheel_angles_rad: FloatArray
    wheel_speeds_rad_s: FloatArray
    foot_deflection_m: float
    mocap: MocapFix | None = None

    @staticmethod
    def mocap_fix(t_s: float, position_world_m: FloatArray | None, taken_t_s: float | None) -> MocapFix | None:
        """The :class:`MocapFix` of a sample of ``position_world_m`` taken at ``taken_t_s`` and delivered
        at ``t_s`` (s), or None when there is no sample (either is None)."""
        if position_world_m is None or taken_t_s is None:
            return None
        return MocapFix(position_world_m, float(taken_t_s), float(t_s - taken_t_s))


@dataclass(frozen=True, slots=True)
class BackendContext:
    """What the ``archer lowlevel`` command owns and hands a backend's :meth:`Backend.from_args`.

    ``mocap_source`` builds the motion-capture source (a subscriber of the ``mocap`` topic) for a
    backend that reads mocap from outside; a backend calls it only when it needs one.
    """

    robot_id: str
    mocap_source: Callable[[], MocapSource] | None = None


class Backend(ABC):
    """Sensors in, commands out, and a clock (see the module docstring)."""

    #: The name it is chosen by (``--backend``) and reported under (``LowlevelStatus.backend``).
    name: ClassVar[str]
    #: The robot.toml limits profile ``archer lowlevel`` runs it with when ``--limits`` is not given.
    default_limits: ClassVar[str] = "sim"
    #: Whether :meth:`respawn` can stand the robot up (a simulation's; a real robot is stood up by hand).
    can_respawn: ClassVar[bool] = False
    #: Where its cycle rate comes from, for an error naming it.
    rate_source: ClassVar[str] = "the backend"
    #: Loop period, s.
    period_s: float
    #: Every CAN frame sent and received, for ``lowlevel/can`` (None: no bus, or not recorded).
    can_tap: CanTap | None = None

    # How the command builds it ------------------------------------------------
    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """Add this backend's own options to the ``archer lowlevel`` parser (none by default)."""
        return None

    @classmethod
    @abstractmethod
    def from_args(cls, args: argparse.Namespace, robot: Robot, context: BackendContext) -> Backend:
        """The backend for the parsed ``archer lowlevel`` arguments and the robot's parameters.

        ``args.overrides`` is every ``--set``; a backend takes its own from it."""

    # The cycle ---------------------------------------------------------------------
    @abstractmethod
    def start(self) -> None:
        """Connect and start the clock: robot time 0 is now."""

    @abstractmethod
    def wait_next(self) -> float:
        """Block until the next period; its robot time, s."""

    @abstractmethod
    def read(self) -> SensorReading:
        """This cycle's sensors."""

    @abstractmethod
    def write(self, wheel_torques_nm: FloatArray, foot_force_n: float) -> None:
        """Command for the coming period: wheel torques (N·m, wheel_1..3), foot cable force (N);
        zero whatever is asked while the drives are not enabled."""

    @abstractmethod
    def set_enabled(self, enabled: bool) -> None:
        """Bring the drives to operation (True) or disable them (False); never raises."""

    @abstractmethod
    def quick_stop(self) -> None:
        """The fault reaction: stop the drives, zero torque."""

    @abstractmethod
    def poll_faults(self) -> list[tuple[str, str]]:
        """The faults seen since the last call, ``(code, message)``."""

    @abstractmethod
    def close(self) -> None:
        """Disable the drives and release what the backend opened; idempotent."""

    # Defaults ------------------------------------------------------------------------
    def release(self) -> None:
        """Tracking has started: let go of a robot held in place (nothing to let go by default)."""
        return None

    def reset_faults(self) -> None:
        """The operator reset the faults (``cmd/reset``): clear the fault latches (none by default)."""
        return None

    def drive_statuses(self) -> tuple[messages.DriveStatus, ...]:
        """Each drive's CiA 402 state for ``LowlevelStatus.drives`` (no drives by default)."""
        return ()

    def truth(self) -> Any | None:
        """The true state, where there is one (a simulation); None by default."""
        return None

    def respawn(self, position_xy: tuple[float, float]) -> None:
        """Stand the robot up at ``position_xy`` (world m); only where :attr:`can_respawn` (the loop asks first)."""
        raise LowlevelError(f"the {self.name} backend cannot respawn its robot (stand a real robot up by hand)")

    @property
    def mocap_samples(self) -> int:
        """Mocap samples taken from an outside source (``LowlevelStatus.mocap_samples``; 0 by default)."""
        return 0
