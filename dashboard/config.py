"""The dashboard's settings (``configs/dashboard.toml``) and the operator token.

Precedence: the file < CLI overrides (``--set rates.scene_hz=20``) < the
explicit command-line options (``--host``, ``--port``, ``--robot``). The
operator token comes from ``$ARCHER_OPERATOR_TOKEN`` when set, else from the
file's ``operator_token``; with neither, nobody can take operator control
(every browser stays a viewer; E-STOP still works).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any

import msgspec

from core import config
from core.errors import ConfigError
from core.params import LIMITS_PROFILES
from core.topics import validate_robot_id
from dashboard.errors import DashboardError

#: Environment variable holding the operator token.
OPERATOR_TOKEN_ENV = "ARCHER_OPERATOR_TOKEN"
#: Shortest operator token accepted (a guessable token is no gate).
OPERATOR_TOKEN_MIN_LENGTH = 8

Port = Annotated[int, msgspec.Meta(ge=0, le=65535)]
Rate = Annotated[float, msgspec.Meta(gt=0.0, le=240.0)]
PositiveS = Annotated[float, msgspec.Meta(gt=0.0, le=600.0)]


class _Frozen(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Base: immutable, unknown keys rejected."""


class Rates(_Frozen, frozen=True, forbid_unknown_fields=True):
    """Update rates (Hz) and windows (s)."""

    scene_hz: Rate = 30.0
    plots_hz: Rate = 10.0
    window_s: PositiveS = 10.0
    command_timeout_s: PositiveS = 2.0
    verdict_timeout_s: PositiveS = 2.0
    reference_lookahead_s: PositiveS = 20.0


class TuningBound(_Frozen, frozen=True, forbid_unknown_fields=True):
    """A tunable MPC weight's slider: ``min ≤ value ≤ max`` in steps of ``step``."""

    min: float
    max: float
    step: Annotated[float, msgspec.Meta(gt=0.0)]

    def __post_init__(self) -> None:
        if not (math.isfinite(self.min) and math.isfinite(self.max) and self.min < self.max):
            raise ValueError(f"tuning bound [{self.min}, {self.max}] must be finite with min < max")

    def clamp(self, value: float) -> float:
        """``value`` clipped to ``[min, max]`` (non-finite values become ``min``)."""
        if not math.isfinite(value):
            return self.min
        return min(self.max, max(self.min, value))


class DashboardConfig(_Frozen, frozen=True, forbid_unknown_fields=True):
    """``configs/dashboard.toml``."""

    host: str = "127.0.0.1"
    port: Port = 8080
    robot_id: str = "archer"
    limits: str = "sim"
    operator_token: str = ""
    confirm_motion: bool = False
    rates: Rates = Rates()
    tuning: dict[str, TuningBound] = {}

    def __post_init__(self) -> None:
        validate_robot_id(self.robot_id)
        if self.limits not in LIMITS_PROFILES:
            raise ValueError(f"limits {self.limits!r} must be one of {LIMITS_PROFILES}")
        if not self.host:
            raise ValueError("host must not be empty")

    @property
    def confirms_motion(self) -> bool:
        """Whether Flip and trajectories ask for a confirmation: ``confirm_motion``, or the hardware limits."""
        return self.confirm_motion or self.limits == "hardware"


#: Slider resolution when the bounds come from configs/service.toml: (max − min) / SLIDER_STEPS.
SLIDER_STEPS = 200


def service_tuning_bounds() -> dict[str, dict[str, float]]:
    """Slider bounds from the service's live-tuning table (``configs/service.toml`` ``[tuning]``).

    The service is the authority on what may be tuned and within which bounds; the
    dashboard shows the same bounds (weight ``weights.position`` → slider ``position``).
    """
    from service.settings import load_service_settings

    return {
        key.removeprefix("weights."): {"min": lo, "max": hi, "step": (hi - lo) / SLIDER_STEPS}
        for key, (lo, hi) in load_service_settings().tuning.items()
    }


def load_dashboard_config(
    path: Path | str | None = None,
    *,
    overrides: tuple[str, ...] = (),
    host: str | None = None,
    port: int | None = None,
    robot_id: str | None = None,
) -> DashboardConfig:
    """Load ``configs/dashboard.toml`` (or ``path``), apply overrides, then the explicit options."""
    path = Path(path) if path is not None else config.config_path("dashboard.toml")
    table = config.apply_overrides(config.read_toml(path), overrides)
    if "tuning" not in table:
        table["tuning"] = service_tuning_bounds()
    explicit: dict[str, Any] = {"host": host, "port": port, "robot_id": robot_id}
    table.update({k: v for k, v in explicit.items() if v is not None})
    return config.convert(table, DashboardConfig, source=str(path))


def resolve_operator_token(cfg: DashboardConfig, environ: Mapping[str, str] | None = None) -> str | None:
    """The operator token: ``$ARCHER_OPERATOR_TOKEN``, else ``cfg.operator_token``; None when neither is set.

    Raises :class:`DashboardError` when the token is shorter than
    :data:`OPERATOR_TOKEN_MIN_LENGTH` characters.
    """
    env = os.environ if environ is None else environ
    token = env.get(OPERATOR_TOKEN_ENV) or cfg.operator_token
    if not token:
        return None
    if len(token) < OPERATOR_TOKEN_MIN_LENGTH:
        raise DashboardError(
            f"operator token (from ${OPERATOR_TOKEN_ENV} or operator_token in dashboard.toml) is "
            f"{len(token)} characters; use at least {OPERATOR_TOKEN_MIN_LENGTH}"
        )
    return token


def tuning_defaults(bounds: Mapping[str, TuningBound], mpc_path: Path | str | None = None) -> dict[str, float]:
    """Initial slider values: ``configs/mpc.toml`` ``[weights]`` clamped to the bounds (``min`` when absent)."""
    path = Path(mpc_path) if mpc_path is not None else config.config_path("mpc.toml")
    try:
        weights = config.read_toml(path).get("weights", {})
    except ConfigError:
        weights = {}
    out: dict[str, float] = {}
    for name, bound in bounds.items():
        value = weights.get(name, bound.min)
        out[name] = bound.clamp(float(value)) if isinstance(value, int | float) else bound.min
    return out
