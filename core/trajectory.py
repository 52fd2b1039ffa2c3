"""Reference trajectories: pure functions from a setpoint to reference values at given times.

All times are absolute robot times (s); positions and velocities are world
frame xy (m, m/s); quaternions are ``w, x, y, z`` (body → world); angular
velocities are body frame (rad/s). Every function takes a 1-D array of times
(a scalar is treated as one time) and returns one row per time.

A :class:`~core.messages.Setpoint` without a trajectory holds its ``position``.
With a :class:`~core.messages.Trajectory`, with ``τ = t − t0`` and centre ``c``:

- ``hold``: constant ``c``.
- ``square``: the corners ``c + (±size, ±size)`` traversed counter-clockwise
  (seen from above, +z) at constant speed ``8·size/period``, starting at the
  corner ``c + (size, size)`` at ``τ = 0``: corner k of
  ``(+,+) → (−,+) → (−,−) → (+,−)`` is reached at ``τ = k·period/4``
  (mod ``period``, so the path is periodic for every ``τ``, including ``τ < 0``).
  The velocity is piecewise constant; at a corner it is the outgoing edge's.
  The first move from wherever the robot is to the starting corner is not
  smoothed.
- ``lissajous``: ``x = cx + size·sin(2π τ/period)``, ``y = cy + size·sin(4π τ/period)``
  (1:2 figure-eight through the centre, which it leaves at ``τ = 0``).
- ``flip``: position held at ``c``; the torso makes one full turn about its
  body y axis (``axis = "pitch"``) or x axis (``"roll"``) over
  :data:`FLIP_DURATION_S`, starting at ``t_s``, with a minimum-jerk angle
  profile ``θ(s) = 2π (10 s³ − 15 s⁴ + 6 s⁵)``, ``s = (t − t_s)/FLIP_DURATION_S``
  clipped to [0, 1] (zero rate and acceleration at both ends). Every function
  takes the start ``t_s`` as ``flip_start`` (absolute s); without it the start is
  the clock time ``t0 + at``. A hopping robot must turn within one flight, so the
  controllers use :class:`FlipTimer`: it watches the contact flag and starts the
  turn at the first lift-off after ``t0 + at`` (after one boosted hop when
  ``height > 0``, see :class:`FlipTimer`).

Every kind except ``flip`` keeps the torso upright (identity quaternion). The
flip's quaternion is the *continuous* path ``(cos θ/2, sin θ/2 · axis)``: it
reaches ``(−1, 0, 0, 0)`` at θ = 2π and stays there. That is the identity
rotation, but the MPC works on S³ and needs a reference without a jump from
−1 to +1; callers comparing attitudes must treat ``q`` and ``−q`` as equal.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.messages import FlipTrigger, Setpoint, Trajectory

#: Duration of a flip's full turn, s. With the ``sim`` limits it is bounded below by the
#: wheel torque: the minimum-jerk profile's peak acceleration 5.77·2π/T² needs a body
#: pitch torque of 0.093 kg m² × 179 rad/s² = 17 N·m at T = 0.45 s, i.e. 11.8 N·m on two
#: wheels (of 15), leaving room for feedback; its peak rate 1.875·2π/T = 26 rad/s needs
#: 59 rad/s of wheel per rad/s of body (1550 rad/s). The boosted hop before the flip
#: gives ≈ 0.6 s of flight for it (see :class:`FlipTimer`).
FLIP_DURATION_S = 0.45
#: Shortest flight (s) and stance a :class:`FlipTimer` takes as a hop's without persistence
#: (a hop flies ≈ 0.34 s and stands ≈ 0.07 s), and how long a shorter phase's edge must
#: persist to count anyway (s).
FLIP_MIN_FLIGHT_S = 0.1
FLIP_MIN_STANCE_S = 0.02
FLIP_EDGE_PERSIST_S = 0.03
#: Total flip angle, rad.
FLIP_ANGLE_RAD = 2.0 * math.pi

_AXIS_INDEX = {"roll": 0, "pitch": 1}
_SQUARE_CORNERS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0], [1.0, 1.0]])


def _times(times: ArrayLike) -> NDArray[np.float64]:
    t = np.asarray(times, dtype=float)
    if t.ndim == 0:
        t = t.reshape(1)
    if t.ndim != 1:
        raise ValueError(f"times: must be a 1-D array of robot times (s), got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("times: must be finite")
    return t


def _center(center: tuple[float, float], n: int) -> NDArray[np.float64]:
    """``center`` (x, y) m at n knots, (n, 2)."""
    out = np.empty((n, 2))
    out[:] = center
    return out


def flip_profile(
    times: ArrayLike, start: float, duration: float = FLIP_DURATION_S
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The one flip profile: angle θ (rad, [0, 2π]) and rate dθ/dt (rad/s) at ``times`` (n,) of a
    turn starting at ``start`` (absolute s, may be ``inf``: not started) lasting ``duration`` s;
    minimum jerk, ``θ = 2π (10 s³ − 15 s⁴ + 6 s⁵)``, ``s = clip((t − start)/duration, 0, 1)``."""
    t = _times(times)
    if not (duration > 0.0 and math.isfinite(duration)):
        raise ValueError(f"duration: must be a finite time > 0 s, got {duration!r}")
    s = np.clip((t - start) / duration, 0.0, 1.0) if math.isfinite(start) else np.zeros(t.size)
    angle = FLIP_ANGLE_RAD * s**3 * (10.0 - 15.0 * s + 6.0 * s**2)
    rate = FLIP_ANGLE_RAD * 30.0 * s**2 * (1.0 - s) ** 2 / duration
    return angle, rate


