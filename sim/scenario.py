"""Scenario files (``configs/scenarios/*.toml``): what ``archer sim run`` simulates.

A scenario is TOML in the format of docs/scenarios.md (generated
from these structs), loaded with :func:`load_scenario` into the frozen, validated
:class:`Scenario` (``core.config``: unknown keys, wrong types and out-of-range
values raise :class:`core.errors.ConfigError` naming the file and key path).
Tables, all optional except ``[scenario]``:

- ``[scenario]``: ``name``, ``duration`` (s of simulated time), ``limits``
  (``"sim"`` 15 N·m | ``"hardware"`` 1.5 N·m: the ``robot.toml`` limits profile),
  ``seed`` (sensor noise).
- ``[initial]``: ``position`` (world m), ``rpy`` (rad), ``velocity`` (world m/s),
  ``angular_velocity`` (body rad/s) of the torso at t = 0 (wheels at rest, foot
  extended).
- ``[[setpoints]]``: piecewise-constant targets, each ``t`` (s) and
  ``position`` ([x, y] world m), strictly increasing in ``t``; before the first
  one (and with none at all) the target is the initial xy. **Or**
- ``[trajectory]``: a generated reference, the fields of
  :class:`core.messages.Trajectory` (``kind`` "hold" | "square" | "lissajous" |
  "flip", ``size`` m, ``period`` s, ``axis``, ``at`` s, ``center`` [x, y] m,
  ``height`` m, ``t0`` s); giving both ``[[setpoints]]`` and ``[trajectory]`` is
  an error.
- ``[[disturbances]]``: ``force`` (world N) on the torso centre of mass, for
  ``t_start`` < ``t_end`` (s), or ``phase`` (``"liftoff"`` | ``"apex"`` |
  ``"touchdown"`` | ``"mid_stance"``) with ``duration`` (s) and optional ``after``
  (s: the first event at or after it) and ``delay`` (s after the event).
- ``[model_error]``: :class:`sim.twin.ModelError` (``torso_mass_scale``,
  ``torso_inertia_scale``, ``spring_stiffness_scale``, ``wheel_torque_scale``).
- ``[sensors]``: :class:`sim.sensors.SensorConfig` (``imu_gyro_noise`` rad/s,
  ``imu_gyro_bias`` rad/s, ``imu_quat_noise`` rad, ``mocap_noise`` m,
  ``mocap_latency`` s, ``mocap_rate_hz``, ``wheel_speed_source``, ``quantize``).
- ``[[faults]]``: :class:`sim.faults.FaultSpec` (``kind`` "mpc_outage" | "mocap_dropout",
  ``t_start`` < ``t_end`` s), run through the real loop and supervisor; each must start before
  the scenario's ``duration``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec
import numpy as np
import numpy.typing as npt

from core import config as core_config
from core import so3
from core.errors import ConfigError
from core.messages import Setpoint, Trajectory
from core.trajectory import (
    FlipTimer,
    reference_angular_velocities_body,
    reference_positions,
    reference_quats_wxyz,
    reference_velocities_xy,
)
from sim.faults import FaultSpec
from sim.phases import Phase
from sim.sensors import SensorConfig
from sim.twin import ModelError

FloatArray = npt.NDArray[np.float64]
Finite = Annotated[float, msgspec.Meta(ge=-1e6, le=1e6)]
Vec2 = tuple[Finite, Finite]
Vec3 = tuple[Finite, Finite, Finite]
Duration = Annotated[float, msgspec.Meta(gt=0.0, le=3600.0)]
Time = Annotated[float, msgspec.Meta(ge=0.0, le=3600.0)]
LimitsProfile = Literal["sim", "hardware"]

#: Nominal torso height of the reference (m); the MPC does not weigh z (``weights.position_z = 0``).
REFERENCE_HEIGHT_M = 0.5


class _Frozen(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Base: immutable, unknown keys rejected."""


class ScenarioHeader(_Frozen, frozen=True, forbid_unknown_fields=True):
    """``[scenario]``: ``name``, ``duration`` s, ``limits`` profile, ``seed`` of the sensor noise."""

    name: Annotated[str, msgspec.Meta(min_length=1, max_length=200)]
    duration: Duration
    limits: LimitsProfile = "sim"
    seed: Annotated[int, msgspec.Meta(ge=0, le=2**32 - 1)] = 0


class Initial(_Frozen, frozen=True, forbid_unknown_fields=True):
    """``[initial]``: torso ``position`` world m, ``rpy`` rad, ``velocity`` world m/s,
    ``angular_velocity`` body rad/s."""

    position: Vec3 = (0.0, 0.0, 0.5)
    rpy: Vec3 = (0.0, 0.0, 0.0)
    velocity: Vec3 = (0.0, 0.0, 0.0)
    angular_velocity: Vec3 = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.position[2] <= 0.0:
            raise ValueError(f"position[2] must be above the floor (> 0 m), got {self.position[2]!r}")

    @property
    def quat_wxyz(self) -> FloatArray:
        """The initial orientation (w, x, y, z) from ``rpy``."""
        return so3.quat_from_rpy_wxyz(*self.rpy)


