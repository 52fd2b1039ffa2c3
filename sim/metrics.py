r"""Metrics of a closed-loop run, from plain time series (the contract keys of docs/scenarios.md).

Everything here takes numpy arrays (:class:`RunSeries`), not harness objects, so
the same code scores a simulated run and a recorded session. Definitions (t in
s, positions m, angles deg):

- ``fell``: the torso origin below :data:`FALL_HEIGHT_M` (0.15 m), or its tilt
  (angle between body z and world z) above :data:`FALL_TILT_DEG` (60°). During a
  flip the tilt test is suspended from the flip's start for
  ``FLIP_DURATION_S + FLIP_GRACE_S`` (the torso is *meant* to turn over); the
  height test never is. ``t_fell``: the first such time (``null`` if none).
- ``duration``: simulated time covered by the series (the run stops at a fall).
- ``hops``: completed flight phases: begun by a lift-off, ended by a touchdown
  (a flight cut by the end of the run does not count). Contact is the
  twin's foot contact; flight runs shorter than :data:`MIN_FLIGHT_S` (foot
  chatter at touchdown) count as stance. The initial drop is not a hop.
- ``apex_height_mean`` / ``apex_height_std``: the highest torso z of each hop
  whose apex is after the settling time :data:`SETTLE_S` (2 s; all hops when
  none is), population std; ``null`` without hops.
- ``xy_rmse``: RMS of the horizontal distance to the reference over samples
  after :data:`SETTLE_S` (all samples if the run is shorter);
  ``xy_final_error``: the distance at the last sample.
- ``max_tilt_deg``: the largest tilt outside a flip's suspended window.
- ``flip_completed`` (flip scenarios; ``null`` otherwise): the body z axis,
  projected on the plane normal to the flip axis (body y for pitch, x for roll,
  taken at the flip's start heading), turned (unwrapped angle) through at least
  :data:`FLIP_MIN_ANGLE_DEG` (330°) from its value at the flip start; after that
  a touchdown followed, tilted at most :data:`FLIP_LANDING_TILT_DEG` (20°); the run
  did not fall; and it kept hopping: at least :data:`FLIP_AFTER_HOPS` hops started
  after that touchdown and the series extends at least :data:`FLIP_AFTER_S` (5 s) past it.
  The flip's start is the turn's observed start (the lift-off the flip timer chose,
  :class:`core.trajectory.FlipTimer`), which is also where the tilt test's suspension
  begins.

Flip scenarios get more keys after the contract ones (:data:`FLIP_KEYS`, from
:func:`flip_details`): ``flip_t_start`` (s, ``null`` if the turn never started),
``flip_turned_deg`` (the unwrapped angle turned from the start to the landing, or to the
end of the series without one), ``flip_t_landing`` (s, the first touchdown after 330°,
``null`` without one), ``flip_landing_tilt_deg`` (tilt at that touchdown),
``flip_landed_upright`` (that tilt ≤ 20°), ``flip_hops_after`` (hops started after the
landing), ``flip_wheel_speed_max`` (rad/s, the largest wheel speed from the start to the
landing).
- ``mpc_solve_ms_p50`` / ``_p99``: percentiles of the measured MPC update times
  (``null`` without an MPC); ``qp_failures``: MPC updates whose QP failed
  (status ``shifted``, ``fallback`` or ``partial``);
  ``torque_saturation_fraction``: fraction of controller steps with a wheel
  torque at its limit; ``realtime_factor``: simulated / wall-clock time.
- ``refused``: why the scenario's trajectory request was refused
  (:meth:`service.settings.SetpointSettings.refusal` with the run's robot, as the service
  refuses it: e.g. a flip its limits cannot fly), ``null`` when it was accepted. A refused
  request is never attempted: the robot holds its initial position, and a refused flip
  reports ``flip_completed`` false with ``flip_t_start`` null.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from core.so3 import quat_to_matrix_wxyz
from core.trajectory import FLIP_DURATION_S

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

#: The metrics JSON keys, in the order they are printed (the contract of docs/scenarios.md).
METRIC_KEYS = (
    "fell",
    "t_fell",
    "duration",
    "hops",
    "apex_height_mean",
    "apex_height_std",
    "xy_rmse",
    "xy_final_error",
    "max_tilt_deg",
    "flip_completed",
    "mpc_solve_ms_p50",
    "mpc_solve_ms_p99",
    "qp_failures",
    "torque_saturation_fraction",
    "realtime_factor",
    "refused",
    "supervisor_transitions",
)

FALL_HEIGHT_M = 0.15
FALL_TILT_DEG = 60.0
SETTLE_S = 2.0
MIN_FLIGHT_S = 0.03
FLIP_GRACE_S = 1.0
FLIP_MIN_ANGLE_DEG = 330.0
FLIP_AFTER_S = 5.0
FLIP_AFTER_HOPS = 3
FLIP_LANDING_TILT_DEG = 20.0
#: The extra metrics keys of flip scenarios, printed after :data:`METRIC_KEYS`.
FLIP_KEYS = (
    "flip_t_start",
    "flip_turned_deg",
    "flip_t_landing",
    "flip_landing_tilt_deg",
    "flip_landed_upright",
    "flip_hops_after",
    "flip_wheel_speed_max",
)
#: Plan statuses that mean a QP of the update failed.
FAILED_STATUSES = frozenset({"shifted", "fallback", "partial"})


@dataclass(frozen=True)
class FlipSpec:
    """A flip of the reference: about ``axis`` starting at absolute time ``t_start`` (s)."""

    axis: Literal["roll", "pitch"]
    t_start: float

    @property
    def tilt_window(self) -> tuple[float, float]:
        """The times (s) during which the fall-by-tilt test is suspended."""
        return self.t_start, self.t_start + FLIP_DURATION_S + FLIP_GRACE_S


@dataclass(frozen=True)
class PlanTrace:
    """One MPC plan: computed from the state at ``t`` (s), delivered at ``t_delivered`` (s);
    knot ``times`` (N+1) s, ``positions`` (N+1, 3) world m, ``quats_wxyz`` (N+1, 4), ``modes``."""

    t: float
    t_delivered: float
    times: FloatArray
    positions: FloatArray
    quats_wxyz: FloatArray
    modes: tuple[str, ...]


@dataclass(frozen=True)
class RunSeries:
    """A run as time series, one row per sample time ``t`` (n,) s.

    ``position`` (n, 3) world m, ``quat_wxyz`` (n, 4), ``velocity`` (n, 3) world
    m/s, ``angular_velocity_body`` (n, 3) rad/s, ``contact`` (n,) of the robot
    (the twin's truth, or the best available state of a recorded session);
    ``est_*`` the controller's estimate (``None`` if not recorded); ``ref_position``
    (n, 2) world m and ``ref_quat_wxyz`` (n, 4) the reference; ``wheel_torques``
    (n, 3) N·m applied, ``saturated`` (n,) a wheel torque at its limit;
    ``wheel_speeds`` (n, 3) rad/s; ``foot_deflection`` (n,) m; the limits
    ``torque_limit`` N·m and ``wheel_speed_limit`` rad/s.
    """

    t: FloatArray
    position: FloatArray
    quat_wxyz: FloatArray
    velocity: FloatArray
    angular_velocity_body: FloatArray
    contact: BoolArray
    ref_position: FloatArray
    ref_quat_wxyz: FloatArray
    wheel_torques: FloatArray
    saturated: BoolArray
    wheel_speeds: FloatArray
    foot_deflection: FloatArray
    torque_limit: float
    wheel_speed_limit: float
    est_position: FloatArray | None = None
    est_quat_wxyz: FloatArray | None = None
    est_velocity: FloatArray | None = None


def tilt_deg(quats_wxyz: FloatArray) -> FloatArray:
    """Tilt (deg, [0, 180]) of each orientation (n, 4): the angle between body z and world z."""
    q = np.asarray(quats_wxyz, dtype=np.float64).reshape(-1, 4)
    return np.degrees(2.0 * np.arctan2(np.hypot(q[:, 1], q[:, 2]), np.hypot(q[:, 0], q[:, 3])))


def yaw_rad(quats_wxyz: FloatArray) -> FloatArray:
    """Heading (rad) of each orientation (n, 4): the yaw of the ZYX Euler angles."""
    q = np.asarray(quats_wxyz, dtype=np.float64).reshape(-1, 4)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def rpy_rad(quats_wxyz: FloatArray, start: Sequence[float] | None = None) -> FloatArray:
    """Roll, pitch, yaw (n, 3) rad of each orientation (n, 4), continuous in time.

    ZYX Euler angles, each sample on the representation nearest the previous sample's: the
    principal ``(r, p, y)`` or the equivalent ``(r + π, π − p, y + π)``, each angle up to
    multiples of 2π. So a pitch flip reads 0 → 360° in pitch with roll and yaw staying put,
    where the principal angles (|p| ≤ 90°) would send roll and yaw through 180° jumps at
    |p| = 90°. At that lock itself only r − y (p = 90°) or r + y (p = −90°) is defined, so a
    motion passing close to it swings r and y together for a sample or two. ``start`` (3,),
    rad: the first sample takes the representation nearest to it (default: the principal
    angles).
    """
    q = np.asarray(quats_wxyz, dtype=np.float64).reshape(-1, 4)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    principal = np.column_stack(
        (
            np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)),
            np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0)),
            np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)),
        )
    )
    if len(q) == 0:
        return principal
    other = np.column_stack((principal[:, 0] + math.pi, math.pi - principal[:, 1], principal[:, 2] + math.pi))
    # The swap (r, p, y) ↔ (r + π, π − p, y + π) is an involution and an isometry of the angles
    # taken mod 2π, so the representation nearest the previous sample's flips exactly where the
    # principal angles of two samples are nearer across the swap than directly.
    ref0 = principal[:1] if start is None else np.asarray(start, dtype=np.float64).reshape(1, 3)
    before = np.vstack((ref0, principal[:-1]))  # the first sample is compared with the start
    swap = _wrapped_sq_distance(before, other) < _wrapped_sq_distance(before, principal)
    chosen = np.where((np.cumsum(swap) % 2 == 1)[:, None], other, principal)
    # each angle's 2π multiple nearest the previous sample's (the start's, for the first)
    return np.unwrap(np.vstack((ref0, chosen)), axis=0)[1:]


def _wrapped_sq_distance(a: FloatArray, b: FloatArray) -> FloatArray:
    """Σ of squared angle differences (n,), each wrapped to [−π, π)."""
    d = np.mod(a - b + math.pi, 2.0 * math.pi) - math.pi
    return np.einsum("ij,ij->i", d, d)


def body_z_axes(quats_wxyz: FloatArray) -> FloatArray:
    """The body z axis in the world (n, 3) of each orientation (n, 4)."""
    q = np.asarray(quats_wxyz, dtype=np.float64).reshape(-1, 4)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.column_stack((2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)))


def flip_angle_deg(quats_wxyz: FloatArray, axis: Literal["roll", "pitch"], heading_rad: float) -> FloatArray:
    """Unwrapped angle (deg, n) of the body z axis about the flip axis at heading ``heading_rad``.

    Pitch: the angle from world z towards the heading's forward direction; roll:
    from world z towards minus the heading's left direction (the positive sense of
    a rotation about body y / x).
    """
    zb = body_z_axes(quats_wxyz)
    yaw_rotation = quat_to_matrix_wxyz(np.array([math.cos(0.5 * heading_rad), 0.0, 0.0, math.sin(0.5 * heading_rad)]))
    toward = yaw_rotation[:, 0] if axis == "pitch" else -yaw_rotation[:, 1]
    return np.degrees(np.unwrap(np.arctan2(zb @ toward, zb[:, 2])))


def flight_runs(t: FloatArray, contact: BoolArray, min_flight_s: float = MIN_FLIGHT_S) -> list[tuple[int, int]]:
    """Flight phases as index ranges ``[start, end)``, ignoring flights shorter than ``min_flight_s``.

    A run that starts at index 0 (the initial drop) is included; callers that
    count hops skip it.
    """
    c = np.asarray(contact, dtype=bool)
    n = c.size
    if n == 0:
        return []
    flight = ~c
    edges = np.flatnonzero(np.diff(flight.astype(np.int8)))
    starts: list[int] = [0] if flight[0] else []
    ends: list[int] = []
    for edge in edges.tolist():
        if flight[edge + 1]:
            starts.append(edge + 1)
        else:
            ends.append(edge + 1)
    if len(ends) < len(starts):
        ends.append(n)
    runs: list[tuple[int, int]] = []
    for s, e in zip(starts, ends, strict=True):
        end_t = t[e] if e < n else t[-1]
        if end_t - t[s] >= min_flight_s:
            runs.append((s, e))
    return runs


def hop_apexes(t: FloatArray, z: FloatArray, contact: BoolArray) -> tuple[FloatArray, FloatArray, list[int]]:
    """Per hop (a flight begun by a lift-off and ended by a touchdown): apex times (s), apex heights (m)
    and the lift-off indices."""
    runs = [r for r in flight_runs(t, contact) if 0 < r[0] and r[1] < len(t)]
    times, heights, starts = [], [], []
    for s, e in runs:
        i = s + int(np.argmax(z[s:e]))
        times.append(float(t[i]))
        heights.append(float(z[i]))
        starts.append(s)
    return np.asarray(times), np.asarray(heights), starts


def _percentile(values: Sequence[float] | FloatArray, q: float) -> float | None:
    arr = np.asarray(values, dtype=np.float64)
    return float(np.percentile(arr, q)) if arr.size else None


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def fall_time(series: RunSeries, flip: FlipSpec | None = None) -> float | None:
    """The first time (s) the robot counts as fallen (see the module docstring), or ``None``."""
    t = series.t
    low = series.position[:, 2] < FALL_HEIGHT_M
    tilted = tilt_deg(series.quat_wxyz) > FALL_TILT_DEG
    if flip is not None:
        lo, hi = flip.tilt_window
        tilted &= ~((t >= lo) & (t < hi))
    idx = np.flatnonzero(low | tilted)
    return float(t[idx[0]]) if idx.size else None


def flip_details(series: RunSeries, flip: FlipSpec) -> dict[str, Any]:
    """The flip's :data:`FLIP_KEYS` (see the module docstring)."""
    t = series.t
    out: dict[str, Any] = dict.fromkeys(FLIP_KEYS)
    after = np.flatnonzero(t >= flip.t_start)
    if not math.isfinite(flip.t_start) or after.size == 0:
        out.update(flip_turned_deg=0.0, flip_landed_upright=False, flip_hops_after=0)
        return out
    i0 = int(after[0])
    out["flip_t_start"] = float(flip.t_start)
    heading = float(yaw_rad(series.quat_wxyz[i0 : i0 + 1])[0])
    angle = flip_angle_deg(series.quat_wxyz[i0:], flip.axis, heading)
    angle = angle - angle[0]
    turned = np.flatnonzero(np.abs(angle) >= FLIP_MIN_ANGLE_DEG)
    i_end = t.size
    if turned.size:
        i_turned = i0 + int(turned[0])
        landing = np.flatnonzero(series.contact[i_turned:])
        if landing.size:
            i_land = i_turned + int(landing[0])
            i_end = i_land + 1
            _, _, liftoffs = hop_apexes(t, series.position[:, 2], series.contact)
            tilt = float(tilt_deg(series.quat_wxyz[i_land])[0])
            out.update(
                flip_t_landing=float(t[i_land]),
                flip_landing_tilt_deg=tilt,
                flip_hops_after=sum(1 for s in liftoffs if s > i_land),
            )
    out["flip_turned_deg"] = float(angle[i_end - 1 - i0])
    out["flip_landed_upright"] = (
        out["flip_landing_tilt_deg"] is not None and out["flip_landing_tilt_deg"] <= FLIP_LANDING_TILT_DEG
    )
    out["flip_hops_after"] = out["flip_hops_after"] or 0
    out["flip_wheel_speed_max"] = float(np.max(np.abs(series.wheel_speeds[i0:i_end]))) if i_end > i0 else 0.0
    return out