def flip_start_time(traj: Trajectory, flip_start: float | None = None) -> float:
    """The absolute start (s) of the turn: ``flip_start`` when given, else the clock time ``t0 + at``."""
    return traj.t0 + traj.at if flip_start is None else float(flip_start)


def flip_angle(traj: Trajectory, times: ArrayLike, flip_start: float | None = None) -> NDArray[np.float64]:
    """The flip angle θ(t), rad, in [0, 2π] (n,): 0 before the flip, 2π after; minimum-jerk in between."""
    return flip_profile(times, flip_start_time(traj, flip_start))[0]


def flip_angle_rate(traj: Trajectory, times: ArrayLike, flip_start: float | None = None) -> NDArray[np.float64]:
    """dθ/dt, rad/s (n,): the analytic derivative of :func:`flip_angle`."""
    return flip_profile(times, flip_start_time(traj, flip_start))[1]


def trajectory_positions(traj: Trajectory, times: ArrayLike) -> NDArray[np.float64]:
    """Reference xy positions, world m, shape (n, 2)."""
    t = _times(times)
    c = _center(traj.center, t.size)
    tau = t - traj.t0
    if traj.kind == "square":
        s = 4.0 * np.mod(tau, traj.period) / traj.period
        edge = np.minimum(np.floor(s), 3.0).astype(int)
        frac = (s - edge)[:, None]
        a, b = _SQUARE_CORNERS[edge], _SQUARE_CORNERS[edge + 1]
        return c + traj.size * (a + frac * (b - a))
    if traj.kind == "lissajous":
        w = 2.0 * math.pi / traj.period
        return c + traj.size * np.column_stack((np.sin(w * tau), np.sin(2.0 * w * tau)))
    return c


def trajectory_velocities_xy(traj: Trajectory, times: ArrayLike) -> NDArray[np.float64]:
    """Reference xy velocities, world m/s, shape (n, 2): the analytic time derivative of the positions."""
    t = _times(times)
    tau = t - traj.t0
    if traj.kind == "square":
        s = 4.0 * np.mod(tau, traj.period) / traj.period
        edge = np.minimum(np.floor(s), 3.0).astype(int)
        direction = _SQUARE_CORNERS[edge + 1] - _SQUARE_CORNERS[edge]
        return direction * (4.0 * traj.size / traj.period)
    if traj.kind == "lissajous":
        w = 2.0 * math.pi / traj.period
        return traj.size * w * np.column_stack((np.cos(w * tau), 2.0 * np.cos(2.0 * w * tau)))
    return np.zeros((t.size, 2))


def flip_quats_wxyz(angle: ArrayLike, axis: str) -> NDArray[np.float64]:
    """The continuous quaternion path ``(cos θ/2, sin θ/2 · e_axis)`` (n, 4) of flip angles θ (n,) rad
    about body ``axis`` ("roll" x, "pitch" y)."""
    half = 0.5 * np.asarray(angle, dtype=float).reshape(-1)
    q = np.zeros((half.size, 4))
    q[:, 0] = np.cos(half)
    q[:, 1 + _AXIS_INDEX[axis]] = np.sin(half)
    return q


