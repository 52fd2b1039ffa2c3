"""A recorded session (MCAP) as the plain time series of :mod:`sim.metrics` (``archer log plot``).

The same arrays a simulated run gives (:class:`~sim.metrics.RunSeries`,
:class:`~sim.metrics.PlanTrace`), so :mod:`sim.plots` draws a recorded session
exactly like ``archer sim run --out``. Reads finished and unfinished files alike
(front to back with :func:`deploy.mcap_tools.stream_messages`); works on the
recorder's files and on ``sim/mcaplog``'s ``run.mcap`` (same channel conventions).

What becomes what (all times are robot time ``t``, s):

- the rows: one per ``truth`` message when the session has any (the twin's
  ground truth: a simulated or HIL session), and then ``state`` (the
  lowlevel's estimate) is the ``est_*`` columns, interpolated onto those
  times; else one per ``state`` message (a hardware session: the estimate is
  the best there is) and no ``est_*``. Rows are sorted by ``t``;
- ``ref_position`` / ``ref_quat_wxyz``: every ``setpoint`` seen on the wire,
  each from the robot time it arrived (its receive time mapped to robot time
  through the rows' own receive times) until the next one: what the service
  was told to follow (whether it accepted it is in ``mpc/stats``). Before the
  first setpoint there is no reference: NaN positions, upright orientation;
- ``wheel_torques``: ``lowlevel/status`` ``wheel_torques`` (the commanded
  torques, 20 Hz), held until the next status; NaN where there is none (a
  ``sim`` log has no lowlevel status). ``saturated``: a torque at its limit;
- limits: the ``robot.toml`` recorded in the session metadata when there is
  one (else ``configs/robot.toml``), with the limits profile of the stack profile
  the session recorded (its embedded ``profiles/<name>.toml``'s ``limits``: hil and
  hardware run ``hardware``), or of a sim log's ``limits``, else ``sim``;
  ``limits=`` overrides it;
- plans: every ``plan`` as a :class:`PlanTrace` delivered at its receive
  time (mapped to robot time); only those computed within ``plan_window`` are
  kept (default: the last :data:`PLAN_WINDOW_S` s of the session, what
  ``plan_vs_executed.png`` shows), so a long session does not hold every horizon.

Payloads that fail to decode are skipped and counted (``decode_errors``).
Raises :class:`~deploy.errors.McapToolError` for a missing, empty or non-MCAP
file, or one without a single ``state`` / ``truth`` message.
"""

from __future__ import annotations

import tomllib
from array import array
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from core import config as core_config
from core.errors import CoreError, WireError
from core.messages import LowlevelStatus, Plan, Setpoint, State, Truth, decode
from core.params import LIMITS_PROFILES, Robot, load_robot, robot_from_table
from core.topics import topic_for_key
from core.trajectory import reference_positions, reference_quats_wxyz
from deploy.errors import McapToolError
from deploy.mcap_stream import Scan, stream_messages
from deploy.recorder import SESSION_METADATA
from sim.metrics import PlanTrace, RunSeries

FloatArray = npt.NDArray[np.float64]

#: Seconds of plans kept when no window is given (the default window of ``plan_vs_executed.png``).
PLAN_WINDOW_S = 1.5
#: Name of the metadata record of a simulated run's log (``sim/mcaplog``).
SIM_METADATA = "archer.sim"
#: Topics read (names of :data:`core.topics.TOPICS`).
USED_TOPICS = ("state", "truth", "lowlevel_status", "plan", "setpoint")
#: Columns of a kinematic row: receive time s, t, position 3, quat 4, velocity 3, angular velocity 3,
#: contact, wheel speeds 3, foot deflection.
_KIN_COLUMNS = 20
_NS = 1e9


