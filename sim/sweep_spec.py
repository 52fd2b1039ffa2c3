"""Sweep files (``configs/sweeps/*.toml``): which points ``archer sim sweep`` runs.

A sweep is a base scenario and axes over its parameters; every point is one
``archer sim run`` of the scenario with that point's values. Tables:

- ``[sweep]``: ``name``; ``scenario`` (the base scenario file, relative to the sweep
  file); ``mode`` ``"grid"`` (every combination of the axes' values) or ``"random"``
  (``samples`` points drawn with ``seed``); ``delay`` (``"fixed:MS"``: deterministic
  per point, the default ``fixed:10``; or ``"measured"``); ``duration`` (s, optional
  override of the scenario's); ``controller`` (``"mpc"`` | ``"lowlevel_only"``).
- ``[push]``: the defaults of the push a point adds when it has an ``impulse_ns``:
  ``duration`` (s the force lasts), ``phase`` (``"liftoff"`` | ``"apex"`` |
  ``"touchdown"`` | ``"mid_stance"``, :mod:`sim.phases`), ``after`` (s: the first such
  event at or after it), ``delay`` (s after the event). The scenario's own
  ``[[disturbances]]`` are kept unless ``keep_disturbances = false``.
- ``[axes]``: parameter → values. Grid: a list of values. Random: a list (drawn
  uniformly among them) or ``{min, max}`` (uniform in [min, max]; integers for ``seed``).

Parameters (axis names):

- ``impulse_ns`` (N·s, the push: force ``impulse / duration`` along ``direction_deg``),
  ``direction_deg`` (deg in the world xy plane from +x towards +y), ``phase``,
  ``push_after_s``, ``push_delay_s``, ``push_duration_s`` (override ``[push]``);
- ``seed`` (the scenario's seed: sensor noise);
- ``model_error.KEY``, ``sensors.KEY``, ``initial.KEY``, ``scenario.KEY``: scenario keys
  (:mod:`sim.scenario`), e.g. ``model_error.spring_stiffness_scale``, ``sensors.mocap_latency``;
- ``mpc.KEY``: a ``configs/mpc.toml`` key (``mpc.rate_hz``, ``mpc.horizon``, ``mpc.weights.position``);
- ``lowlevel.KEY``: a ``configs/lowlevel.toml`` key (``lowlevel.rate_hz``).

Every point is validated before the first one runs (a bad value raises
:class:`SweepError` naming the point and the key).
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec
import numpy as np

from core import config as core_config
from core.errors import ConfigError
from lowlevel.config import LowlevelConfig, load_lowlevel_config
from service.config import MpcConfig, load_mpc_config
from sim.errors import SimError
from sim.harness import CONTROLLERS, ControllerKind, DelayModel
from sim.phases import PHASES, Phase
from sim.scenario import Scenario, parse_scenario

#: Axis names that shape the push (not scenario keys).
PUSH_AXES = ("impulse_ns", "direction_deg", "phase", "push_after_s", "push_delay_s", "push_duration_s")
#: Prefixes of axis names that are scenario table keys.
SCENARIO_PREFIXES = ("model_error.", "sensors.", "initial.", "scenario.")
Value = float | int | str | bool


class SweepError(SimError, ValueError):
    """A sweep file or one of its points is invalid; the message names the file, point and key."""


class _Frozen(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Base: immutable, unknown keys rejected."""


class SweepHeader(_Frozen, frozen=True, forbid_unknown_fields=True):
    """``[sweep]``: name, base scenario file, mode, random samples and seed, delay, duration override."""

    name: Annotated[str, msgspec.Meta(min_length=1, max_length=200, pattern=r"^[A-Za-z0-9_.-]+$")]
    scenario: Annotated[str, msgspec.Meta(min_length=1)]
    mode: Literal["grid", "random"] = "grid"
    samples: Annotated[int, msgspec.Meta(ge=0, le=1_000_000)] = 0
    seed: Annotated[int, msgspec.Meta(ge=0, le=2**32 - 1)] = 0
    delay: str = "fixed:10"
    duration: Annotated[float, msgspec.Meta(gt=0.0, le=3600.0)] | None = None
    controller: ControllerKind = "mpc"


class PushDefaults(_Frozen, frozen=True, forbid_unknown_fields=True):
    """``[push]``: force ``duration`` s, trigger ``phase``, ``after`` s, ``delay`` s; keep the scenario's pushes."""

    duration: Annotated[float, msgspec.Meta(gt=0.0, le=60.0)] = 0.1
    phase: Phase = "apex"
    after: Annotated[float, msgspec.Meta(ge=0.0, le=3600.0)] = 2.0
    delay: Annotated[float, msgspec.Meta(ge=0.0, le=60.0)] = 0.0
    keep_disturbances: bool = True


