"""The lowlevel's safety state machine: what the loop may command, and why.

States (the wire's ``LowlevelStatus.state``)::

    IDLE ──arm──▶ ARMED ──fresh plan──▶ RUNNING ──plan stale / invalid, service lost, position invalid──▶ SAFE
     ▲              │                      │                                           │
     └──disarm──────┴──────────────────────┴────────────── disarm, safe timeout ◀──────┘
     ▲
     └──reset── FAULT ◀── fault(code) / estop, from any state (latched)

- ``IDLE``: drives disabled.
- ``ARMED``: drives enabled, zero torque; the first fresh plan starts ``RUNNING``.
- ``RUNNING``: tracking plans (feed-forward included).
- ``SAFE``: the plan went stale (robot time past its deadline) or was invalid, or
  the service's liveliness token vanished, or the estimated position went invalid
  (no mocap sample for the estimator's ``mocap_timeout``, :meth:`Supervisor.position_check`):
  attitude hold, no feed-forward; after ``safe_timeout`` s in SAFE the supervisor
  disarms (→ ``IDLE``).

An invalid position is SAFE, not FAULT: the plan was computed from a position the robot no
longer knows, so tracking it is wrong, but the attitude hold needs only the IMU and the
drives are healthy. While the position is invalid a fresh plan neither starts RUNNING from
ARMED nor resumes it from SAFE. A mocap that stays away is a FAULT on the hardware path: the
canopen backend's ``mocap_lost`` (``canopen.mocap.fault_timeout``, longer than
``mocap_timeout``), also when it never arrived after arming.
- ``FAULT``: drive fault, sensor loss, limit exceeded or e-stop: quick stop,
  latched until an explicit ``reset`` (→ ``IDLE``; arming again is a separate
  command).

Leaving SAFE on a fresh plan: with ``auto_resume=False`` (the default) a fresh
plan in SAFE does **not** resume tracking; the robot stays in attitude hold and
disarms at the timeout, and an operator must ``disarm`` (or wait) and ``arm``
again. ``arm`` is accepted from IDLE only, so a robot never goes from attitude
hold straight to zero torque by an arm command. With ``auto_resume=True`` (the
simulation profiles, where nobody is at risk) a fresh plan in SAFE goes back to
RUNNING.

The supervisor is pure logic with an injected clock: every method takes the robot
time ``t`` (s, the loop's monotonic clock). Commands (:meth:`arm`,
:meth:`disarm`, :meth:`reset`, :meth:`estop`) return a :class:`CommandResult`
(refused ones say why, e.g. ``"cannot arm from FAULT: reset first"``); events
(:meth:`plan_received`, :meth:`plan_invalid`, :meth:`tick`, :meth:`fault`,
:meth:`service_lost`) return the :class:`Transition` they caused, or ``None``.
The tilt limit (:meth:`check_tilt`, a "limit exceeded" FAULT with code ``tilt_limit``) is
measured from the *reference* orientation, not from upright: the angle between the
torso's z axis and the reference's (:func:`tilt_from_reference_rad`). Upright without a
flip, so nothing changes there; during a planned flip the reference turns over and the
robot may follow it, while a robot that falls away from it still faults.

Every transition is kept in a bounded history and queued for publishing
(:meth:`take_transitions`); faults are kept in a bounded list of
:class:`core.messages.Fault` (the newest ``max_faults`` ≤ :data:`core.messages.FAULTS_MAX`,
each code cut to :data:`~core.messages.NAME_MAX` and message to :data:`~core.messages.TEXT_MAX`
characters; a transition's reason too), which :meth:`Supervisor.reset` clears: a fault storm
or a backend's huge message never grows ``LowlevelStatus``. A fault is kept once: a repeat —
the same code and the same message once its numbers are masked (:func:`fault_key`, so
"tilt 47°" repeats "tilt 52°") — counts in the existing entry (``count``, ``last_t``, the
latest message) and moves it to the newest end, instead of being appended; the entry keeps
its first time ``t`` (= ``first_t``), which identifies it to the recorder. :attr:`output` tells the loop what
to command.

No numpy, Pinocchio, OSQP, MuJoCo or Zenoh here.
"""

