"""``archer bench e2e``: state → plan latency over Zenoh between real processes.

Starts ``archer lowlevel --backend twin`` (real time, autostart, auto-resume) and
``archer service`` as child processes on a private loopback Zenoh config (a free
port on 127.0.0.1, multicast off, gossip over the loopback links so the three
processes form a mesh), waits until plans flow, then measures for
:data:`MEASURE_S` seconds from this process with :class:`deploy.status.StatusMonitor`:
for each plan, its receive time minus the receive time of the state it was computed
from (matched by ``Plan.state_seq``), both on this process's monotonic clock. That
is lowlevel → service (decode, MPC update, encode) → here, i.e. the service's whole
reaction time as the lowlevel sees it, plus one extra loopback hop for the state.

Prints ``{"state_to_plan_ms": {"p50", "p99"}}`` plus context (sample count, max,
rates, the MPC's own solve times, the supervisor state at the end, the children's CPUs:
the ``sim`` profile's ``cpus``).

Per-stage breakdown (``stages_ms``, :data:`STAGES`), per matched plan, from this process's
receive times and the service's own stage times in the plan's ``mpc/stats`` (one clock is not
needed for those: each is a duration on the service's ``CLOCK_MONOTONIC``):

- ``state_decode``: the service's subscriber decoding the state;
- ``state_wait``: from the decoded state to the start of its MPC update (the loop's tick);
- ``mpc_solve``: the update (``MpcStats.solve_ms``);
- ``plan_encode``: the plan's fields, validation and encoding;
- ``plan_put``: its ``put`` (BLOCK congestion control);
- ``transport``: the rest of the state → plan time: the state's delivery to the service
  minus its delivery here, the plan's delivery here, both subscribers' wake-ups.

``tail_stages_ms``: the same stages averaged over the plans at or above the p99 of
``state_to_plan_ms`` (where the tail comes from).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

from core import affinity
from core.module_names import qualified
from deploy.cli import cpus_argv
from deploy.errors import DeployError
from deploy.zenoh_session import free_loopback_port

#: Seconds of measurement.
MEASURE_S = 10.0
#: Longest wait for the first plans (process start-up, model build, first solves), s.
STARTUP_TIMEOUT_S = 90.0
#: Seconds a child gets to exit after SIGINT, then after SIGTERM, before SIGKILL.
STOP_GRACE_S = 5.0
ROBOT_ID = "e2e"
#: The per-plan stages of ``stages_ms`` (module docstring), in the order they happen.
STAGES = ("state_decode", "state_wait", "mpc_solve", "plan_encode", "plan_put", "transport")
#: The service's stage names in ``MpcStats.stages_ms`` (service.node.SERVICE_STAGES).
_SERVICE_STAGES = ("state_decode", "state_wait", "plan_encode", "plan_put")


class StageProbe:
    """Receive times of states, plans and stats on this process's monotonic clock (the Zenoh
    callbacks only store them), matched by the state's ``seq`` into per-plan stages."""

    def __init__(self, session: Any, robot_id: str) -> None:
        from core import messages, topics

        self._messages = messages
        self._lock = threading.Lock()
        self.state_rx: dict[int, float] = {}
        self.plan_rx: dict[int, float] = {}
        self.stats: dict[int, Any] = {}
        self._measuring = False
        self._subscribers = [
            session.declare_subscriber(topics.key(robot_id, name), self._handler(cls))
            for name, cls in (("state", messages.State), ("plan", messages.Plan), ("mpc_stats", messages.MpcStats))
        ]

    def _handler(self, cls: type) -> Any:
        def on_sample(sample: Any) -> None:
            now = time.monotonic()
            if not self._measuring:
                return
            try:
                msg = self._messages.decode(sample.payload.to_bytes(), cls)
            except Exception:  # counted by the StatusMonitor; a probe only skips it
                return
            with self._lock:
                if cls is self._messages.State:
                    self.state_rx[msg.seq] = now
                elif cls is self._messages.Plan:
                    self.plan_rx[msg.state_seq] = now
                else:
                    self.stats[msg.state_seq] = msg

        return on_sample

    def start(self) -> None:
        with self._lock:
            self.state_rx.clear()
            self.plan_rx.clear()
            self.stats.clear()
        self._measuring = True

    def stop(self) -> None:
        self._measuring = False

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()

    def samples(self) -> list[tuple[float, dict[str, float]]]:
        """Per matched plan: (state → plan ms, {stage: ms}); plans whose stats lack the service's
        stages are left out."""
        out = []
        with self._lock:
            for seq, plan_t in self.plan_rx.items():
                state_t, stats = self.state_rx.get(seq), self.stats.get(seq)
                if state_t is None or stats is None or not set(_SERVICE_STAGES) <= set(stats.stages_ms):
                    continue
                total = (plan_t - state_t) * 1e3
                stages = {name: float(stats.stages_ms[name]) for name in _SERVICE_STAGES}
                stages["mpc_solve"] = float(stats.solve_ms)
                stages["transport"] = total - sum(stages.values())
                out.append((total, {name: stages[name] for name in STAGES}))
        return out


def stage_summary(samples: Sequence[tuple[float, Mapping[str, float]]]) -> tuple[dict[str, Any], dict[str, float]]:
    """``stages_ms`` ({stage: {"p50", "p99"}}) and ``tail_stages_ms`` ({stage: mean ms over the
    samples at or above the p99 of the total}) of :meth:`StageProbe.samples`."""
    import numpy as np

    if not samples:
        return {}, {}
    totals = np.array([total for total, _ in samples])
    table = {name: np.array([stages[name] for _, stages in samples]) for name in STAGES}
    percentiles = {
        name: {"p50": round(float(np.percentile(v, 50)), 3), "p99": round(float(np.percentile(v, 99)), 3)}
        for name, v in table.items()
    }
    tail = totals >= np.percentile(totals, 99)
    return percentiles, {name: round(float(v[tail].mean()), 3) for name, v in table.items()}