class SweepFile(_Frozen, frozen=True, forbid_unknown_fields=True):
    """A whole sweep file (see the module docstring); ``axes`` is checked by :func:`expand`."""

    sweep: SweepHeader
    push: PushDefaults = msgspec.field(default_factory=PushDefaults)
    axes: dict[str, Any] = msgspec.field(default_factory=dict)


@dataclass(frozen=True)
class PointTask:
    """One point, ready to run anywhere: its index, parameter values, and everything the worker needs
    (the validated scenario and configs; no file is read on the worker)."""

    index: int
    params: dict[str, Value]
    scenario: Scenario
    mpc_config: MpcConfig
    lowlevel_config: LowlevelConfig
    controller: ControllerKind
    delay: str
    push_force_n: float | None


@dataclass(frozen=True)
class Sweep:
    """A loaded sweep: the file's struct, the base scenario table, its hash and its points' parameters."""

    path: Path
    spec: SweepFile
    base_table: dict[str, Any]
    hash: str
    points: tuple[dict[str, Value], ...]

    @property
    def name(self) -> str:
        """The sweep's name."""
        return self.spec.sweep.name

    @property
    def axes(self) -> tuple[str, ...]:
        """The parameter names, in the file's order."""
        return tuple(self.spec.axes)


def _check_axis_name(name: str) -> None:
    if name in PUSH_AXES or name == "seed":
        return
    if name.startswith((*SCENARIO_PREFIXES, "mpc.", "lowlevel.")) and "." in name and not name.endswith("."):
        return
    raise SweepError(
        f"axis {name!r}: unknown parameter; expected one of {', '.join(PUSH_AXES)}, seed, or a key "
        f"under {', '.join(p + '*' for p in (*SCENARIO_PREFIXES, 'mpc.', 'lowlevel.'))}"
    )


def _scalar(name: str, value: object) -> Value:
    if isinstance(value, bool | int | str) or (isinstance(value, float) and math.isfinite(value)):
        return value
    raise SweepError(f"axis {name!r}: value {value!r} is not a finite number, a string or a bool")


def _grid(axes: dict[str, Any]) -> list[dict[str, Value]]:
    values: list[list[Value]] = []
    for name, vals in axes.items():
        if not isinstance(vals, list) or not vals:
            raise SweepError(f"axis {name!r}: a grid axis is a non-empty list of values, got {vals!r}")
        values.append([_scalar(name, v) for v in vals])
    return [dict(zip(axes, combo, strict=True)) for combo in itertools.product(*values)]


def _random(axes: dict[str, Any], samples: int, seed: int) -> list[dict[str, Value]]:
    if samples < 1:
        raise SweepError("mode = 'random' needs samples >= 1 (points to draw)")
    rng = np.random.default_rng(seed)
    points: list[dict[str, Value]] = [{} for _ in range(samples)]
    for name, vals in axes.items():
        if isinstance(vals, list) and vals:
            choices = [_scalar(name, v) for v in vals]
            for p, i in zip(points, rng.integers(0, len(choices), samples), strict=True):
                p[name] = choices[int(i)]
        elif isinstance(vals, dict) and set(vals) == {"min", "max"}:
            lo, hi = (_scalar(name, vals[k]) for k in ("min", "max"))
            if isinstance(lo, str | bool) or isinstance(hi, str | bool) or not lo <= hi:
                raise SweepError(f"axis {name!r}: {{min, max}} must be numbers with min <= max, got {vals!r}")
            if name == "seed" or (isinstance(lo, int) and isinstance(hi, int)):
                drawn: list[Value] = [int(v) for v in rng.integers(int(lo), int(hi) + 1, samples)]
            else:
                drawn = [float(v) for v in rng.uniform(float(lo), float(hi), samples)]
            for p, v in zip(points, drawn, strict=True):
                p[name] = v
        else:
            raise SweepError(f"axis {name!r}: a random axis is a list (choices) or {{min, max}}, got {vals!r}")
    return points


def expand(spec: SweepFile) -> tuple[dict[str, Value], ...]:
    """The points' parameter values: the grid's combinations or the random draws (axis order kept)."""
    for name in spec.axes:
        _check_axis_name(name)
    if spec.sweep.mode == "grid":
        if spec.sweep.samples:
            raise SweepError("samples goes with mode = 'random'; a grid runs every combination")
        return tuple(_grid(spec.axes)) if spec.axes else ({},)
    return tuple(_random(spec.axes, spec.sweep.samples, spec.sweep.seed))


def file_hash(*blobs: bytes) -> str:
    """The first 16 hex digits of the SHA-256 of the sweep file's (and its scenario's) bytes."""
    h = hashlib.sha256()
    for b in blobs:
        h.update(len(b).to_bytes(8, "little"))
        h.update(b)
    return h.hexdigest()[:16]