from __future__ import annotations

import math
import re
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final

from core.messages import FAULTS_MAX, NAME_MAX, TEXT_MAX, Fault, SupervisorState
from lowlevel.errors import LowlevelConfigError

if TYPE_CHECKING:
    from lowlevel.config import LowlevelConfig

IDLE: Final[SupervisorState] = "IDLE"
ARMED: Final[SupervisorState] = "ARMED"
RUNNING: Final[SupervisorState] = "RUNNING"
SAFE: Final[SupervisorState] = "SAFE"
FAULT: Final[SupervisorState] = "FAULT"

#: Fault code recorded by :meth:`Supervisor.estop`.
ESTOP_CODE: Final = "estop"
#: Fault code recorded by :meth:`Supervisor.check_tilt`.
TILT_CODE: Final = "tilt_limit"
#: The default tilt limit, rad (60°).
TILT_LIMIT_RAD: Final = math.radians(60.0)


def _body_z(q: Iterable[float]) -> tuple[float, float, float]:
    w, x, y, z = map(float, q)
    n2 = w * w + x * x + y * y + z * z
    if not (math.isfinite(n2) and n2 > 0.0):
        raise ValueError(f"not a rotation quaternion: {q!r}")
    s = 2.0 / n2
    return s * (x * z + w * y), s * (y * z - w * x), 1.0 - s * (x * x + y * y)


def tilt_from_reference_rad(
    quat_actual_wxyz: Iterable[float], quat_reference_wxyz: Iterable[float] = (1.0, 0.0, 0.0, 0.0)
) -> float:
    """The angle (rad, [0, π]) between the torso's z axis and the reference orientation's z axis
    (both w, x, y, z, body → world); with the upright reference it is the tilt from vertical."""
    a, b = _body_z(quat_actual_wxyz), _body_z(quat_reference_wxyz)
    dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    cross = math.sqrt(
        (a[1] * b[2] - a[2] * b[1]) ** 2 + (a[2] * b[0] - a[0] * b[2]) ** 2 + (a[0] * b[1] - a[1] * b[0]) ** 2
    )
    return math.atan2(cross, dot)