@dataclass
class _Kinematics:
    """Rows of ``state`` or ``truth`` messages, flat (:data:`_KIN_COLUMNS` floats per row)."""

    data: array = field(default_factory=lambda: array("d"))

    def add(self, log_s: float, m: State | Truth) -> None:
        self.data.append(log_s)
        self.data.append(m.t)
        self.data.extend(m.position)
        self.data.extend(m.quat_wxyz)
        self.data.extend(m.velocity)
        self.data.extend(m.angular_velocity_body)
        self.data.append(1.0 if m.contact else 0.0)
        self.data.extend(m.wheel_speeds)
        self.data.append(m.foot_deflection)

    def rows(self) -> FloatArray:
        """(n, :data:`_KIN_COLUMNS`) sorted by robot time."""
        rows = np.frombuffer(self.data, dtype=np.float64).reshape(-1, _KIN_COLUMNS)
        return rows[np.argsort(rows[:, 1], kind="stable")]

    def __len__(self) -> int:
        return len(self.data) // _KIN_COLUMNS


@dataclass
class _Robot:
    """Everything read about one robot id."""

    state: _Kinematics = field(default_factory=_Kinematics)
    truth: _Kinematics = field(default_factory=_Kinematics)
    torques: list[tuple[float, tuple[float, float, float]]] = field(default_factory=list)
    setpoints: list[tuple[float, Setpoint]] = field(default_factory=list)
    plans: deque[tuple[float, Plan]] = field(default_factory=deque)
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(USED_TOPICS, 0))
    errors: dict[str, int] = field(default_factory=lambda: dict.fromkeys(USED_TOPICS, 0))


@dataclass(frozen=True)
class SessionSeries:
    """A session as plot-ready series: ``series``, ``plans``, and where they came from.

    ``robot_id`` the robot read; ``rows_from`` "truth" or "state"; ``counts`` /
    ``decode_errors`` messages used / skipped per topic; ``limits`` the limits
    profile of ``series``' torque and speed limits; ``finished`` / ``tail_error``
    as :class:`deploy.mcap_tools.Scan` (an unfinished file is read up to its cut).
    """

    path: Path
    robot_id: str
    series: RunSeries
    plans: list[PlanTrace]
    rows_from: str
    counts: dict[str, int]
    decode_errors: dict[str, int]
    limits: str
    finished: bool
    tail_error: str

    @property
    def title(self) -> str:
        return f"{self.path.stem} ({self.robot_id})"


def load_session_series(
    path: Path | str,
    *,
    robot_id: str | None = None,
    limits: str | None = None,
    plan_window: tuple[float, float] | None = None,
) -> SessionSeries:
    """Read ``path`` into a :class:`SessionSeries` (see the module docstring).

    ``robot_id`` which robot when the file holds several (default: the only one);
    ``limits`` the limits profile (default: inferred); ``plan_window`` robot
    times (s) whose plans are kept (default: the last :data:`PLAN_WINDOW_S` s).
    """
    src = Path(path)
    if src.is_file() and src.stat().st_size == 0:
        raise McapToolError(f"{src}: empty file (0 bytes), not an MCAP session")
    if limits is not None and limits not in LIMITS_PROFILES:
        raise McapToolError(f"limits profile {limits!r}: unknown; have {list(LIMITS_PROFILES)}")
    scan = Scan(src, 0)
    robots: dict[str, _Robot] = {}
    for channel, msg in stream_messages(src, scan):
        match = topic_for_key(channel.topic)
        if match is None or match[1].name not in USED_TOPICS:
            continue
        rid, topic = match
        if robot_id is not None and rid != robot_id:
            continue
        acc = robots.setdefault(rid, _Robot())
        _ingest(acc, topic.name, msg.data, msg.log_time / _NS, plan_window)
    with_rows = sorted(r for r, acc in robots.items() if len(acc.state) or len(acc.truth))
    if not with_rows:
        which = f" for robot {robot_id!r}" if robot_id is not None else ""
        cut = f" (the file is cut: {scan.tail_error})" if scan.tail_error else ""
        raise McapToolError(f"{src}: no state or truth messages{which}: nothing to plot{cut}")
    if len(with_rows) > 1:
        raise McapToolError(f"{src}: holds robots {with_rows}; choose one with --robot")
    rid = with_rows[0]
    acc = robots[rid]
    profile = limits or _inferred_limits(scan)
    robot = _session_robot(scan, profile)
    series, plans = _build(acc, robot, plan_window)
    return SessionSeries(
        path=src,
        robot_id=rid,
        series=series,
        plans=plans,
        rows_from="truth" if len(acc.truth) else "state",
        counts=dict(acc.counts),
        decode_errors={k: v for k, v in acc.errors.items() if v},
        limits=profile,
        finished=scan.finished,
        tail_error=scan.tail_error,
    )