def load_sweep(path: Path | str) -> Sweep:
    """Read and validate a sweep file and its base scenario; expand its points.

    Raises:
        SweepError: the file, its scenario, an axis or a point is invalid (``ConfigError`` texts included).
    """
    path = Path(path)
    try:
        spec = core_config.convert(core_config.read_toml(path), SweepFile, source=str(path))
        scenario_path = (path.parent / spec.sweep.scenario).resolve()
        base_table = core_config.read_toml(scenario_path)
        parse_scenario(base_table, source=str(scenario_path))
        DelayModel.parse(spec.sweep.delay)
    except (ConfigError, SimError) as exc:
        raise SweepError(str(exc)) from None
    if spec.sweep.controller not in CONTROLLERS:
        raise SweepError(f"{path}: controller {spec.sweep.controller!r}: expected one of {CONTROLLERS}")
    try:
        points = expand(spec)
    except SweepError as exc:
        raise SweepError(f"{path}: {exc}") from None
    digest = file_hash(path.read_bytes(), scenario_path.read_bytes())
    return Sweep(path, spec, base_table, digest, points)


def _toml_value(value: Value) -> str:
    return json.dumps(value)  # JSON scalars are TOML scalars (strings quoted, numbers, true/false)


def push_force(impulse_ns: float, duration_s: float, direction_deg: float) -> tuple[float, float, float]:
    """The world force (N) of an impulse (N·s) over ``duration_s`` s along ``direction_deg`` in the xy plane."""
    magnitude = impulse_ns / duration_s
    a = math.radians(direction_deg)
    return (magnitude * math.cos(a), magnitude * math.sin(a), 0.0)


def _number(index: int, name: str, value: Value) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise SweepError(f"point {index}: {name} = {value!r} must be a number")
    return float(value)


def point_table(sweep: Sweep, index: int, params: dict[str, Value]) -> tuple[dict[str, Any], float | None]:
    """The scenario table of a point and its push's force magnitude (N; ``None`` without a push)."""
    spec = sweep.spec
    table = copy.deepcopy(sweep.base_table)
    push = spec.push
    if not push.keep_disturbances:
        table.pop("disturbances", None)
    overrides = [f"{k}={_toml_value(v)}" for k, v in params.items() if k.startswith(SCENARIO_PREFIXES)]
    if "seed" in params:
        overrides.append(f"scenario.seed={_toml_value(params['seed'])}")
    if spec.sweep.duration is not None:
        overrides.append(f"scenario.duration={spec.sweep.duration!r}")
    table = core_config.apply_overrides(table, overrides)
    unused = [k for k in ("direction_deg", "phase", "push_after_s", "push_delay_s", "push_duration_s") if k in params]
    if "impulse_ns" not in params:
        if unused:
            raise SweepError(f"point {index}: {', '.join(unused)} shape a push; add an impulse_ns axis")
        return table, None
    duration = _number(index, "push_duration_s", params.get("push_duration_s", push.duration))
    impulse = _number(index, "impulse_ns", params["impulse_ns"])
    direction = _number(index, "direction_deg", params.get("direction_deg", 0.0))
    phase = params.get("phase", push.phase)
    if phase not in PHASES:
        raise SweepError(f"point {index}: phase = {phase!r}; expected one of {', '.join(PHASES)}")
    if duration <= 0.0 or impulse < 0.0:
        raise SweepError(f"point {index}: impulse_ns must be >= 0 and push_duration_s > 0 (got {impulse}, {duration})")
    entry = {
        "phase": phase,
        "after": _number(index, "push_after_s", params.get("push_after_s", push.after)),
        "delay": _number(index, "push_delay_s", params.get("push_delay_s", push.delay)),
        "duration": duration,
        "force": list(push_force(impulse, duration, direction)),
    }
    table["disturbances"] = [*table.get("disturbances", []), entry]
    return table, impulse / duration


def build_task(sweep: Sweep, index: int, params: dict[str, Value]) -> PointTask:
    """A point's validated :class:`PointTask` (:class:`SweepError` naming the point and key otherwise)."""
    table, force_n = point_table(sweep, index, params)
    mpc = [f"{k.removeprefix('mpc.')}={_toml_value(v)}" for k, v in params.items() if k.startswith("mpc.")]
    lowlevel = [f"{k}={_toml_value(v)}" for k, v in params.items() if k.startswith("lowlevel.")]
    try:
        scenario = parse_scenario(table, source=f"{sweep.path} point {index} {params}")
        mpc_config = load_mpc_config(overrides=mpc)
        lowlevel_config = load_lowlevel_config(overrides=lowlevel)
    except ConfigError as exc:
        raise SweepError(f"point {index} {params}: {exc}") from None
    header = sweep.spec.sweep
    return PointTask(index, params, scenario, mpc_config, lowlevel_config, header.controller, header.delay, force_n)


def build_tasks(sweep: Sweep) -> list[PointTask]:
    """Every point's task, validated before any runs."""
    return [build_task(sweep, i, p) for i, p in enumerate(sweep.points)]
