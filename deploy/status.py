"""What is running on the wire, measured from one process: the logic behind ``archer status``.

:func:`collect` listens to one robot's keys for a window (≈ 2 s) on an open Zenoh
session and returns a :class:`StatusReport`:

- ``alive``: the processes whose liveliness tokens ``alive/<process>`` exist; the screen lists
  every process of the stack (:data:`STACK_PROCESSES`) as alive or "not running", then any other;
- ``supervisor``: the last ``lowlevel/status`` (state, reason, backend, robot time,
  plan age, overruns, faults, the lowlevel's count of rejected payloads);
- ``rates_hz``: messages per second received on ``state``, ``plan``, ``mpc/stats``,
  ``truth`` and ``lowlevel/status``, from the first to the last sample of each
  (None with fewer than two samples);
- ``state_to_plan_ms``: for each plan, its receive time minus the receive time of the
  state whose ``seq`` equals the plan's ``state_seq`` — both clocks are this
  process's ``time.monotonic``, so it is the round trip lowlevel → service → lowlevel
  as seen from here, including the MPC solve;
- ``mpc_solve_ms`` (``MpcStats.solve_ms``) and ``loop_period_ms`` (the lowlevel's own
  p50/p99) percentiles; ``setpoint_status`` (the service's word on the last setpoint);
- ``decode_errors``: the lowlevel's count and this tool's own per key.

Every wait is bounded: the liveliness query has a timeout, the window is fixed, and
nothing blocks on a process that is not there. :func:`format_report` renders one screen and
:func:`health_line` one line of it (``archer up``'s periodic summary, :mod:`deploy.console`).
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import msgspec
import numpy as np
import zenoh

from core import messages, topics
from core.errors import WireError

#: Default measurement window, s.
DEFAULT_WINDOW_S = 2.0
#: Longest wait for a reply to the liveliness query, s.
LIVELINESS_TIMEOUT_S = 1.0
#: States remembered for matching plans to the state they were computed from.
STATE_MEMORY = 4096
#: Topics whose rates are measured (names of :data:`core.topics.TOPICS`).
RATE_TOPICS = ("state", "plan", "mpc_stats", "truth", "lowlevel_status")
#: The processes of a stack (``archer up``), by liveliness name, in the order listed.
STACK_PROCESSES = ("hil", "service", "lowlevel", "dashboard", "recorder", "mocap")


@dataclass
class Percentiles:
    """p50 / p99 / max of ``n`` samples (ms); None when there are none."""

    n: int = 0
    p50: float | None = None
    p99: float | None = None
    max: float | None = None

    @classmethod
    def of(cls, values: list[float]) -> Percentiles:
        if not values:
            return cls()
        arr = np.asarray(values, dtype=float)
        return cls(
            n=len(values),
            p50=float(np.percentile(arr, 50)),
            p99=float(np.percentile(arr, 99)),
            max=float(arr.max()),
        )


@dataclass
class SupervisorView:
    """The last ``lowlevel/status`` seen (see :class:`core.messages.LowlevelStatus`)."""

    state: str
    reason: str
    backend: str
    t: float
    plan_age_ms: float | None
    overruns: int
    decode_errors: int
    faults: list[str]
    recording: bool = False  # the lowlevel saw a recorder writing in the last few seconds


@dataclass
class StatusReport:
    """One measurement; see the module docstring for each field."""

    robot_id: str
    endpoint: str
    window_s: float
    alive: list[str]
    supervisor: SupervisorView | None
    rates_hz: dict[str, float | None]
    counts: dict[str, int]
    state_to_plan_ms: Percentiles
    mpc_solve_ms: Percentiles
    loop_period_ms: dict[str, float | None]
    setpoint_status: str | None
    decode_errors: dict[str, int] = field(default_factory=dict)

    @property
    def anything_alive(self) -> bool:
        """A token or any sample was seen."""
        return bool(self.alive) or any(self.counts.values())

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (``archer status --json``)."""
        out = asdict(self)
        out["anything_alive"] = self.anything_alive
        return out