@dataclass(frozen=True, slots=True)
class SupervisorConfig:
    """Timing and policy of the supervisor.

    ``plan_deadline`` s: the largest plan age (t − plan.t) tracked, whatever the
    plan's own deadline (``configs/lowlevel.toml``'s ``plan_deadline``);
    ``safe_timeout`` s in SAFE before disarming; ``auto_resume`` whether a fresh
    plan takes SAFE back to RUNNING; ``max_faults`` / ``max_transitions`` how
    many recent faults (at most :data:`core.messages.FAULTS_MAX`, what ``LowlevelStatus``
    carries) / transitions are kept.
    """

    plan_deadline: float = 0.03
    safe_timeout: float = 1.0
    auto_resume: bool = False
    max_faults: int = 16
    max_transitions: int = 256

    def __post_init__(self) -> None:
        for name in ("plan_deadline", "safe_timeout"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise LowlevelConfigError(f"supervisor {name} must be a finite time > 0 s, got {value!r}")
        for name in ("max_faults", "max_transitions"):
            value = getattr(self, name)
            if value < 1:
                raise LowlevelConfigError(f"supervisor {name} must be >= 1, got {value!r}")
        if self.max_faults > FAULTS_MAX:
            raise LowlevelConfigError(
                f"supervisor max_faults must be <= {FAULTS_MAX} (what LowlevelStatus carries), got {self.max_faults!r}"
            )

    @classmethod
    def from_lowlevel(cls, config: LowlevelConfig, *, auto_resume: bool = False) -> SupervisorConfig:
        """The supervisor settings of a loaded ``configs/lowlevel.toml``."""
        return cls(plan_deadline=config.plan_deadline, safe_timeout=config.safe_timeout, auto_resume=auto_resume)


@dataclass(frozen=True, slots=True)
class Transition:
    """A state change at robot time ``t`` s, with its human-readable ``reason``."""

    t: float
    from_state: SupervisorState
    to_state: SupervisorState
    reason: str


@dataclass(frozen=True, slots=True)
class CommandResult:
    """The outcome of a command: ``ok``, the ``state`` after it, and ``reason``.

    ``reason`` says why a command was refused (``ok`` False) or what it did;
    ``transition`` is the transition it caused (None when the state did not change).
    """

    ok: bool
    state: SupervisorState
    reason: str
    transition: Transition | None = None


@dataclass(frozen=True, slots=True)
class SupervisorOutput:
    """What the loop must command in the current state.

    ``torque_enabled``: the drives are enabled (CiA 402 operation enabled) and may
    receive torque; when neither ``track_plan`` nor ``attitude_hold`` is set the
    commanded torque is zero (ARMED). ``track_plan``: follow the plan with its
    feed-forward (RUNNING). ``attitude_hold``: hold the attitude, no feed-forward
    (SAFE). ``quick_stop``: command the drives' quick stop (FAULT). Torque is never
    enabled in IDLE or FAULT.
    """

    torque_enabled: bool
    track_plan: bool
    attitude_hold: bool
    quick_stop: bool


_OUTPUTS: Final[dict[SupervisorState, SupervisorOutput]] = {
    IDLE: SupervisorOutput(torque_enabled=False, track_plan=False, attitude_hold=False, quick_stop=False),
    ARMED: SupervisorOutput(torque_enabled=True, track_plan=False, attitude_hold=False, quick_stop=False),
    RUNNING: SupervisorOutput(torque_enabled=True, track_plan=True, attitude_hold=False, quick_stop=False),
    SAFE: SupervisorOutput(torque_enabled=True, track_plan=False, attitude_hold=True, quick_stop=False),
    FAULT: SupervisorOutput(torque_enabled=False, track_plan=False, attitude_hold=False, quick_stop=True),
}


class Supervisor:
    """The safety state machine (see the module docstring); starts in IDLE at robot time ``t0``."""

    def __init__(self, config: SupervisorConfig | None = None, *, t0: float = 0.0) -> None:
        self._config = config if config is not None else SupervisorConfig()
        self._state: SupervisorState = IDLE
        self._entered_at = t0
        self._reason = "started"
        self._plan_deadline: float | None = None
        self._history: deque[Transition] = deque(maxlen=self._config.max_transitions)
        self._pending: deque[Transition] = deque(maxlen=self._config.max_transitions)
        self._faults: deque[Fault] = deque(maxlen=self._config.max_faults)
        self._position_valid = True

    # ------------------------------------------------------------------ queries

    @property
    def config(self) -> SupervisorConfig:
        return self._config

    @property
    def state(self) -> SupervisorState:
        """The current state name (``LowlevelStatus.state``)."""
        return self._state

    @property
    def reason(self) -> str:
        """The reason of the last transition (``LowlevelStatus.reason``)."""
        return self._reason

    @property
    def output(self) -> SupervisorOutput:
        """What the loop must command now."""
        return _OUTPUTS[self._state]

    @property
    def entered_at(self) -> float:
        """Robot time s the current state was entered."""
        return self._entered_at

    @property
    def plan_deadline(self) -> float | None:
        """Robot time s after which the latest fresh plan is stale (None: no plan since arming)."""
        return self._plan_deadline

    @property
    def transitions(self) -> tuple[Transition, ...]:
        """The most recent transitions, oldest first (at most ``max_transitions``)."""
        return tuple(self._history)

    @property
    def faults(self) -> tuple[Fault, ...]:
        """The most recent faults, oldest first (at most ``max_faults``; ``LowlevelStatus.faults``)."""
        return tuple(self._faults)

    def take_transitions(self) -> tuple[Transition, ...]:
        """The transitions since the previous call (to publish each one), oldest first."""
        out = tuple(self._pending)
        self._pending.clear()
        return out

    def time_in_state(self, t: float) -> float:
        """Seconds spent in the current state at robot time ``t``."""
        return t - self._entered_at

    # ------------------------------------------------------------------ commands

    def arm(self, t: float, reason: str = "") -> CommandResult:
        """IDLE → ARMED (drives enabled, zero torque); refused from every other state."""
        if self._state == IDLE:
            return self._accept(t, ARMED, _with(reason, "armed"))
        if self._state == FAULT:
            return self._refuse("cannot arm from FAULT: reset first")
        if self._state == SAFE:
            return self._refuse("cannot arm from SAFE: disarm first (or wait for the safe timeout)")
        return self._refuse(f"cannot arm: already {self._state}")

    def disarm(self, t: float, reason: str = "") -> CommandResult:
        """ARMED / RUNNING / SAFE → IDLE; a no-op success in IDLE; refused in FAULT."""
        if self._state in (ARMED, RUNNING, SAFE):
            return self._accept(t, IDLE, _with(reason, "disarmed"))
        if self._state == IDLE:
            return CommandResult(ok=True, state=IDLE, reason="already IDLE")
        return self._refuse("cannot disarm from FAULT: it is latched, reset instead")

    def reset(self, t: float, reason: str = "") -> CommandResult:
        """FAULT → IDLE, clearing the recorded faults; refused from every other state."""
        if self._state == FAULT:
            self._faults.clear()
            return self._accept(t, IDLE, _with(reason, "fault reset"))
        return self._refuse(f"cannot reset from {self._state}: reset only clears FAULT")

    def estop(self, t: float, reason: str = "") -> CommandResult:
        """Any state → FAULT (quick stop, latched); recorded as a fault with code ``"estop"``."""
        text = _with(reason, "emergency stop")
        self._record_fault(t, ESTOP_CODE, text)
        if self._state == FAULT:
            return CommandResult(ok=True, state=FAULT, reason="already FAULT (e-stop recorded)")
        return self._accept(t, FAULT, f"{ESTOP_CODE}: {text}")

    # ------------------------------------------------------------------ events

    def plan_received(self, t: float, *, plan_t: float, deadline: float) -> Transition | None:
        """A valid plan computed from the state at ``plan_t`` arrived at ``t``, usable until ``deadline``.

        Its effective deadline is ``min(deadline, plan_t + plan_deadline)``. A plan
        already stale on arrival changes nothing. A fresh plan extends the deadline
        (in ARMED / RUNNING / SAFE) and starts RUNNING from ARMED, or from SAFE when
        ``auto_resume`` is set — unless the position is invalid (:meth:`position_check`).
        Ignored in IDLE and FAULT.
        """
        if self._state in (IDLE, FAULT):
            return None
        effective = min(deadline, plan_t + self._config.plan_deadline)
        if not (math.isfinite(effective) and t <= effective):
            return None
        self._plan_deadline = effective
        if not self._position_valid:
            return None
        if self._state == ARMED:
            return self._go(t, RUNNING, "fresh plan: tracking")
        if self._state == SAFE and self._config.auto_resume:
            return self._go(t, RUNNING, "fresh plan: resumed tracking (auto-resume)")
        return None

    def plan_invalid(self, t: float, reason: str) -> Transition | None:
        """A plan was rejected (malformed, non-finite ...): RUNNING → SAFE; otherwise nothing."""
        if self._state != RUNNING:
            return None
        self._plan_deadline = None
        return self._go(t, SAFE, f"invalid plan: {reason}")

    def service_lost(self, t: float) -> Transition | None:
        """The MPC service's liveliness token vanished: RUNNING → SAFE; otherwise nothing."""
        if self._state != RUNNING:
            return None
        return self._go(t, SAFE, "service lost (liveliness)")

    def position_check(self, t: float, *, valid: bool, mocap_age_s: float = math.inf) -> Transition | None:
        """The estimated position's validity at ``t`` (the loop reports it every cycle; ``mocap_age_s``
        s since the last mocap sample): invalid takes RUNNING → SAFE, and keeps a fresh plan from
        starting or resuming RUNNING until it is valid again; otherwise nothing."""
        self._position_valid = valid
        if valid or self._state != RUNNING:
            return None
        age = f"for {1e3 * mocap_age_s:.0f} ms" if math.isfinite(mocap_age_s) else "yet"
        return self._go(t, SAFE, f"position invalid: no mocap sample {age}")

    def fault(self, t: float, code: str, message: str = "") -> Transition | None:
        """A drive fault, sensor loss or exceeded limit: any state → FAULT (latched); always recorded."""
        code = code or "fault"
        self._record_fault(t, code, message)
        if self._state == FAULT:
            return None
        return self._go(t, FAULT, f"{code}: {message}" if message else code)

    def check_tilt(
        self,
        t: float,
        quat_actual_wxyz: Iterable[float],
        quat_reference_wxyz: Iterable[float] = (1.0, 0.0, 0.0, 0.0),
        limit_rad: float = TILT_LIMIT_RAD,
    ) -> Transition | None:
        """The tilt limit at robot time ``t``: the torso (``quat_actual_wxyz``) more than ``limit_rad``
        from the reference orientation (upright by default; the flip's turn while one is
        planned, see :func:`tilt_from_reference_rad`) → FAULT ``tilt_limit``. A quaternion that
        is not a rotation counts as beyond the limit."""
        try:
            tilt = tilt_from_reference_rad(quat_actual_wxyz, quat_reference_wxyz)
        except (TypeError, ValueError) as exc:
            return self.fault(t, TILT_CODE, f"tilt unknown: {exc}")
        if tilt <= limit_rad:
            return None
        return self.fault(
            t, TILT_CODE, f"tilt {math.degrees(tilt):.0f}° from the reference beyond {math.degrees(limit_rad):.0f}°"
        )

    def tick(self, t: float) -> Transition | None:
        """Check the deadlines at robot time ``t``: RUNNING past the plan's deadline → SAFE;
        SAFE for more than ``safe_timeout`` → IDLE."""
        if self._state == RUNNING and self._plan_deadline is not None and t > self._plan_deadline:
            late_ms = (t - self._plan_deadline) * 1e3
            return self._go(t, SAFE, f"plan stale: {late_ms:.1f} ms past its deadline")
        if self._state == SAFE and t - self._entered_at > self._config.safe_timeout:
            return self._go(t, IDLE, f"safe timeout: disarmed after {self._config.safe_timeout:g} s in SAFE")
        return None

    # ------------------------------------------------------------------ internals

    def _accept(self, t: float, to_state: SupervisorState, reason: str) -> CommandResult:
        transition = self._go(t, to_state, reason)
        return CommandResult(ok=True, state=self._state, reason=reason, transition=transition)

    def _refuse(self, reason: str) -> CommandResult:
        return CommandResult(ok=False, state=self._state, reason=reason)

    def _record_fault(self, t: float, code: str, message: str) -> None:
        """Keep a fault, its code and message cut to the wire's bounds (the oldest goes beyond ``max_faults``);
        a repeat of a kept one (:func:`fault_key`) counts in it and makes it the newest."""
        code, message = _clip(code, NAME_MAX), _clip(message, TEXT_MAX)
        key = fault_key(code, message)
        for i, kept in enumerate(self._faults):
            if kept.code == code and fault_key(kept.code, kept.message) == key:
                del self._faults[i]
                self._faults.append(
                    Fault(t=kept.t, code=code, message=message, count=kept.count + 1, first_t=kept.t, last_t=t)
                )
                return
        self._faults.append(Fault(t=t, code=code, message=message))

    def _go(self, t: float, to_state: SupervisorState, reason: str) -> Transition:
        reason = _clip(reason, TEXT_MAX)
        transition = Transition(t=t, from_state=self._state, to_state=to_state, reason=reason)
        self._state = to_state
        self._entered_at = t
        self._reason = reason
        if to_state in (IDLE, FAULT):
            self._plan_deadline = None
        self._history.append(transition)
        self._pending.append(transition)
        return transition


_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def fault_key(code: str, message: str) -> tuple[str, str]:
    """What makes two faults the same one: the code and the message with every number masked as ``#``."""
    return code, _NUMBER.sub("#", message)


def _clip(text: str, limit: int) -> str:
    """``text``, cut to ``limit`` characters (an ellipsis marks the cut)."""
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _with(reason: str, default: str) -> str:
    return f"{default}: {reason}" if reason else default