def _ingest(acc: _Robot, name: str, data: bytes, log_s: float, plan_window: tuple[float, float] | None) -> None:
    try:
        if name == "state":
            acc.state.add(log_s, decode(data, State))
        elif name == "truth":
            acc.truth.add(log_s, decode(data, Truth))
        elif name == "lowlevel_status":
            status = decode(data, LowlevelStatus)
            acc.torques.append((status.t, status.wheel_torques))
        elif name == "setpoint":
            acc.setpoints.append((log_s, decode(data, Setpoint)))
        else:
            plan = decode(data, Plan)
            if plan_window is None:
                acc.plans.append((log_s, plan))
                while acc.plans and acc.plans[0][1].t < plan.t - PLAN_WINDOW_S:
                    acc.plans.popleft()
            elif plan_window[0] <= plan.t <= plan_window[1]:
                acc.plans.append((log_s, plan))
    except WireError:
        acc.errors[name] += 1
        return
    acc.counts[name] += 1


def _inferred_limits(scan: Scan) -> str:
    for meta in scan.metadata:
        if meta.name == SESSION_METADATA and (recorded := _profile_limits(meta.metadata)) is not None:
            return recorded
        if meta.name == SESSION_METADATA and meta.metadata.get("profile") == "hardware":
            return "hardware"
        if meta.name == SIM_METADATA and meta.metadata.get("limits") in LIMITS_PROFILES:
            return meta.metadata["limits"]
    return "sim"


def _profile_limits(metadata: Mapping[str, str]) -> str | None:
    """The ``limits`` of the stack profile the session recorded (its embedded ``profiles/<name>.toml``: the
    profile decides every process's limits), or None when the session did not record one."""
    text = metadata.get(f"config:profiles/{metadata.get('profile', '')}.toml")
    if not text:
        return None
    try:
        limits = tomllib.loads(text).get("limits")
    except tomllib.TOMLDecodeError:
        return None
    return limits if limits in LIMITS_PROFILES else None


def _session_robot(scan: Scan, profile: str) -> Robot:
    """The robot of the ``robot.toml`` recorded in the session metadata, else of ``configs/robot.toml``."""
    for meta in scan.metadata:
        text = meta.metadata.get("config:robot.toml") if meta.name == SESSION_METADATA else None
        if text is None:
            continue
        try:
            return robot_from_table(tomllib.loads(text), profile, source=f"{scan.path} (recorded robot.toml)")
        except (tomllib.TOMLDecodeError, CoreError, ValueError):
            break
    try:
        return load_robot(profile)
    except CoreError as exc:
        raise McapToolError(f"{scan.path}: cannot load the robot limits ({core_config.config_dir()}): {exc}") from None


def _to_robot_time(log_s: FloatArray | float, rows: FloatArray) -> FloatArray:
    """Receive times (s) → robot time, through the rows' (receive time, t) pairs."""
    order = np.argsort(rows[:, 0], kind="stable")
    return np.interp(log_s, rows[order, 0], rows[order, 1])


