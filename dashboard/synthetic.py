"""A synthetic hopper: plausible ``state`` / ``truth`` / ``plan`` / ``lowlevel/status`` / ``mpc/stats`` streams.

For exercising the dashboard without the service, the lowlevel or the twin
(its tests, its screenshot, its CPU measurement): a torso hopping on a
ballistic arc between stances of spring compression, drifting around a
circle, wobbling slightly, with spinning wheels; a 21-knot plan that predicts
the same motion (flight and ground knots, so touchdowns show). Pure functions
of time, plus :class:`Feeder`, a thread that publishes them at given rates. With a
``judge`` (the service's :class:`service.settings.SetpointSettings`) the feed also
stands in for the service's verdict: each setpoint is judged by the service's own
rules and the verdict rides in the feed's ``mpc/stats`` (``setpoint_status`` / ``setpoint_seq``).

``python -m deploy.synthetic_feed --seconds 30`` feeds a running dashboard over
the default Zenoh config (200 Hz state and truth, 100 Hz plan and stats,
20 Hz lowlevel status); the session is the caller's (the dashboard sits below ``deploy``, which
opens Zenoh sessions: docs/ARCHITECTURE.md, "Layers").
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from typing import Any

import msgspec
import zenoh

from core import topics
from core.errors import WireError
from core.messages import TEXT_MAX, LowlevelStatus, MpcStats, Plan, Setpoint, State, Truth, decode, encode
from core.params import Robot
from core.publishers import declare_publisher
from core.trajectory import FlipTimer
from service.settings import SetpointSettings, starting_at

G = 9.81
APEX_HEIGHT_M = 0.17
STANCE_S = 0.07
COMPRESSION_M = 0.03
DRIFT_RADIUS_M = 0.3
DRIFT_PERIOD_S = 12.0
WOBBLE_RAD = 0.06
PLAN_KNOTS = 21
PLAN_DT_S = 0.02


class Hopper:
    """The synthetic motion of ``robot``: :meth:`state` / :meth:`plan` at robot time ``t``."""

    def __init__(self, robot: Robot) -> None:
        self.touch_z = -robot.foot.rest_offset_z + robot.foot.contact_radius
        self.v_takeoff = math.sqrt(2.0 * G * APEX_HEIGHT_M)
        self.flight_s = 2.0 * self.v_takeoff / G
        self.hop_s = self.flight_s + STANCE_S
        self.torque_max = robot.limits.wheel_torque_max

    def _vertical(self, t: float) -> tuple[float, float, bool, float]:
        """(z, vz, contact, ℓ) at ``t``: flight first, then stance, periodic."""
        tau = t % self.hop_s
        if tau < self.flight_s:
            return self.touch_z + self.v_takeoff * tau - 0.5 * G * tau * tau, self.v_takeoff - G * tau, False, 0.0
        s = (tau - self.flight_s) / STANCE_S
        ell = COMPRESSION_M * math.sin(math.pi * s)
        return self.touch_z - ell, -COMPRESSION_M * math.pi / STANCE_S * math.cos(math.pi * s), True, ell

    def _pose(self, t: float) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        w = 2.0 * math.pi / DRIFT_PERIOD_S
        x, y = DRIFT_RADIUS_M * math.cos(w * t), DRIFT_RADIUS_M * math.sin(w * t)
        z = self._vertical(t)[0]
        roll = WOBBLE_RAD * math.sin(3.1 * t)
        pitch = WOBBLE_RAD * math.cos(2.3 * t)
        cr, sr, cp, sp = math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2)
        return (x, y, z), (cr * cp, sr * cp, cr * sp, -sr * sp)

    def state(self, t: float, seq: int = 0, cls: type[State] | type[Truth] = State) -> State | Truth:
        (x, y, z), q = self._pose(t)
        _, vz, contact, ell = self._vertical(t)
        w = 2.0 * math.pi / DRIFT_PERIOD_S
        speeds = (40.0 * math.sin(0.5 * t), -30.0 * math.cos(0.4 * t), 20.0)
        angles = (-80.0 * math.cos(0.5 * t), -75.0 * math.sin(0.4 * t), 20.0 * t)
        return cls(
            t=t,
            seq=seq,
            position=(x, y, z),
            quat_wxyz=q,
            velocity=(-DRIFT_RADIUS_M * w * math.sin(w * t), DRIFT_RADIUS_M * w * math.cos(w * t), vz),
            angular_velocity_body=(0.0, 0.0, 0.0),
            contact=contact,
            wheel_angles=angles,
            wheel_speeds=speeds,
            foot_deflection=ell,
            foot_velocity=0.0,
        )

    def plan(self, t: float, seq: int = 0) -> Plan:
        times = tuple(t + PLAN_DT_S * k for k in range(PLAN_KNOTS))
        poses = [self._pose(tk) for tk in times]
        modes = tuple("ground" if self._vertical(tk)[2] else "flight" for tk in times)
        return Plan(
            t=t,
            seq=seq,
            state_seq=seq,
            times=times,
            modes=modes,  # type: ignore[arg-type]
            positions=tuple(p for p, _ in poses),
            quats_wxyz=tuple(q for _, q in poses),
            velocities=tuple((0.0, 0.0, 0.0) for _ in times),
            angular_velocities_body=tuple((0.0, 0.0, 0.0) for _ in times),
            inputs=tuple((0.0, 0.0, 0.0) for _ in times[1:]),
            status="solved",
            deadline=t + 0.03,
        )

    def status(self, t: float, seq: int = 0) -> LowlevelStatus:
        a = 0.4 * self.torque_max
        return LowlevelStatus(
            t=t,
            seq=seq,
            state="RUNNING",
            reason="synthetic feed",
            backend="synthetic",
            loop_period_ms_p50=1.0,
            loop_period_ms_p99=1.3 + 0.2 * math.sin(t),
            loop_period_ms_max=2.0 + math.sin(0.3 * t) ** 2,
            plan_age_ms=4.0,
            wheel_torques=(a * math.sin(2.0 * t), a * math.cos(1.7 * t), 0.5 * a * math.sin(3.1 * t)),
            foot_force=0.0,
        )

    def stats(self, t: float, seq: int = 0) -> MpcStats:
        return MpcStats(
            t=t,
            seq=seq,
            solve_ms=2.0 + 0.5 * math.sin(5.0 * t) ** 2,
            status="solved",
            qp_status="solved",
            iterations=30,
        )


class Feeder:
    """Publishes a :class:`Hopper`'s streams on ``session`` at the given rates (Hz) from one thread."""

    def __init__(
        self,
        session: zenoh.Session,
        robot: Robot,
        robot_id: str = topics.DEFAULT_ROBOT_ID,
        *,
        state_hz: float = 200.0,
        plan_hz: float = 100.0,
        status_hz: float = 20.0,
        truth: bool = True,
        judge: SetpointSettings | None = None,
    ) -> None:
        self.hopper = Hopper(robot)
        self.robot = robot
        self._rates = {"state": state_hz, "plan": plan_hz, "lowlevel_status": status_hz, "mpc_stats": plan_hz}
        if truth:
            self._rates["truth"] = state_hz
        self._pubs = {name: declare_publisher(session, robot_id, name) for name in self._rates}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.published = 0
        self._judge = judge
        self._verdict = ("default hold at (0.00, 0.00)", 0)
        self._accepted: Setpoint | None = None  # the setpoint the judge last accepted (the one "flown")
        #: An accepted flip's timer, fed the feed's contact flag as the service's is fed its states: the
        #: feed's plans carry its phase (``Plan.flip_*``) as the service's do.
        self._flip: FlipTimer | None = None
        self._verdict_lock = threading.Lock()
        self._setpoints: Any = None
        if judge is not None:
            self._setpoints = session.declare_subscriber(topics.key(robot_id, "setpoint"), self._on_setpoint)

    def _on_setpoint(self, sample: zenoh.Sample) -> None:
        """Judge a setpoint as the service does (its own rules, no rate limit) and keep the verdict."""
        assert self._judge is not None
        try:
            sp = decode(sample.payload.to_bytes(), Setpoint)
        except WireError as exc:
            verdict = (f"refused: invalid setpoint: {exc}"[:TEXT_MAX], 0)
        else:
            reason = self._judge.refusal(sp, robot=self.robot, active=self._accepted)
            if reason is None:
                self._accepted = sp
                flown = starting_at(sp, 0.0).trajectory  # the height default as the service resolves it
                self._flip = FlipTimer(flown) if flown is not None and flown.kind == "flip" else None
            kind = sp.trajectory.kind if sp.trajectory is not None else "hold"
            accepted = f"accepted {kind} at ({sp.position[0]:.2f}, {sp.position[1]:.2f})"
            verdict = (accepted if reason is None else f"refused: {reason}", sp.seq)
        with self._verdict_lock:
            self._verdict = verdict

    @property
    def verdict(self) -> tuple[str, int]:
        """The verdict the feed's ``mpc/stats`` carry: (setpoint_status, setpoint_seq)."""
        with self._verdict_lock:
            return self._verdict

    def _stats(self, t: float, seq: int) -> MpcStats:
        status, sp_seq = self.verdict
        return msgspec.structs.replace(self.hopper.stats(t, seq), setpoint_status=status, setpoint_seq=sp_seq)

    def _plan(self, t: float, seq: int) -> Plan:
        plan = self.hopper.plan(t, seq)
        flip = self._flip
        return plan if flip is None else msgspec.structs.replace(plan, **flip.plan_fields(t))

    def publish_at(self, t: float, names: Sequence[str] | None = None, seq: int = 0) -> None:
        """Publish one message of each topic in ``names`` (default: all) for robot time ``t``."""
        flip = self._flip
        if flip is not None:
            flip.observe(t, self.hopper.state(t).contact)
        makers = {
            "state": lambda: self.hopper.state(t, seq),
            "truth": lambda: self.hopper.state(t, seq, Truth),
            "plan": lambda: self._plan(t, seq),
            "lowlevel_status": lambda: self.hopper.status(t, seq),
            "mpc_stats": lambda: self._stats(t, seq),
        }
        for name in names if names is not None else self._rates:
            if name in self._pubs:
                self._pubs[name].put(encode(makers[name]()))
                self.published += 1

    def _run(self) -> None:
        start = time.monotonic()
        base = min(1.0 / r for r in self._rates.values())
        next_due = dict.fromkeys(self._rates, 0.0)
        seq = 0
        while not self._stop.is_set():
            t = time.monotonic() - start
            due = [n for n, when in next_due.items() if t >= when]
            if due:
                seq += 1
                self.publish_at(t, due, seq)
                for n in due:
                    next_due[n] = max(next_due[n] + 1.0 / self._rates[n], t)
            self._stop.wait(base / 2.0)

    def start(self) -> Feeder:
        self._thread = threading.Thread(target=self._run, name="synthetic-feeder", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for pub in self._pubs.values():
            pub.undeclare()
        if self._setpoints is not None:
            self._setpoints.undeclare()