def flip_completed(
    series: RunSeries, flip: FlipSpec, t_fell: float | None, details: dict[str, Any] | None = None
) -> bool:
    """Whether the flip was done, landed upright and followed by hopping (see the module docstring)."""
    d = flip_details(series, flip) if details is None else details
    if t_fell is not None or d["flip_t_landing"] is None:
        return False
    return bool(
        d["flip_landed_upright"]
        and d["flip_hops_after"] >= FLIP_AFTER_HOPS
        and series.t[-1] - d["flip_t_landing"] >= FLIP_AFTER_S
    )


def compute_metrics(
    series: RunSeries,
    *,
    solve_ms: Sequence[float] | FloatArray = (),
    statuses: Sequence[str] = (),
    wall_s: float,
    flip: FlipSpec | None = None,
    refused: str | None = None,
    supervisor_transitions: Sequence[Sequence[float | str]] = (),
) -> dict[str, Any]:
    """The metrics dict of a run: exactly :data:`METRIC_KEYS`, then :data:`FLIP_KEYS` with a flip.

    ``solve_ms`` the measured MPC update times (empty without an MPC),
    ``statuses`` their plan statuses, ``wall_s`` the wall-clock time of the run
    (s), ``flip`` the flip of the reference if any, ``refused`` why the request was refused,
    ``supervisor_transitions`` the lowlevel supervisor's transitions as ``[t s, state entered, reason]``.
    """
    t = series.t
    if t.size == 0:
        raise ValueError("compute_metrics: empty series")
    z = series.position[:, 2]
    t_fell = fall_time(series, flip)
    duration = float(t[-1] - t[0]) if t.size > 1 else 0.0
    apex_t, apex_z, _ = hop_apexes(t, z, series.contact)
    settled_apex = apex_z[apex_t >= t[0] + SETTLE_S]
    apex_used = settled_apex if settled_apex.size else apex_z
    err = np.linalg.norm(series.position[:, :2] - series.ref_position[:, :2], axis=1)
    settled = t >= t[0] + SETTLE_S
    err_used = err[settled] if np.any(settled) else err
    tilts = tilt_deg(series.quat_wxyz)
    if flip is not None:
        lo, hi = flip.tilt_window
        tilts = tilts[~((t >= lo) & (t < hi))]
    metrics: dict[str, Any] = {
        "fell": t_fell is not None,
        "t_fell": t_fell,
        "duration": duration,
        "hops": len(apex_z),
        "apex_height_mean": float(np.mean(apex_used)) if apex_used.size else None,
        "apex_height_std": float(np.std(apex_used)) if apex_used.size else None,
        "xy_rmse": float(np.sqrt(np.mean(err_used**2))),
        "xy_final_error": float(err[-1]),
        "max_tilt_deg": float(np.max(tilts)) if tilts.size else None,
        "flip_completed": None,
        "mpc_solve_ms_p50": _percentile(solve_ms, 50.0),
        "mpc_solve_ms_p99": _percentile(solve_ms, 99.0),
        "qp_failures": sum(1 for s in statuses if s in FAILED_STATUSES),
        "torque_saturation_fraction": float(np.mean(series.saturated)) if series.saturated.size else 0.0,
        "realtime_factor": _finite_or_none(duration / wall_s) if wall_s > 0.0 else None,
        "refused": refused,
        "supervisor_transitions": [list(row) for row in supervisor_transitions],
    }
    if flip is not None:
        details = flip_details(series, flip)
        metrics["flip_completed"] = flip_completed(series, flip, t_fell, details)
        metrics.update(details)
    return metrics