def trajectory_quats_wxyz(traj: Trajectory, times: ArrayLike, flip_start: float | None = None) -> NDArray[np.float64]:
    """Reference torso orientations (w, x, y, z), body → world, shape (n, 4); continuous through the flip."""
    t = _times(times)
    if traj.kind != "flip":
        return _upright(t.size)
    return flip_quats_wxyz(flip_angle(traj, t, flip_start), traj.axis)


def _upright(n: int) -> NDArray[np.float64]:
    """The identity orientation (1, 0, 0, 0) at n knots, (n, 4)."""
    q = np.zeros((n, 4))
    q[:, 0] = 1.0
    return q


def trajectory_angular_velocities_body(
    traj: Trajectory, times: ArrayLike, flip_start: float | None = None
) -> NDArray[np.float64]:
    """Reference torso angular velocities, body rad/s, shape (n, 3) (non-zero only during a flip)."""
    t = _times(times)
    omega = np.zeros((t.size, 3))
    if traj.kind == "flip":
        omega[:, _AXIS_INDEX[traj.axis]] = flip_angle_rate(traj, t, flip_start)
    return omega


# The reference_* functions sample a setpoint without a trajectory (its position held, what the MPC
# samples on every update) as a hold trajectory about its position, without building and
# validating one per call (≈ 11 µs each).


def reference_positions(setpoint: Setpoint, times: ArrayLike) -> NDArray[np.float64]:
    """Reference xy positions, world m, (n, 2): the setpoint's trajectory, or its ``position`` held."""
    if setpoint.trajectory is None:
        return _center(setpoint.position, _times(times).size)
    return trajectory_positions(setpoint.trajectory, times)


def reference_velocities_xy(setpoint: Setpoint, times: ArrayLike) -> NDArray[np.float64]:
    """Reference xy velocities, world m/s, (n, 2)."""
    if setpoint.trajectory is None:
        return np.zeros((_times(times).size, 2))
    return trajectory_velocities_xy(setpoint.trajectory, times)


def reference_quats_wxyz(setpoint: Setpoint, times: ArrayLike, flip_start: float | None = None) -> NDArray[np.float64]:
    """Reference torso orientations (w, x, y, z), (n, 4): identity except during and after a flip."""
    if setpoint.trajectory is None:
        return _upright(_times(times).size)
    return trajectory_quats_wxyz(setpoint.trajectory, times, flip_start)


def reference_angular_velocities_body(
    setpoint: Setpoint, times: ArrayLike, flip_start: float | None = None
) -> NDArray[np.float64]:
    """Reference torso angular velocities, body rad/s, (n, 3)."""
    if setpoint.trajectory is None:
        return np.zeros((_times(times).size, 3))
    return trajectory_angular_velocities_body(setpoint.trajectory, times, flip_start)


FlipPhase = Literal["idle", "waiting", "prepare", "boost", "turn", "done"]