def _build(acc: _Robot, robot: Robot, plan_window: tuple[float, float] | None) -> tuple[RunSeries, list[PlanTrace]]:
    primary = acc.truth.rows() if len(acc.truth) else acc.state.rows()
    t = np.ascontiguousarray(primary[:, 1])
    est: dict[str, Any] = {}
    if len(acc.truth) and len(acc.state):
        s = acc.state.rows()
        est = {
            "est_position": _interp_columns(t, s[:, 1], s[:, 2:5]),
            "est_quat_wxyz": _normalized(_interp_columns(t, s[:, 1], _same_hemisphere(s[:, 5:9]))),
            "est_velocity": _interp_columns(t, s[:, 1], s[:, 9:12]),
        }
    torque_limit = float(robot.limits.wheel_torque_max)
    torques = _held_torques(t, acc.torques)
    with np.errstate(invalid="ignore"):
        saturated = np.any(np.abs(torques) >= torque_limit * (1.0 - 1e-9), axis=1)
    ref_position, ref_quat = _reference(t, acc.setpoints, primary)
    series = RunSeries(
        t=t,
        position=np.ascontiguousarray(primary[:, 2:5]),
        quat_wxyz=np.ascontiguousarray(primary[:, 5:9]),
        velocity=np.ascontiguousarray(primary[:, 9:12]),
        angular_velocity_body=np.ascontiguousarray(primary[:, 12:15]),
        contact=primary[:, 15] > 0.5,
        ref_position=ref_position,
        ref_quat_wxyz=ref_quat,
        wheel_torques=torques,
        saturated=saturated,
        wheel_speeds=np.ascontiguousarray(primary[:, 16:19]),
        foot_deflection=np.ascontiguousarray(primary[:, 19]),
        torque_limit=torque_limit,
        wheel_speed_limit=float(robot.limits.wheel_speed_max),
        **est,
    )
    lo, hi = plan_window if plan_window is not None else (float(t[-1]) - PLAN_WINDOW_S, float(t[-1]))
    plans = [
        PlanTrace(
            t=p.t,
            t_delivered=float(_to_robot_time(log_s, primary)),
            times=np.asarray(p.times, dtype=np.float64),
            positions=np.asarray(p.positions, dtype=np.float64),
            quats_wxyz=np.asarray(p.quats_wxyz, dtype=np.float64),
            modes=tuple(p.modes),
        )
        for log_s, p in acc.plans
        if lo <= p.t <= hi
    ]
    return series, plans


def _interp_columns(t: FloatArray, ts: FloatArray, values: FloatArray) -> FloatArray:
    return np.column_stack([np.interp(t, ts, values[:, j]) for j in range(values.shape[1])])


def _same_hemisphere(quats: FloatArray) -> FloatArray:
    q = np.array(quats, dtype=np.float64)
    flip = np.cumsum(np.concatenate(([0], (np.einsum("ij,ij->i", q[1:], q[:-1]) < 0.0).astype(np.int64)))) % 2
    q[flip == 1] *= -1.0
    return q


def _normalized(quats: FloatArray) -> FloatArray:
    return quats / np.linalg.norm(quats, axis=1, keepdims=True)


def _held_torques(t: FloatArray, samples: Sequence[tuple[float, tuple[float, float, float]]]) -> FloatArray:
    """The wheel torques (n, 3) held from each status until the next; NaN before the first (or without any)."""
    out = np.full((t.size, 3), np.nan)
    if not samples:
        return out
    ordered = sorted(samples, key=lambda s: s[0])
    times = np.array([s[0] for s in ordered])
    values = np.array([s[1] for s in ordered], dtype=np.float64)
    idx = np.searchsorted(times, t, side="right") - 1
    have = idx >= 0
    out[have] = values[idx[have]]
    return out


def _reference(
    t: FloatArray, setpoints: Sequence[tuple[float, Setpoint]], rows: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Reference xy (n, 2) and orientation (n, 4) from the setpoints seen, each from its arrival."""
    ref_position = np.full((t.size, 2), np.nan)
    ref_quat = np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (t.size, 1))
    if not setpoints:
        return ref_position, ref_quat
    ordered = sorted(setpoints, key=lambda s: s[0])
    starts = _to_robot_time(np.array([s[0] for s in ordered]), rows)
    piece = np.searchsorted(starts, t, side="right") - 1
    for i, (_, sp) in enumerate(ordered):
        mask = piece == i
        if np.any(mask):
            ref_position[mask] = reference_positions(sp, t[mask])
            ref_quat[mask] = reference_quats_wxyz(sp, t[mask])
    return ref_position, ref_quat