class _Listener:
    """Zenoh callbacks store receive times and the last messages; nothing else runs in them."""

    def __init__(
        self,
        session: zenoh.Session,
        robot_id: str,
        on_status: Callable[[messages.LowlevelStatus], None] | None = None,
    ) -> None:
        self.robot_id = robot_id
        self._on_status = on_status
        self._lock = threading.Lock()
        self.times: dict[str, list[float]] = {name: [] for name in RATE_TOPICS}
        self.state_rx: OrderedDict[int, float] = OrderedDict()
        self.latencies_ms: list[float] = []
        self.solve_ms: list[float] = []
        self.last_status: messages.LowlevelStatus | None = None
        self.last_stats: messages.MpcStats | None = None
        self.decode_errors: dict[str, int] = {}
        self.alive: set[str] = set()
        self._entities: list[Any] = [
            session.declare_subscriber(topics.key(robot_id, name), self._handler(name)) for name in RATE_TOPICS
        ]
        self._entities.append(
            session.liveliness().declare_subscriber(topics.alive_keyexpr(robot_id), self._on_alive, history=True)
        )

    def _handler(self, name: str) -> Any:
        cls = topics.TOPICS[name].message_type

        def on_sample(sample: zenoh.Sample) -> None:
            now = time.monotonic()
            try:
                msg = messages.decode(sample.payload.to_bytes(), cls, key=str(sample.key_expr))
            except WireError:
                with self._lock:
                    self.decode_errors[name] = self.decode_errors.get(name, 0) + 1
                return
            with self._lock:
                self.times[name].append(now)
                if isinstance(msg, messages.State):
                    self.state_rx[msg.seq] = now
                    while len(self.state_rx) > STATE_MEMORY:
                        self.state_rx.popitem(last=False)
                elif isinstance(msg, messages.Plan):
                    rx = self.state_rx.get(msg.state_seq)
                    if rx is not None:
                        self.latencies_ms.append((now - rx) * 1e3)
                elif isinstance(msg, messages.MpcStats):
                    self.solve_ms.append(msg.solve_ms)
                    self.last_stats = msg
                elif isinstance(msg, messages.LowlevelStatus):
                    self.last_status = msg
            if self._on_status is not None and isinstance(msg, messages.LowlevelStatus):
                self._on_status(msg)

        return on_sample

    def _on_alive(self, sample: zenoh.Sample) -> None:
        process = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(process)
            else:
                self.alive.discard(process)

    def seen_anything(self) -> bool:
        with self._lock:
            return bool(self.alive) or any(self.times.values())

    def reset(self) -> None:
        """Forget the samples (not the tokens): the window starts now."""
        with self._lock:
            for values in self.times.values():
                values.clear()
            self.latencies_ms.clear()
            self.solve_ms.clear()
            self.decode_errors.clear()

    def report(self, endpoint: str, window_s: float) -> StatusReport:
        with self._lock:
            rates = {topics.TOPICS[n].suffix: _rate(self.times[n]) for n in RATE_TOPICS}
            counts = {topics.TOPICS[n].suffix: len(self.times[n]) for n in RATE_TOPICS}
            status, stats = self.last_status, self.last_stats
            latencies, solve = list(self.latencies_ms), list(self.solve_ms)
            errors = {topics.TOPICS[n].suffix: c for n, c in self.decode_errors.items()}
            alive = sorted(self.alive)
        supervisor = None
        loop_period: dict[str, float | None] = {"p50": None, "p99": None, "max": None}
        if status is not None:
            supervisor = SupervisorView(
                state=status.state,
                reason=status.reason,
                backend=status.backend,
                t=status.t,
                plan_age_ms=status.plan_age_ms,
                overruns=status.overruns,
                decode_errors=status.decode_errors,
                faults=[f"{f.code}: {f.message}" if f.message else f.code for f in status.faults],
                recording=status.recording,
            )
            loop_period = {
                "p50": status.loop_period_ms_p50,
                "p99": status.loop_period_ms_p99,
                "max": status.loop_period_ms_max,
            }
            errors["lowlevel"] = status.decode_errors
        return StatusReport(
            robot_id=self.robot_id,
            endpoint=endpoint,
            window_s=window_s,
            alive=alive,
            supervisor=supervisor,
            rates_hz=rates,
            counts=counts,
            state_to_plan_ms=Percentiles.of(latencies),
            mpc_solve_ms=Percentiles.of(solve),
            loop_period_ms=loop_period,
            setpoint_status=stats.setpoint_status if stats is not None else None,
            decode_errors=errors,
        )

    def close(self) -> None:
        for entity in self._entities:
            entity.undeclare()


def _rate(times: list[float]) -> float | None:
    if len(times) < 2 or times[-1] <= times[0]:
        return None
    return (len(times) - 1) / (times[-1] - times[0])