def loopback_mesh_config(port: int) -> dict[str, Any]:
    """A Zenoh config table: rendezvous on ``tcp/127.0.0.1:port``, gossip over loopback, no multicast."""
    endpoint = f"tcp/127.0.0.1:{port}"
    return {
        "mode": "peer",
        "listen": {"endpoints": [endpoint]},
        "connect": {"endpoints": [endpoint]},
        "scouting": {
            "multicast": {"enabled": False},
            "gossip": {
                "enabled": True,
                "multihop": False,
                "autoconnect": {"peer": ["router", "peer"]},
                "autoconnect_strategy": {"peer": {"to_router": "always", "to_peer": "greater-zid"}},
            },
        },
    }


class Child:
    """An ``archer`` subcommand as a child process in its own process group, output to a log file."""

    def __init__(self, name: str, argv: Sequence[str], log_dir: Path, cpus: frozenset[int] = frozenset()) -> None:
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        self._log: IO[bytes] = self.log_path.open("wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", qualified("deploy.cli"), *cpus_argv(cpus), *argv],
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )

    def tail(self, lines: int = 15) -> str:
        text = self.log_path.read_text(errors="replace").splitlines()
        return "\n".join(text[-lines:])

    def stop(self) -> None:
        """SIGINT, then SIGTERM, then SIGKILL, each waited for at most :data:`STOP_GRACE_S`."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if self.proc.poll() is not None:
                break
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(timeout=STOP_GRACE_S)
            except subprocess.TimeoutExpired:
                continue
        self._log.close()


def bench_e2e(
    *, limits: str = "sim", measure_s: float = MEASURE_S, cpus: Mapping[str, frozenset[int]] | None = None
) -> dict[str, Any]:
    """Run the two processes, measure, stop them; the JSON-ready result. ``cpus``: where each
    child (``lowlevel``, ``service``) runs (missing or empty: where this process may)."""
    place = dict(cpus or {})
    from deploy.status import StatusMonitor
    from deploy.zenoh_session import open_session

    with tempfile.TemporaryDirectory(prefix="archer-e2e-") as tmp:
        tmp_dir = Path(tmp)
        port = free_loopback_port()
        config = tmp_dir / "zenoh.json5"
        config.write_text(json.dumps(loopback_mesh_config(port)))
        common = ["--zenoh-config", str(config), "--robot", ROBOT_ID, "--limits", limits]
        children: list[Child] = []
        try:
            with open_session(config) as session:
                monitor = StatusMonitor(session, ROBOT_ID, f"tcp/127.0.0.1:{port}")
                probe = StageProbe(session, ROBOT_ID)
                try:
                    children.append(
                        Child(
                            "lowlevel",
                            ["lowlevel", "--backend", "twin", "--autostart", "--auto-resume", *common],
                            tmp_dir,
                            place.get("lowlevel", frozenset()),
                        )
                    )
                    children.append(Child("service", ["service", *common], tmp_dir, place.get("service", frozenset())))
                    _wait_for_plans(monitor, children)
                    probe.start()
                    report = monitor.measure(measure_s)
                    probe.stop()
                finally:
                    probe.close()
                    monitor.close()
        finally:
            for child in reversed(children):
                child.stop()
    latency = report.state_to_plan_ms
    if latency.n == 0 or latency.p50 is None:
        raise DeployError("bench e2e: no plan could be matched to its state during the measurement")
    supervisor = report.supervisor
    stages, tail = stage_summary(probe.samples())
    return {
        "state_to_plan_ms": {"p50": latency.p50, "p99": latency.p99},
        "samples": latency.n,
        "max_ms": latency.max,
        "duration_s": measure_s,
        "rates_hz": report.rates_hz,
        "mpc_solve_ms": {"p50": report.mpc_solve_ms.p50, "p99": report.mpc_solve_ms.p99},
        "stages_ms": stages,
        "tail_stages_ms": tail,
        "supervisor_state": supervisor.state if supervisor is not None else None,
        "cpus": {name: affinity.format_cpus(place.get(name, ())) or "unpinned" for name in ("service", "lowlevel")},
    }


def _wait_for_plans(monitor: Any, children: Sequence[Child]) -> None:
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while time.monotonic() < deadline:
        for child in children:
            if child.proc.poll() is not None:
                raise DeployError(
                    f"bench e2e: {child.name} exited ({child.proc.returncode}) during start-up:\n{child.tail()}"
                )
        report = monitor.measure(0.5)
        if report.state_to_plan_ms.n >= 5:
            return
    tails = "\n".join(f"--- {c.name}:\n{c.tail()}" for c in children)
    raise DeployError(f"bench e2e: no plans within {STARTUP_TIMEOUT_S:g} s of start-up\n{tails}")


def run_e2e(args: argparse.Namespace) -> dict[str, Any]:
    """The ``e2e`` target of ``archer bench``: the children where the ``sim`` profile runs them
    (under ``archer --cpus``, where this process runs)."""
    from deploy.commands.up import profile_cpus

    placed = getattr(args, "cpus", None) is not None
    cpus = {} if placed else {name: profile_cpus("sim", name) for name in ("service", "lowlevel")}
    return bench_e2e(limits=getattr(args, "limits", "sim"), cpus=cpus)
