"""The MPC optimizer's configuration, loaded from ``configs/mpc.toml``.

:class:`MpcConfig` is a frozen :class:`msgspec.Struct`; unknown keys, wrong
types and out-of-range values raise :class:`core.errors.ConfigError` naming the
key path (e.g. ``$.weights.position``). The struct defaults are the paper's Table I
(and 0 for the weights the paper does not have); ``configs/mpc.toml`` ships the
measured deviations (documented there with their numbers).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec

from core import config
from core.messages import PLAN_HORIZON_MAX

Positive = Annotated[float, msgspec.Meta(gt=0.0)]
NonNegative = Annotated[float, msgspec.Meta(ge=0.0)]
Seconds = Annotated[float, msgspec.Meta(gt=0.0, le=10.0)]


class _Frozen(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Base: immutable, unknown keys rejected."""


class ScheduleConfig(_Frozen, frozen=True, forbid_unknown_fields=True):
    """Mode-schedule settings (s).

    ``ground_duration`` is ``"spring"`` (stance time from the spring–mass phase of
    the predicted touchdown state, ≈ π√(m/k)) or a fixed stance time in seconds.
    """

    dt_flight: Annotated[float, msgspec.Meta(gt=0.0, le=0.1)] = 0.01
    dt_ground: Annotated[float, msgspec.Meta(gt=0.0, le=0.1)] = 0.001
    ground_duration: Literal["spring"] | Seconds = "spring"
    next_touchdown_s: Seconds = 0.3
    min_step_s: Annotated[float, msgspec.Meta(gt=0.0, le=0.01)] = 1e-4


class Weights(_Frozen, frozen=True, forbid_unknown_fields=True):
    """Diagonal stage weights Q (terminal V = Q) and the input weight R.

    Position and linear-velocity errors are weighted in the world frame with a
    separate vertical weight (the hop height is not controlled by the wheels).
    ``wheel_speed`` weighs the wheel rates θ̇ (target 0: it keeps the wheels'
    momentum from winding up), ``foot_velocity`` the foot rate ℓ̇ (target 0),
    ``angular_momentum`` the robot's angular momentum about its centre of mass
    (N·m·s; target: the reference body rate with the wheels at rest).
    """

    position: NonNegative = 10.0
    position_z: NonNegative = 0.0
    orientation: NonNegative = 10.0
    velocity: NonNegative = 1.0
    velocity_z: NonNegative = 0.0
    angular_velocity: NonNegative = 0.01
    wheel_speed: NonNegative = 0.0
    foot_velocity: NonNegative = 0.0
    angular_momentum: NonNegative = 0.0
    input: Positive = 0.001


class OsqpConfig(_Frozen, frozen=True, forbid_unknown_fields=True):
    """OSQP 1.1 settings passed to ``OSQP.setup`` (same names)."""

    eps_abs: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 1e-6
    eps_rel: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 1e-6
    max_iter: Annotated[int, msgspec.Meta(ge=1, le=1_000_000)] = 4000
    polishing: bool = False
    warm_starting: bool = True
    adaptive_rho: bool = True
    check_termination: Annotated[int, msgspec.Meta(ge=1)] = 5
    #: Ruiz equilibration passes; None: the formulation's default (``QP_SCALING``).
    scaling: Annotated[int, msgspec.Meta(ge=0, le=100)] | None = None

    def settings(self) -> dict[str, Any]:
        """The keyword arguments for ``osqp.OSQP().setup`` (verbose off; no ``scaling`` key
        when it is None)."""
        settings: dict[str, Any] = {
            "eps_abs": self.eps_abs,
            "eps_rel": self.eps_rel,
            "max_iter": self.max_iter,
            "polishing": self.polishing,
            "warm_starting": self.warm_starting,
            "adaptive_rho": self.adaptive_rho,
            "check_termination": self.check_termination,
            "verbose": False,
        }
        if self.scaling is not None:
            settings["scaling"] = self.scaling
        return settings


class MpcConfig(_Frozen, frozen=True, forbid_unknown_fields=True):
    """Everything the optimizer layer (schedule, QP, SQP) needs besides the robot."""

    horizon: Annotated[int, msgspec.Meta(ge=1, le=PLAN_HORIZON_MAX)] = 20  # a plan carries N + 1 knots
    sqp_iterations: Annotated[int, msgspec.Meta(ge=1, le=20)] = 2
    rate_hz: Annotated[float, msgspec.Meta(gt=0.0, le=2000.0)] = 100.0
    deadline_s: Seconds = 0.03
    discretization: Literal["expm", "euler"] = "expm"
    chart: Literal["per_node", "single"] = "per_node"
    formulation: Literal["condensed", "sparse"] = "condensed"
    rollout: Literal["native", "python"] = "native"
    #: the screened QP solved by one call into the kernel library, on the osqp package's own
    #: compiled OSQP (:mod:`service.native_osqp`); False, or the kernel or the extension missing:
    #: the osqp Python API (:class:`service.qp_solver.ScreenedQpSolver`, the reference).
    native_osqp: bool = True
    wheel_speed_constraints: bool = True
    #: m; > 0: each node's horizontal position target is at most this far from the measured
    #: position (:func:`service.reference.clamp_horizontal`); 0: the reference as sampled.
    position_error_max_m: NonNegative = 0.0
    schedule: ScheduleConfig = msgspec.field(default_factory=ScheduleConfig)
    weights: Weights = msgspec.field(default_factory=Weights)
    osqp: OsqpConfig = msgspec.field(default_factory=OsqpConfig)

    def plan_deadline(self, state_t: float, since_state_s: float) -> float:
        """A plan's ``deadline`` (robot time, s): usable until ``deadline_s`` after it is published,
        ``state_t + max(0, since_state_s) + deadline_s`` — the state's time plus the time from that
        state to the plan's publication (robot time ≈ the state's ``t`` plus that delay), not
        ``deadline_s`` after the state it started from."""
        return state_t + max(0.0, since_state_s) + self.deadline_s


def load_mpc_config(
    path: Path | str | None = None,
    *,
    overlay: Mapping[str, Any] | None = None,
    overrides: Iterable[str] = (),
) -> MpcConfig:
    """Load ``configs/mpc.toml`` (or ``path``) with an optional overlay and ``KEY=VALUE`` overrides."""
    path = Path(path) if path is not None else config.config_path("mpc.toml")
    return config.load(MpcConfig, path, overlay=overlay, overrides=overrides)
