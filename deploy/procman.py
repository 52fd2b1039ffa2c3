"""The process supervisor behind ``archer up``: start children, stream their output, stop them cleanly.

:class:`ProcessManager` runs a list of :class:`ProcessSpec` (a name, a command
line, extra environment, whether it is optional, an optional readiness probe):

- each child runs in its own session (so its own process group): a Ctrl-C in the
  terminal reaches only the supervisor, which then stops the children itself;
- a child's ``nice`` is given to its session's *autogroup* (``/proc/PID/autogroup``): with
  Linux's autogroup scheduling (``/proc/sys/kernel/sched_autogroup_enabled``, on by default)
  the CPU is shared between sessions first, and a process's own nice value only ranks it
  within its session — a child alone in its session would get a full share whatever its
  ``nice -n``. Raising an autogroup's nice needs no privilege, lowering it below 0 (a
  real-time part of the stack) needs ``CAP_SYS_NICE`` or an ``RLIMIT_NICE`` (``ulimit -e``):
  without it the child runs at 0 and a warning says so. Where there is no autogroup (no
  ``/proc``, or scheduling without it) nothing is done;
- each child's stdout and stderr (merged, so their order is kept) are streamed
  line by line to ``out`` behind an aligned ``[name]`` prefix, colored when
  ``out`` is a terminal (and ``NO_COLOR`` is not set); the supervisor's own lines
  carry ``[archer]``; ``PYTHONUNBUFFERED=1`` is set so Python children stream;
- the run ends on SIGINT / SIGTERM, after ``duration`` seconds, when a required
  child exits (any exit of a long-running process is a failure: the rest are
  stopped and the result is non-zero) or when every child has exited; an optional
  child that exits only gives a warning, and is started again (the same command line)
  when its spec allows ``restarts``: at most that many times per run, the k-th after
  ``restart_backoff_s · 2^(k−1)`` s (its downtime is counted in the summary). A
  child's exit is reported with its name, exit code / signal, runtime and the last
  lines of its output;
- stopping is an escalation, every step bounded: SIGINT to every child's process
  group, wait ``grace`` s; SIGTERM, wait ``term_timeout`` s; SIGKILL, wait
  ``kill_timeout`` s. Children marked ``stop_last`` (a simulated bus that the others
  still use while they shut down) get their SIGINT once the others have exited, or
  after ``grace``. Another Ctrl-C while stopping skips to the next step.
  Once a child has exited, whatever is left in its process group is killed, so
  no grandchild outlives it;
- :meth:`ProcessManager.run` returns a :class:`RunSummary`: the exit code (0 when
  the stop was requested — duration or signal — and no required child failed, 1
  otherwise), the reason, and per child its exit code, runtime and how it ended.

Readiness (:class:`ReadyProbe`): a child is *ready* when a line of its output
matches ``pattern`` (the first group, or the whole match, is the detail) or when
a TCP connection to ``tcp`` succeeds; ``on_ready(name, detail)`` is called once.
"""

from __future__ import annotations

import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import FrameType
from typing import Literal, TextIO

from deploy.child_process import describe_exit, isatty, read_lines, set_autogroup_nice, show_command
from deploy.errors import DeployError

#: How a child ended: it exited by itself, or after the supervisor's SIGINT / SIGTERM / SIGKILL;
#: "not started" when the run ended before it was launched; "unreaped" when even SIGKILL did not end it in time.
Ending = Literal["exited", "SIGINT", "SIGTERM", "SIGKILL", "not started", "unreaped"]

#: Name of the supervisor's own output prefix.
LABEL = "archer"
#: Seconds between checks of the children, the clock and the signals.
POLL_S = 0.05
#: Seconds between TCP readiness attempts.
TCP_PROBE_PERIOD_S = 0.25
#: Seconds waited for the rest of an exited child's output before reporting it.
TAIL_WAIT_S = 1.0
#: Most restarts a :class:`ProcessSpec` may ask for.
RESTARTS_MAX = 10
#: Seconds waited for a reader thread after its child's pipe closed.
READER_JOIN_S = 1.0

_ENDINGS: Mapping[signal.Signals, Ending] = {
    signal.SIGINT: "SIGINT",
    signal.SIGTERM: "SIGTERM",
    signal.SIGKILL: "SIGKILL",
}
_COLORS = ("36", "33", "35", "32", "34", "91", "96", "93", "95", "92")
_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")


@dataclass(frozen=True, slots=True)
class ReadyProbe:
    """When a child counts as ready: an output line matching ``pattern``, or ``tcp`` = (host, port) accepting."""

    pattern: str | None = None
    tcp: tuple[str, int] | None = None