class SetpointEntry(_Frozen, frozen=True, forbid_unknown_fields=True):
    """One ``[[setpoints]]`` entry: from time ``t`` (s) on, the target ``position`` [x, y] world m."""

    t: Time
    position: Vec2


class DisturbanceSpec(_Frozen, frozen=True, forbid_unknown_fields=True):
    """One ``[[disturbances]]`` entry: ``force`` (world N) on the torso CoM; on the clock:
    ``t_start`` (s, the first instant), ``t_end`` (s, the end, excluded); or triggered by the hop:
    ``phase`` ("liftoff" | "apex" | "touchdown" | "mid_stance": the hop event, sim/phases.py),
    ``after`` (s: its first event at or after this time), ``delay`` (s from that event to the force),
    ``duration`` (s the force acts; impulse = force × duration)."""

    force: Vec3
    t_start: Time | None = None
    t_end: Time | None = None
    phase: Phase | None = None
    after: Time = 0.0
    delay: Annotated[float, msgspec.Meta(ge=0.0, le=60.0)] = 0.0
    duration: Annotated[float, msgspec.Meta(gt=0.0, le=60.0)] | None = None

    def __post_init__(self) -> None:
        if self.phase is None:
            if self.t_start is None or self.t_end is None:
                raise ValueError("give t_start and t_end (s), or phase and duration (s)")
            if self.duration is not None or self.after != 0.0 or self.delay != 0.0:
                raise ValueError("duration, after and delay go with phase; a clock push has t_start and t_end")
            if not self.t_end > self.t_start:
                raise ValueError(f"t_end ({self.t_end!r} s) must be after t_start ({self.t_start!r} s)")
            return
        if self.t_start is not None or self.t_end is not None:
            raise ValueError(f"phase = {self.phase!r} is triggered by the hop: give duration (s), not t_start/t_end")
        if self.duration is None:
            raise ValueError(f"phase = {self.phase!r} needs duration (s): how long the force acts")


class Scenario(_Frozen, frozen=True, forbid_unknown_fields=True):
    """A whole scenario file (see the module docstring)."""

    scenario: ScenarioHeader
    initial: Initial = msgspec.field(default_factory=Initial)
    setpoints: tuple[SetpointEntry, ...] = ()
    trajectory: Trajectory | None = None
    disturbances: tuple[DisturbanceSpec, ...] = ()
    model_error: ModelError = msgspec.field(default_factory=ModelError)
    sensors: SensorConfig = msgspec.field(default_factory=SensorConfig)
    faults: tuple[FaultSpec, ...] = ()

    def __post_init__(self) -> None:
        for i, fault in enumerate(self.faults):
            if not fault.t_start < self.scenario.duration:
                raise ValueError(
                    f"faults[{i}] ({fault.kind}): t_start ({fault.t_start!r} s) must be before the scenario's "
                    f"duration ({self.scenario.duration!r} s), or the fault never happens"
                )
        if self.setpoints and self.trajectory is not None:
            raise ValueError("give either [[setpoints]] or [trajectory], not both")
        for i in range(1, len(self.setpoints)):
            if not self.setpoints[i].t > self.setpoints[i - 1].t:
                raise ValueError(
                    f"setpoints[{i}].t ({self.setpoints[i].t!r} s) must be after "
                    f"setpoints[{i - 1}].t ({self.setpoints[i - 1].t!r} s)"
                )

    @property
    def name(self) -> str:
        """The scenario's name."""
        return self.scenario.name

    @property
    def is_flip(self) -> bool:
        """True when the reference is a flip."""
        return self.trajectory is not None and self.trajectory.kind == "flip"

    def with_overrides(self, *, duration: float | None = None, seed: int | None = None) -> Scenario:
        """This scenario with another ``duration`` (s) and/or ``seed`` (validated like the file)."""
        header = self.scenario
        if duration is not None:
            if not (math.isfinite(duration) and 0.0 < duration <= 3600.0):
                raise ConfigError(f"duration must be within (0, 3600] s, got {duration!r}")
            header = msgspec.structs.replace(header, duration=float(duration))
        if seed is not None:
            if not 0 <= seed <= 2**32 - 1:
                raise ConfigError(f"seed must be within [0, 2**32 - 1], got {seed!r}")
            header = msgspec.structs.replace(header, seed=int(seed))
        return msgspec.structs.replace(self, scenario=header)

    def setpoint_segments(self) -> tuple[tuple[float, Setpoint], ...]:
        """The reference as ``(t_from, Setpoint)`` pieces in time order (at least one, from t = 0)."""
        start_xy = (self.initial.position[0], self.initial.position[1])
        if self.trajectory is not None:
            return ((0.0, Setpoint(position=self.trajectory.center, trajectory=self.trajectory)),)
        pieces: list[tuple[float, Setpoint]] = []
        if not self.setpoints or self.setpoints[0].t > 0.0:
            pieces.append((0.0, Setpoint(position=start_xy)))
        pieces.extend((s.t, Setpoint(position=s.position)) for s in self.setpoints)
        return tuple(pieces)


