"""Settings of the MPC service process (``configs/service.toml``), validated on load."""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated

import msgspec

from core import config, feasibility, messages
from core.params import Robot

Positive = Annotated[float, msgspec.Meta(gt=0.0)]


class _Frozen(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Base: immutable, unknown keys rejected."""


class SetpointSettings(_Frozen, frozen=True, forbid_unknown_fields=True):
    """Which setpoints are accepted: inside the workspace box (m, world), not faster than ``max_rate_hz``."""

    workspace_x: tuple[float, float] = (-5.0, 5.0)
    workspace_y: tuple[float, float] = (-5.0, 5.0)
    max_rate_hz: Positive = 20.0

    def __post_init__(self) -> None:
        for name in ("workspace_x", "workspace_y"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"{name} = [{lo}, {hi}] must have lower < upper")

    def refusal(
        self,
        setpoint: messages.Setpoint,
        since_last_s: float = math.inf,
        *,
        robot: Robot | None = None,
        active: messages.Setpoint | None = None,
    ) -> str | None:
        """Why ``setpoint`` is refused, or None: first the rate limit (``since_last_s``, s since the
        last accepted setpoint, below ``1 / max_rate_hz``), then the trajectory's own parameters
        (:func:`core.feasibility.trajectory_refusal`: finite, a period a hopping robot can follow, a
        flip's ``at`` and ``height``; with ``robot``, whether its limits can fly the flip), then whether
        it may replace ``active``, the accepted setpoint being flown (:func:`core.feasibility.sequence_refusal`:
        no flip during a square or Lissajous), then the workspace box: its position, and for a square or
        Lissajous trajectory the box of half-size ``size`` about its centre. The service's and the
        lowlevel's acceptance test (this module imports no MPC, so the lowlevel can use it)."""
        if since_last_s < 1.0 / self.max_rate_hz:
            return f"rate limit: more than {self.max_rate_hz:g} setpoints/s"
        x, y = setpoint.position
        traj = setpoint.trajectory
        if traj is not None:
            reason = feasibility.trajectory_refusal(traj, robot)
            if reason is None and active is not None:
                reason = feasibility.sequence_refusal(active.trajectory, traj)
            if reason is not None:
                return reason
        centre = traj.center if traj is not None else (x, y)
        reach = traj.size if traj is not None and traj.kind in ("square", "lissajous") else 0.0
        for name, value, (lo, hi) in (
            ("x", x, self.workspace_x),
            ("y", y, self.workspace_y),
            ("trajectory x", centre[0] - reach, self.workspace_x),
            ("trajectory x", centre[0] + reach, self.workspace_x),
            ("trajectory y", centre[1] - reach, self.workspace_y),
            ("trajectory y", centre[1] + reach, self.workspace_y),
        ):
            if not lo <= value <= hi:
                return f"{name} = {value:.3f} m outside the workspace [{lo}, {hi}] m"
        return None


def starting_at(setpoint: messages.Setpoint, t: float) -> messages.Setpoint:
    """``setpoint`` as the service and the lowlevel both fly it: a trajectory sent with ``t0 = 0``
    ("when it arrives") starts at ``t`` (robot time: the newest state's), and a flip without
    ``height`` gets the boost its turn needs (:func:`core.feasibility.resolve_trajectory`). The
    setpoint itself when nothing changes."""
    traj = setpoint.trajectory
    if traj is None:
        return setpoint
    resolved = feasibility.resolve_trajectory(traj)
    if resolved.t0 == 0.0:
        resolved = msgspec.structs.replace(resolved, t0=t)
    if resolved is traj:
        return setpoint
    return msgspec.structs.replace(setpoint, trajectory=resolved)


class StateSettings(_Frozen, frozen=True, forbid_unknown_fields=True):
    """``timeout_s``: a state older than this stops planning; ``initial_height`` m: reference z."""

    timeout_s: Positive = 0.1
    initial_height: Positive = 0.5


class ServiceSettings(_Frozen, frozen=True, forbid_unknown_fields=True):
    """The whole file; ``tuning`` maps a live-tunable MPC key (``weights.*``) to its [min, max]."""

    setpoints: SetpointSettings = msgspec.field(default_factory=SetpointSettings)
    state: StateSettings = msgspec.field(default_factory=StateSettings)
    tuning: dict[str, tuple[float, float]] = msgspec.field(default_factory=dict)

    def __post_init__(self) -> None:
        for key, (lo, hi) in self.tuning.items():
            if not key.startswith("weights."):
                raise ValueError(f"tuning key {key!r}: only MPC weights (weights.*) are live-tunable")
            if not lo <= hi:
                raise ValueError(f"tuning {key!r} = [{lo}, {hi}] must have min <= max")


def load_service_settings(path: Path | str | None = None, *, overrides: Iterable[str] = ()) -> ServiceSettings:
    """Load ``configs/service.toml`` (or ``path``) with ``KEY=VALUE`` overrides."""
    path = Path(path) if path is not None else config.config_path("service.toml")
    return config.load(ServiceSettings, path, overrides=overrides)