@dataclass(frozen=True, slots=True)
class ProcessSpec:
    """A child: ``name`` (``[A-Za-z0-9_.-]``), ``argv``, ``env`` added to the supervisor's environment,
    ``optional`` (may exit with a warning), ``cwd``, ``ready`` probe, ``nice`` (−20–19) of its
    session's autogroup (see the module docstring; the process's own nice is the ``argv``'s
    business, e.g. ``nice -n``), ``stop_last``: stopped once the others have exited (see the
    module docstring); ``restarts``: how many times an ``optional`` child that exits is started
    again, the k-th after ``restart_backoff_s · 2^(k−1)`` s."""

    name: str
    argv: tuple[str, ...]
    env: Mapping[str, str] = field(default_factory=dict)
    optional: bool = False
    cwd: str | None = None
    ready: ReadyProbe | None = None
    nice: int = 0
    stop_last: bool = False
    restarts: int = 0
    restart_backoff_s: float = 1.0

    def __post_init__(self) -> None:
        if not _NAME.match(self.name):
            raise DeployError(f"process name {self.name!r}: must be 1+ characters of [A-Za-z0-9_.-]")
        if not self.argv:
            raise DeployError(f"process {self.name}: empty command line")
        if not -20 <= self.nice <= 19:
            raise DeployError(f"process {self.name}: nice {self.nice} outside -20..19")
        if not 0 <= self.restarts <= RESTARTS_MAX or (self.restarts and not self.optional):
            raise DeployError(
                f"process {self.name}: restarts {self.restarts}: 0-{RESTARTS_MAX}, and only for an optional process"
            )
        if not 0.0 < self.restart_backoff_s <= 600.0:
            raise DeployError(f"process {self.name}: restart_backoff_s {self.restart_backoff_s}: must be in (0, 600]")


@dataclass(frozen=True, slots=True)
class StopPolicy:
    """Seconds to wait after SIGINT (``grace``), after SIGTERM (``term_timeout``), after SIGKILL (``kill_timeout``)."""

    grace: float = 5.0
    term_timeout: float = 3.0
    kill_timeout: float = 2.0

    def __post_init__(self) -> None:
        for name in ("grace", "term_timeout", "kill_timeout"):
            if not getattr(self, name) > 0.0:
                raise DeployError(f"stop policy {name} must be > 0 s, got {getattr(self, name)!r}")


@dataclass(frozen=True, slots=True)
class ChildResult:
    """How one child ended: ``returncode`` (negative: killed by that signal; None: not started / unreaped),
    ``runtime`` s, ``ended`` (see :data:`Ending`), the ``last_lines`` of its output; ``restarts`` how often
    it was started again and ``downtime`` the seconds it was not running in between."""

    name: str
    argv: tuple[str, ...]
    optional: bool
    returncode: int | None
    runtime: float
    ended: Ending
    last_lines: tuple[str, ...]
    restarts: int = 0
    downtime: float = 0.0

    @property
    def exit_description(self) -> str:
        return describe_exit(self.returncode)


@dataclass(frozen=True, slots=True)
class RunSummary:
    """The result of a run: ``exit_code`` (0 = requested stop, no required failure), ``reason``, ``children``."""

    exit_code: int
    reason: str
    children: tuple[ChildResult, ...]

    def child(self, name: str) -> ChildResult:
        for c in self.children:
            if c.name == name:
                return c
        raise KeyError(name)

    def format(self) -> str:
        """A small table: one row per child."""
        width = max([len("process"), *(len(c.name) for c in self.children)])
        rows = [f"{'process':<{width}}  {'result':<22}  {'runtime':>9}  ended"]
        for c in self.children:
            kind = " (optional)" if c.optional else ""
            again = f", restarted {c.restarts}× ({c.downtime:.1f} s not running)" if c.restarts else ""
            rows.append(f"{c.name:<{width}}  {c.exit_description:<22}  {c.runtime:>8.1f}s  {c.ended}{kind}{again}")
        return "\n".join(rows)