class FlipTimer:
    """When a flip trajectory's turn happens on a hopping robot, from the contact flag.

    The turn has to fit in one flight, so it does not start at a clock time. From
    ``t0 + at`` on the timer waits for a lift-off (phase ``"waiting"``). With
    ``height = 0`` that lift-off starts the turn. With ``height > 0`` the hop before the
    turn is boosted: the flight after that lift-off is the ``"prepare"`` flight (the foot
    pre-loads the spring harder), the stance after it the ``"boost"`` stance (the cable
    holds the spring while the landing compresses it, adding about ``height`` m of apex,
    see :mod:`lowlevel.foot`), and the lift-off ending that stance starts the turn
    (``"turn"`` for :data:`FLIP_DURATION_S`, then ``"done"``). Before ``t0 + at`` the
    phase is ``"idle"``.

    Call :meth:`observe` with the estimated contact in time order (every MPC update, from the
    state planned from). One timer owns a flip: the service's (the scenario harness's in a
    simulation); its plans carry the phase and the next trigger (:meth:`plan_fields`), which
    the lowlevel fires on its own contact edges. Pure logic, no I/O.
    """

    def __init__(self, traj: Trajectory) -> None:
        if traj.kind != "flip":
            raise ValueError(f"FlipTimer: trajectory kind must be 'flip', got {traj.kind!r}")
        self.traj = traj
        self.boosted = traj.height > 0.0
        self.armed_at = traj.t0 + traj.at
        #: Absolute time (s) of the lift-off that starts the turn (``None`` until it happened).
        self.t_start: float | None = None
        #: Absolute time (s) of the touchdown that starts the boost stance (``None`` until then).
        self.t_boost: float | None = None
        #: Absolute time (s) of the lift-off that starts the prepare flight.
        self.t_prepare: float | None = None
        self._contact: bool | None = None  # the debounced contact flag
        self._t_edge = -math.inf  # time of its last accepted edge
        self._raw_since: float | None = None  # first sample of a differing raw flag
        self._t = -math.inf

    def observe(self, t: float, contact: bool) -> None:
        """Fold in the contact flag at robot time ``t`` (s; earlier times than the last are ignored).

        Contact edges are debounced by what a hop can be: a touchdown less than
        :data:`FLIP_MIN_FLIGHT_S` after the last lift-off, or a lift-off less than
        :data:`FLIP_MIN_STANCE_S` after the last touchdown, counts only once the flag has
        kept its new value for :data:`FLIP_EDGE_PERSIST_S` (a starved estimator flickered a
        false touchdown 40 ms into a flight, for 15 ms, which started the turn a hop early).
        An accepted edge is dated at the first sample that showed it."""
        t = float(t)
        if not math.isfinite(t) or t < self._t:
            return
        self._t = t
        contact = bool(contact)
        if self._contact is None:
            self._contact = contact  # the phase's start is unknown: its first edge is not debounced
            return
        if contact == self._contact:
            self._raw_since = None
            return
        if self._raw_since is None:
            self._raw_since = t
        edge_t = self._raw_since
        minimum = FLIP_MIN_STANCE_S if self._contact else FLIP_MIN_FLIGHT_S
        if edge_t - self._t_edge < minimum and t - edge_t < FLIP_EDGE_PERSIST_S:
            return  # too short a phase to be a hop's, and not (yet) persistent
        self._contact, self._t_edge, self._raw_since = contact, edge_t, None
        if self.t_start is not None or edge_t < self.armed_at:
            return
        liftoff = not contact
        touchdown = contact
        if not self.boosted:
            if liftoff:
                self.t_start = edge_t
        elif self.t_prepare is None:
            if liftoff:
                self.t_prepare = edge_t
        elif self.t_boost is None:
            if touchdown:
                self.t_boost = edge_t
        elif liftoff:
            self.t_start = edge_t

    @property
    def start(self) -> float:
        """The turn's start (absolute s), ``inf`` while it has not started."""
        return math.inf if self.t_start is None else self.t_start

    @property
    def end(self) -> float:
        """The turn's end (absolute s), ``inf`` while it has not started."""
        return self.start + FLIP_DURATION_S

    def phase(self, t: float) -> FlipPhase:
        """The phase at robot time ``t`` (s), after the contact flags observed so far."""
        if self.t_start is not None and t >= self.t_start:
            return "turn" if t < self.t_start + FLIP_DURATION_S else "done"
        if self.t_boost is not None and t >= self.t_boost:
            return "boost"
        if self.t_prepare is not None and t >= self.t_prepare:
            return "prepare"
        return "waiting" if t >= self.armed_at else "idle"

    def trigger(self, t: float) -> FlipTrigger:
        """What the robot's next contact edge does at robot time ``t`` (s), after the edges observed so far:
        before the first lift-off "prepare_at_liftoff" (boosted) or "turn_at_liftoff", in the prepare
        flight "boost_at_touchdown", in the boost stance "turn_at_liftoff", from the turn on nothing."""
        phase = self.phase(t)
        if phase in ("idle", "waiting"):
            return "prepare_at_liftoff" if self.boosted else "turn_at_liftoff"
        if phase == "prepare":
            return "boost_at_touchdown"
        if phase == "boost":
            return "turn_at_liftoff"
        return ""

    def plan_fields(self, t: float) -> dict[str, Any]:
        """The flip fields of a :class:`~core.messages.Plan` made from the state at robot time ``t`` (s):
        the phase and the next trigger at ``t``, the arming time, the boost height, the axis, the turn's start."""
        return {
            "flip_phase": self.phase(t),
            "flip_trigger": self.trigger(t),
            "flip_armed_at": self.armed_at,
            "flip_boost_height_m": self.traj.height,
            "flip_axis": self.traj.axis,
            "flip_t_start": self.t_start,
        }

    def quats_wxyz(self, times: ArrayLike) -> NDArray[np.float64]:
        """The reference orientations (n, 4) with the turn at the observed lift-off (upright before)."""
        return trajectory_quats_wxyz(self.traj, times, self.start)

    def angular_velocities_body(self, times: ArrayLike) -> NDArray[np.float64]:
        """The reference body rates (n, 3) rad/s with the turn at the observed lift-off."""
        return trajectory_angular_velocities_body(self.traj, times, self.start)