def load_scenario(path: Path | str, *, overrides: Iterable[str] = ()) -> Scenario:
    """Read and validate a scenario file (``KEY=VALUE`` overrides like ``scenario.duration=5``).

    Raises:
        ConfigError: missing file, invalid TOML, an unknown key, a wrong type or
            an out-of-range value (the message names the file and the key path).
    """
    return core_config.load(Scenario, path, overrides=overrides)


def parse_scenario(table: Mapping[str, Any], *, source: str = "<scenario>") -> Scenario:
    """Validate an already-parsed scenario table (same rules as :func:`load_scenario`)."""
    return core_config.convert(table, Scenario, source=source)


class ScenarioReference:
    """The scenario's reference as the MPC's ``ReferenceLike`` (:mod:`service.reference`).

    :meth:`sample` gives, per absolute time (s), the world position (m; z the
    nominal :data:`REFERENCE_HEIGHT_M`), world velocity (m/s; z 0) and torso
    orientation (w, x, y, z) of the piecewise-constant setpoint active at that
    time, through :mod:`core.trajectory`. A flip turns at the lift-off its
    :class:`~core.trajectory.FlipTimer` (:attr:`flip`) sees: :meth:`observe` every
    state the MPC plans from, as the service does (without observations it never turns).
    That timer is the run's one flip owner: the plans carry its phase and next trigger
    (:meth:`plan_fields`), which the lowlevel loop fires on its own contact edges.
    """

    def __init__(self, scenario: Scenario) -> None:
        self.segments = scenario.setpoint_segments()
        self._starts = np.array([t for t, _ in self.segments])
        traj = scenario.trajectory
        self.flip: FlipTimer | None = FlipTimer(traj) if traj is not None and traj.kind == "flip" else None

    def observe(self, t: float, contact: bool) -> None:
        """Fold in the estimated contact flag at robot time ``t`` (s) for the flip timing."""
        if self.flip is not None:
            self.flip.observe(t, contact)

    def plan_fields(self, t: float) -> dict[str, Any]:
        """The flip fields of the plan made from the state at robot time ``t`` (s): none without a flip,
        else :meth:`core.trajectory.FlipTimer.plan_fields`, as the service's reference gives them."""
        return {} if self.flip is None else self.flip.plan_fields(t)

    @property
    def flip_start(self) -> float | None:
        """The observed start (s) of the flip's turn, ``None`` before it (or without a flip)."""
        return None if self.flip is None else self.flip.t_start

    def _start(self) -> float | None:
        return None if self.flip is None else self.flip.start

    def _pieces(self, times: FloatArray) -> npt.NDArray[np.intp]:
        return np.maximum(np.searchsorted(self._starts, times, side="right") - 1, 0)

    def sample(self, times: npt.ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(positions (n, 3), velocities (n, 3), quats_wxyz (n, 4))`` at ``times`` (n,) s."""
        t = np.atleast_1d(np.asarray(times, dtype=np.float64))
        n = t.size
        positions = np.empty((n, 3))
        velocities = np.zeros((n, 3))
        quats = np.empty((n, 4))
        positions[:, 2] = REFERENCE_HEIGHT_M
        which = self._pieces(t)
        for i in np.unique(which):
            mask = which == i
            setpoint = self.segments[int(i)][1]
            positions[mask, :2] = reference_positions(setpoint, t[mask])
            velocities[mask, :2] = reference_velocities_xy(setpoint, t[mask])
            quats[mask] = reference_quats_wxyz(setpoint, t[mask], self._start())
        return positions, velocities, quats

    def angular_velocities_body(self, times: npt.ArrayLike) -> FloatArray:
        """Reference body rates (n, 3) rad/s at ``times`` (non-zero only during a flip)."""
        t = np.atleast_1d(np.asarray(times, dtype=np.float64))
        out = np.zeros((t.size, 3))
        which = self._pieces(t)
        for i in np.unique(which):
            mask = which == i
            out[mask] = reference_angular_velocities_body(self.segments[int(i)][1], t[mask], self._start())
        return out