class StatusMonitor:
    """Subscriptions kept open across windows (``--watch``); :meth:`measure` returns one report.

    ``on_status`` is called with every ``lowlevel/status`` received (on Zenoh's thread).
    """

    def __init__(
        self,
        session: zenoh.Session,
        robot_id: str,
        endpoint: str,
        on_status: Callable[[messages.LowlevelStatus], None] | None = None,
    ) -> None:
        self.session = session
        self.robot_id = topics.validate_robot_id(robot_id)
        self.endpoint = endpoint
        self._listener = _Listener(session, self.robot_id, on_status)
        self._window_start = time.monotonic()
        for reply in session.liveliness().get(topics.alive_keyexpr(self.robot_id), timeout=LIVELINESS_TIMEOUT_S):
            if reply.ok is not None:
                self._listener.alive.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])

    def wait_for_anything(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for a token or a sample; True when one came."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._listener.seen_anything():
                return True
            time.sleep(0.05)
        return self._listener.seen_anything()

    def measure(self, window_s: float = DEFAULT_WINDOW_S) -> StatusReport:
        """Listen for ``window_s`` seconds and report."""
        if not (math.isfinite(window_s) and window_s > 0.0):
            raise ValueError(f"window {window_s!r} s: must be > 0")
        self._listener.reset()
        time.sleep(window_s)
        return self._listener.report(self.endpoint, window_s)

    def snapshot(self) -> StatusReport:
        """What has been received since the last window started, without waiting."""
        return self._listener.report(self.endpoint, 0.0)

    def take(self) -> StatusReport:
        """What has been received since the last window started, and start the next window now."""
        now = time.monotonic()
        report = self._listener.report(self.endpoint, now - self._window_start)
        self._listener.reset()
        self._window_start = now
        return report

    def close(self) -> None:
        self._listener.close()


def collect(
    session: zenoh.Session,
    robot_id: str = topics.DEFAULT_ROBOT_ID,
    *,
    endpoint: str = "",
    window_s: float = DEFAULT_WINDOW_S,
    discover_s: float = 1.5,
) -> StatusReport:
    """One :class:`StatusReport`: wait up to ``discover_s`` for anything, then measure ``window_s``.

    When nothing shows up within ``discover_s`` the (empty) report comes back at once.
    """
    monitor = StatusMonitor(session, robot_id, endpoint)
    try:
        if not monitor.wait_for_anything(discover_s):
            return monitor.snapshot()
        return monitor.measure(window_s)
    finally:
        monitor.close()


def nothing_alive_message(endpoint: str) -> str:
    """What ``archer status`` says when no process answers."""
    return f"no archer process alive on {endpoint}: start one with `archer up`"


def _ms(p: Percentiles) -> str:
    if p.n == 0 or p.p50 is None or p.p99 is None:
        return "—"
    return f"p50 {p.p50:.2f} ms  p99 {p.p99:.2f} ms  (n = {p.n})"


def format_report(report: StatusReport) -> str:
    """One screen of text."""
    lines = [f"archer status: robot {report.robot_id} on {report.endpoint} ({report.window_s:g} s window)"]
    others = [p for p in report.alive if p not in STACK_PROCESSES]
    listed = [f"{p} {'alive' if p in report.alive else 'not running'}" for p in STACK_PROCESSES]
    lines.append(f"processes:      {', '.join(listed + [f'{p} alive' for p in others])}")
    sup = report.supervisor
    if sup is None:
        lines.append("supervisor:     no lowlevel/status received")
    else:
        age = "none" if sup.plan_age_ms is None else f"{sup.plan_age_ms:.1f} ms"
        lines.append(f"supervisor:     {sup.state} ({sup.reason or 'no reason given'})")
        lines.append(f"                backend {sup.backend}, robot t = {sup.t:.3f} s, plan age {age}")
        lines.append(f"recording:      {'yes' if sup.recording else 'no (no recorder writing)'}")
        lines.append(f"faults:         {'; '.join(sup.faults[-3:]) if sup.faults else 'none'}")
    rates = "  ".join(f"{k} {'—' if v is None else f'{v:.1f}'}" for k, v in report.rates_hz.items())
    lines.append(f"rates (Hz):     {rates}")
    lines.append(f"state → plan:   {_ms(report.state_to_plan_ms)}")
    lines.append(f"MPC solve:      {_ms(report.mpc_solve_ms)}")
    lp = report.loop_period_ms
    if lp["p50"] is None or lp["p99"] is None:
        lines.append("loop period:    —")
    else:
        overruns = f", overruns {sup.overruns}" if sup is not None else ""
        lines.append(f"loop period:    p50 {lp['p50']:.2f} ms  p99 {lp['p99']:.2f} ms{overruns}")
    errors = ", ".join(f"{k} {v}" for k, v in sorted(report.decode_errors.items())) or "none"
    lines.append(f"decode errors:  {errors}")
    lines.append(f"setpoint:       {report.setpoint_status or '—'}")
    return "\n".join(lines)


def _opt(value: float | None, fmt: str) -> str:
    return "—" if value is None else format(value, fmt)


def health_line(report: StatusReport) -> str:
    """One line: supervisor state, state and plan rates (Hz), MPC solve and loop period p99 (ms), faults."""
    sup = report.supervisor
    faults = "none"
    if sup is not None and sup.faults:
        faults = f"{len(sup.faults)} (last {sup.faults[-1]})"
    return (
        f"health: {sup.state if sup is not None else 'no lowlevel/status'}, "
        f"state {_opt(report.rates_hz.get('state'), '.0f')} Hz, plan {_opt(report.rates_hz.get('plan'), '.1f')} Hz, "
        f"MPC p99 {_opt(report.mpc_solve_ms.p99, '.2f')} ms, loop p99 {_opt(report.loop_period_ms['p99'], '.2f')} ms, "
        f"faults {faults}"
    )


def report_from_json(table: dict[str, Any]) -> StatusReport:
    """The inverse of :meth:`StatusReport.to_json` (for tools reading ``archer status --json``)."""
    table = {k: v for k, v in table.items() if k != "anything_alive"}
    return msgspec.convert(table, StatusReport)