class _Child:
    """Bookkeeping of one launched child."""

    def __init__(self, spec: ProcessSpec, tail_lines: int) -> None:
        self.spec = spec
        self.popen: subprocess.Popen[bytes] | None = None
        self.reader: threading.Thread | None = None
        self.started_at = 0.0
        self.ended_at: float | None = None
        self.returncode: int | None = None
        self.stop_signal: Ending = "exited"
        self.eof = False
        self.ready = False
        self.next_tcp_probe = 0.0
        self.tail: deque[str] = deque(maxlen=tail_lines)
        self.pattern = re.compile(spec.ready.pattern) if spec.ready and spec.ready.pattern else None
        self.first_started_at: float | None = None
        self.restarts = 0
        self.downtime = 0.0
        self.restart_at: float | None = None

    @property
    def running(self) -> bool:
        return self.popen is not None and self.returncode is None


class ProcessManager:
    """Runs :class:`ProcessSpec` children until a stop; see the module docstring.

    ``out`` receives every line; ``color`` forces colors on/off (None: when ``out``
    is a terminal and ``NO_COLOR`` is unset); ``tail_lines`` lines of each child's
    output are kept for its exit report; ``on_ready(name, detail)`` is called
    when a child's :class:`ReadyProbe` fires (default: a line on ``out``);
    ``clock`` is the monotonic clock used for runtimes and the duration.
    """

    def __init__(
        self,
        specs: Sequence[ProcessSpec],
        *,
        out: TextIO | None = None,
        color: bool | None = None,
        stop: StopPolicy | None = None,
        tail_lines: int = 20,
        on_ready: Callable[[str, str], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        names = [s.name for s in specs]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise DeployError(f"duplicate process names: {', '.join(duplicates)}")
        if LABEL in names:
            raise DeployError(f"process name {LABEL!r} is reserved for the supervisor's own messages")
        self._out = out if out is not None else sys.stdout
        if color is None:
            color = isatty(self._out) and not os.environ.get("NO_COLOR")
        self._color = color
        self._stop = stop if stop is not None else StopPolicy()
        self._on_ready = on_ready
        self._clock = clock
        self._children = [_Child(s, tail_lines) for s in specs]
        self._width = max(len(n) for n in [*names, LABEL]) + 2
        self._lines: queue.Queue[tuple[int, str | None]] = queue.Queue()
        self._signals: list[int] = []
        self._stop_reason = ""
        self._used = False

    # ------------------------------------------------------------------ public

    def run(self, duration: float | None = None) -> RunSummary:
        """Start every child, supervise until a stop, stop them all; at most once per manager."""
        if self._used:
            raise DeployError("a ProcessManager runs once; make a new one")
        self._used = True
        if duration is not None and not duration > 0.0:
            raise DeployError(f"duration must be > 0 s, got {duration!r}")
        previous = self._install_signal_handlers()
        try:
            exit_code, reason = self._start_all()
            if not reason:
                exit_code, reason = self._supervise(duration)
            # a signal that caused the stop is not an escalation; any later one is
            baseline = min(len(self._signals), 1)
            self._say(f"stopping: {reason}")
            self._stop_all(baseline)
            self._join_readers()
        finally:
            self._restore_signal_handlers(previous)
        return self._summary(exit_code, reason)

    def say(self, text: str) -> None:
        """Write one line behind the supervisor's own ``[archer]`` prefix."""
        self._say(text)

    def request_stop(self, reason: str) -> None:
        """Ask a running :meth:`run` to stop everything (e.g. from an ``on_ready`` callback); the run exits 0."""
        if not self._stop_reason:
            self._stop_reason = reason or "stop requested"

    # ------------------------------------------------------------------ phases

    def _start_all(self) -> tuple[int, str]:
        for index, child in enumerate(self._children):
            if self._signals:
                return 0, f"{signal.Signals(self._signals[0]).name} received while starting"
            problem = self._launch(index, child)
            if problem:
                return 1, problem
        return 0, ""

    def _launch(self, index: int, child: _Child) -> str:
        """Start ``child`` (again); "" when started, else what went wrong."""
        spec = child.spec
        try:
            child.popen = subprocess.Popen(
                list(spec.argv),
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                env={**os.environ, "PYTHONUNBUFFERED": "1", **spec.env},
                cwd=spec.cwd,
                start_new_session=True,
            )
        except OSError as exc:
            self._say(f"could not start {spec.name} ({show_command(spec.argv)}): {exc}")
            return f"could not start {spec.name}: {exc}"
        child.started_at = self._clock()
        if child.first_started_at is None:
            child.first_started_at = child.started_at
        child.returncode, child.ended_at, child.eof, child.ready = None, None, False, False
        child.next_tcp_probe = child.started_at
        if spec.nice:
            problem = set_autogroup_nice(child.popen.pid, spec.nice)
            if problem:
                hint = " (a negative nice needs CAP_SYS_NICE or `ulimit -e`)" if spec.nice < 0 else ""
                self._say(f"warning: {spec.name}: its session's nice stays 0, not {spec.nice}: {problem}{hint}")
        assert child.popen.stdout is not None
        child.reader = threading.Thread(
            target=read_lines,
            args=(index, child.popen.stdout, self._lines),
            name=f"procman-{spec.name}",
            daemon=True,
        )
        child.reader.start()
        kind = " (optional)" if spec.optional else ""
        again = f" again ({child.restarts} of {spec.restarts})" if child.restarts else ""
        self._say(f"started {spec.name}{kind}{again} pid {child.popen.pid}: {show_command(spec.argv)}")
        return ""

    def _restart_due(self) -> None:
        """Start again every child whose restart time has come (:meth:`_report_exit` schedules it)."""
        now = self._clock()
        for index, child in enumerate(self._children):
            if child.restart_at is not None and now >= child.restart_at:
                child.restart_at = None
                child.restarts += 1
                child.downtime += now - (child.ended_at if child.ended_at is not None else now)
                self._launch(index, child)

    def _supervise(self, duration: float | None) -> tuple[int, str]:
        started = self._clock()
        while True:
            self._pump(POLL_S)
            self._probe_ready()
            for child in self._children:
                if child.running and self._reap(child):
                    failure = self._report_exit(child)
                    if failure:
                        return 1, failure
            self._restart_due()
            if self._signals:
                return 0, f"{signal.Signals(self._signals[0]).name} received"
            if self._stop_reason:
                return 0, self._stop_reason
            if duration is not None and self._clock() - started >= duration:
                return 0, f"duration {duration:g} s reached"
            if not any(c.running or c.restart_at is not None for c in self._children):
                return 0, "every process exited"

    def _stop_all(self, baseline: int) -> None:
        """Escalate SIGINT → SIGTERM → SIGKILL; each signal received beyond ``baseline`` cuts one wait short."""
        skipped = 0
        running = [c for c in self._children if c.running]
        staged = any(c.spec.stop_last for c in running) and not all(c.spec.stop_last for c in running)
        # (signal, wait, whether the stop_last children wait for the next step)
        steps = [(signal.SIGINT, self._stop.grace, True)] if staged else []
        steps += [
            (signal.SIGINT, self._stop.grace, False),
            (signal.SIGTERM, self._stop.term_timeout, False),
            (signal.SIGKILL, self._stop.kill_timeout, False),
        ]
        interrupted: set[int] = set()
        for sig, timeout, hold_last in steps:
            alive = [c for c in self._children if c.running and not self._reap(c)]
            if not alive:
                break
            targets = [c for c in alive if not (hold_last and c.spec.stop_last)]
            if sig == signal.SIGINT:
                targets = [c for c in targets if id(c) not in interrupted]
                interrupted.update(id(c) for c in targets)
            if not targets:
                continue
            if sig != signal.SIGINT:
                self._say(f"{', '.join(c.spec.name for c in alive)} still running: sending {sig.name}")
            for child in targets:
                child.stop_signal = _ENDINGS[sig]
                self._signal_group(child, sig)
            deadline = self._clock() + timeout
            while self._clock() < deadline:
                if len(self._signals) - baseline > skipped:
                    skipped += 1
                    break
                self._pump(min(POLL_S, max(0.0, deadline - self._clock())))
                if not [c for c in targets if c.running and not self._reap(c)]:
                    break
        for child in self._children:
            if child.running and not self._reap(child):
                child.stop_signal = "unreaped"
                self._say(
                    f"{child.spec.name} (pid {child.popen.pid if child.popen else '?'}) did not exit after SIGKILL"
                )
        self._pump(0.0)

    def _join_readers(self) -> None:
        deadline = self._clock() + READER_JOIN_S
        for child in self._children:
            if child.reader is not None:
                child.reader.join(timeout=max(0.0, deadline - self._clock()))
        self._pump(0.0)

    # ------------------------------------------------------------------ children

    def _reap(self, child: _Child) -> bool:
        """True once ``child`` has exited; kills what is left of its process group, then reaps it."""
        popen = child.popen
        if popen is None:
            return False
        if child.returncode is not None:
            return True
        try:
            info = os.waitid(os.P_PID, popen.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
        except ChildProcessError:
            info = None
            if popen.poll() is None:
                return False
        else:
            if info is None:
                return False
            # The exited leader is a zombie until reaped, so its group id cannot be reused yet.
            self._signal_group(child, signal.SIGKILL)
        child.returncode = popen.wait(timeout=READER_JOIN_S)
        child.ended_at = self._clock()
        return True

    def _signal_group(self, child: _Child, sig: signal.Signals) -> None:
        if child.popen is None:
            return
        try:
            os.killpg(child.popen.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def _report_exit(self, child: _Child) -> str:
        """Report an unrequested exit; the failure reason when the child was required, else ""."""
        deadline = self._clock() + TAIL_WAIT_S
        while not child.eof and self._clock() < deadline:
            self._pump(POLL_S)
        spec = child.spec
        runtime = (child.ended_at or self._clock()) - child.started_at
        what = describe_exit(child.returncode)
        if spec.optional and child.restarts < spec.restarts:
            delay = spec.restart_backoff_s * 2.0**child.restarts
            child.restart_at = self._clock() + delay
            self._say(
                f"warning: optional process {spec.name} ended ({what}) after {runtime:.1f} s; "
                f"starting it again in {delay:g} s ({child.restarts + 1} of {spec.restarts})"
            )
        elif spec.optional:
            self._say(f"warning: optional process {spec.name} ended ({what}) after {runtime:.1f} s; continuing")
        else:
            self._say(f"required process {spec.name} ended ({what}) after {runtime:.1f} s")
        if child.tail:
            self._say(f"last output of {spec.name}:")
            for line in child.tail:
                self._say(f"  | {line}")
        return "" if spec.optional else f"required process {spec.name} ended ({what})"

    def _probe_ready(self) -> None:
        now = self._clock()
        for child in self._children:
            probe = child.spec.ready
            if child.ready or probe is None or probe.tcp is None or not child.running or now < child.next_tcp_probe:
                continue
            child.next_tcp_probe = now + TCP_PROBE_PERIOD_S
            host, port = probe.tcp
            try:
                with socket.create_connection((host, port), timeout=0.1):
                    pass
            except OSError:
                continue
            self._mark_ready(child, f"{host}:{port}")

    def _mark_ready(self, child: _Child, detail: str) -> None:
        child.ready = True
        if self._on_ready is not None:
            self._on_ready(child.spec.name, detail)
        else:
            self._say(f"{child.spec.name} ready: {detail}")

    # ------------------------------------------------------------------ output

    def _pump(self, timeout: float) -> None:
        """Print every queued line, waiting up to ``timeout`` s for the first."""
        try:
            item = self._lines.get(timeout=timeout) if timeout > 0.0 else self._lines.get_nowait()
        except queue.Empty:
            return
        while True:
            index, line = item
            child = self._children[index]
            if line is None:
                child.eof = True
            else:
                child.tail.append(line)
                self._write(child.spec.name, index, line)
                if child.pattern is not None and not child.ready:
                    match = child.pattern.search(line)
                    if match:
                        self._mark_ready(child, match.group(1) if match.groups() else match.group(0))
            try:
                item = self._lines.get_nowait()
            except queue.Empty:
                return

    def _say(self, text: str) -> None:
        self._write(LABEL, None, text)

    def _write(self, name: str, index: int | None, text: str) -> None:
        prefix = f"[{name}]".ljust(self._width)
        if self._color:
            code = "1" if index is None else _COLORS[index % len(_COLORS)]
            prefix = f"\x1b[{code}m{prefix}\x1b[0m"
        self._out.write(f"{prefix} {text}\n")
        self._out.flush()

    def _summary(self, exit_code: int, reason: str) -> RunSummary:
        results = []
        for child in self._children:
            if child.popen is None:
                results.append(
                    ChildResult(child.spec.name, child.spec.argv, child.spec.optional, None, 0.0, "not started", ())
                )
                continue
            end = child.ended_at if child.ended_at is not None else self._clock()
            results.append(
                ChildResult(
                    name=child.spec.name,
                    argv=child.spec.argv,
                    optional=child.spec.optional,
                    returncode=child.returncode,
                    runtime=end - (child.first_started_at or child.started_at),
                    ended=child.stop_signal,
                    last_lines=tuple(child.tail),
                    restarts=child.restarts,
                    downtime=child.downtime,
                )
            )
        return RunSummary(exit_code=exit_code, reason=reason, children=tuple(results))

    # ------------------------------------------------------------------ signals

    def _install_signal_handlers(self) -> dict[int, object]:
        if threading.current_thread() is not threading.main_thread():
            return {}
        previous: dict[int, object] = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, self._on_signal)
        return previous

    def _restore_signal_handlers(self, previous: Mapping[int, object]) -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self._signals.append(signum)
