"""Events once (issue 23): a fault storm is one counted fault in the status and a few lines in
``archer log info``; the lowlevel's audit trail of commands reaches the session; ``archer up``'s
console writes one line per supervisor state change (repeats collapsed) and a health line."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import pytest
from mcap.writer import CompressionType, Writer
from support import free_port

from core import messages as m
from core import topics
from core.params import Robot
from deploy import cli, mcap_tools
from deploy.console import ConsoleWatcher
from deploy.recorder import SESSION_METADATA, wire_channels
from deploy.zenoh_session import open_session
from lowlevel.backends import open_backend
from lowlevel.config import load_lowlevel_config
from lowlevel.loop import LowlevelLoop
from lowlevel.supervisor import TILT_CODE, Supervisor

ROBOT = "events"
T0_NS = 1_700_000_000 * 1_000_000_000
STORM_CYCLES = 10_000  # 10 s at 1 kHz
STATUS_EVERY = 20  # a status every 20 cycles: 50 Hz
DEADLINE_S = 20.0  # bound on waiting for samples (never asserted as a duration)


def _status(t: float, state: str, reason: str = "", **fields: object) -> m.LowlevelStatus:
    return m.LowlevelStatus(
        t=t,
        state=state,  # type: ignore[arg-type]
        reason=reason,
        backend="twin",
        loop_period_ms_p50=1.0,
        loop_period_ms_p99=1.2,
        loop_period_ms_max=2.0,
        wheel_torques=(0.0, 0.0, 0.0),
        foot_force=0.0,
        **fields,  # type: ignore[arg-type]
    )


def _write(path: Path, statuses: list[m.LowlevelStatus]) -> None:
    """A session of ``statuses`` on ``lowlevel/status``, logged at their robot time, with the project's channels."""
    with path.open("wb") as f:
        w = Writer(f, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="", library="test")
        ids = {}
        for spec in wire_channels(ROBOT):
            sid = w.register_schema(spec.schema_name, "jsonschema", json.dumps(spec.schema).encode())
            ids[spec.wire.name if spec.wire else spec.topic] = w.register_channel(spec.topic, "json", sid)
        w.add_metadata(SESSION_METADATA, {"robot_id": ROBOT, "profile": "sim"})
        for seq, status in enumerate(statuses):
            log_ns = T0_NS + round(status.t * 1e9)
            w.add_message(
                ids["lowlevel_status"], log_time=log_ns, data=m.encode(status), publish_time=log_ns, sequence=seq
            )
        w.finish()


def _audit(robot: Robot) -> tuple[m.AuditEntry, ...]:
    """The audit trail of a real loop (twin backend) after accepted, refused and unknown commands."""
    loop = LowlevelLoop(robot, load_lowlevel_config(), open_backend("twin", robot, realtime=False))
    loop.start()
    loop.cycle()
    assert loop.command("arm", m.CommandRequest(operator="alice")).ok
    assert not loop.command("arm", m.CommandRequest(operator="alice")).ok
    assert loop.command("estop", m.CommandRequest(operator="bob", reason="hand on the button")).ok
    assert not loop.command("selfdestruct").ok
    audit = loop.status().audit
    assert [(a.verb, a.operator, a.ok) for a in audit] == [
        ("arm", "alice", True),
        ("arm", "alice", False),
        ("estop", "bob", True),
        ("selfdestruct", "", False),
    ]
    assert "already ARMED" in audit[1].reason and "hand on the button (by bob)" in audit[2].reason
    return audit


def test_a_ten_second_fault_storm_is_one_counted_fault_and_a_short_log_info(
    robot: Robot, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The supervisor fed a falling robot's tilt every 1 ms cycle for 10 s holds one fault of count 10 000;
    the session recorded at 50 Hz prints under 100 lines in ``archer log info``, with the count and the audit."""
    audit = _audit(robot)
    sup = Supervisor()
    statuses = [_status(0.0, sup.state, sup.reason)]
    for k in range(STORM_CYCLES):
        t = 1.0 + k * 1e-3
        half = 0.6 + 0.4 * k / STORM_CYCLES  # the torso falls over: tilt 69° → 115°
        sup.check_tilt(t, (math.cos(half), math.sin(half), 0.0, 0.0))
        if k % STATUS_EVERY == 0:
            statuses.append(_status(t, sup.state, sup.reason, faults=sup.faults, audit=audit))
    statuses.append(_status(11.0, sup.state, sup.reason, faults=sup.faults, audit=audit))
    (fault,) = sup.faults
    assert (fault.code, fault.count, fault.first_t) == (TILT_CODE, STORM_CYCLES, 1.0)
    path = tmp_path / "storm.mcap"
    _write(path, statuses)

    summary = mcap_tools.info(path)
    (event,) = summary["supervisor"]["faults"]
    assert event["count"] == STORM_CYCLES and event["last_t"] == pytest.approx(1.0 + (STORM_CYCLES - 1) * 1e-3)
    assert [(a["verb"], a["operator"], a["ok"]) for a in summary["audit"]] == [
        (a.verb, a.operator, a.ok) for a in audit
    ]
    assert cli.main(["log", "info", str(path)]) == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    assert len(lines) < 100, text
    (fault_line,) = [line for line in lines if "FAULT tilt_limit" in line]
    assert f"×{STORM_CYCLES} (robot t 1.000 … 10.999 s)" in fault_line
    assert "audit:" in lines
    assert any("arm by alice: refused (cannot arm: already ARMED)" in line for line in lines)
    assert any("estop by bob: accepted" in line for line in lines)


def test_log_info_collapses_consecutive_identical_events_of_an_older_recording(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A session from a lowlevel that listed the same fault once per cycle (a new entry each time, count 1):
    the 500 fault events print as one line with how many and the first and last time."""
    statuses = [_status(0.0, "RUNNING", "fresh plan: tracking")]
    faults: list[m.Fault] = []
    for k in range(500):
        t = 1.0 + k * 0.02
        faults = [*faults, m.Fault(t=t, code=TILT_CODE, message=f"tilt {60 + k % 30}° from the reference")][-32:]
        statuses.append(_status(t, "FAULT", "tilt_limit: tilt 60°", faults=tuple(faults)))
    path = tmp_path / "old.mcap"
    _write(path, statuses)
    assert len(mcap_tools.info(path)["supervisor"]["faults"]) == 500
    assert cli.main(["log", "info", str(path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    (fault_line,) = [line for line in lines if "FAULT tilt_limit" in line]
    assert "×500, first t 1.000 s, last t 10.980 s" in fault_line
    assert len(lines) < 30


def test_console_writes_one_line_per_state_change_and_counts_repeats() -> None:
    """``lowlevel/status`` published on a real Zenoh session: each new state change is one line, a flapping
    RUNNING ⇄ SAFE is written once and then counted in one line at the health line."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    said: list[str] = []
    sequence = [
        (0.0, "IDLE", "started"),
        (0.1, "IDLE", "started"),
        (0.5, "ARMED", "armed (by alice)"),
        (1.0, "RUNNING", "fresh plan: tracking"),
        (1.5, "SAFE", "plan stale: 1.2 ms past its deadline"),
        (1.6, "RUNNING", "fresh plan: resumed tracking (auto-resume)"),
        (2.2, "SAFE", "plan stale: 3.4 ms past its deadline"),
        (2.3, "SAFE", "plan stale: 3.4 ms past its deadline"),
        (2.5, "RUNNING", "fresh plan: resumed tracking (auto-resume)"),
        (3.6, "SAFE", "plan stale: 2.0 ms past its deadline"),
        (4.0, "FAULT", "tilt_limit: tilt 61° from the reference beyond 60°"),
    ]
    with open_session(endpoint=endpoint) as pub_session, open_session(endpoint=endpoint) as up_session:
        watcher = ConsoleWatcher(up_session, ROBOT, said.append)
        try:
            publisher = pub_session.declare_publisher(topics.key(ROBOT, "lowlevel_status"))
            time.sleep(0.5)  # the subscriber's declaration reaches the publisher's session
            for seq, (t, state, reason) in enumerate(sequence):
                publisher.put(m.encode(_status(t, state, reason, seq=seq)))
            end = time.monotonic() + DEADLINE_S
            while watcher.statuses_received < len(sequence):
                assert time.monotonic() < end, f"{watcher.statuses_received} of {len(sequence)} statuses arrived"
                time.sleep(0.01)
            changes = list(said)
            watcher.flush()
        finally:
            watcher.close()
    assert changes == [
        "supervisor: IDLE → ARMED (armed (by alice))",
        "supervisor: ARMED → RUNNING (fresh plan: tracking)",
        "supervisor: RUNNING → SAFE (plan stale: 1.2 ms past its deadline)",
        "supervisor: SAFE → RUNNING (fresh plan: resumed tracking (auto-resume))",
        "supervisor: SAFE → FAULT (tilt_limit: tilt 61° from the reference beyond 60°)",
    ]
    flushed = said[len(changes) :]
    assert flushed[:2] == [
        "supervisor: RUNNING → SAFE (plan stale: 2.0 ms past its deadline) ×2 in 1.4 s",
        "supervisor: SAFE → RUNNING (fresh plan: resumed tracking (auto-resume)) ×1 in 0.0 s",
    ]
    (health,) = flushed[2:]
    assert health.startswith("health: FAULT, state — Hz, plan — Hz, MPC p99 — ms, loop p99 1.20 ms, faults none")


def test_two_transitions_within_one_status_period_both_reach_the_session(robot: Robot, tmp_path: Path) -> None:
    """Arm, then E-STOP before the next status: the status's ``state`` shows only the last change, its
    ``transitions`` both, and the session summary (``archer log info``) lists both, in order."""
    loop = LowlevelLoop(robot, load_lowlevel_config(), open_backend("twin", robot, realtime=False))
    loop.start()
    loop.cycle()
    before = loop.status()
    assert loop.command("arm", m.CommandRequest(operator="alice")).ok
    assert loop.command("estop", m.CommandRequest(operator="bob", reason="hand on the button")).ok
    after = loop.status()
    assert (before.state, after.state) == ("IDLE", "FAULT")
    assert [(tr.from_state, tr.to_state) for tr in after.transitions[-2:]] == [("IDLE", "ARMED"), ("ARMED", "FAULT")]
    assert "hand on the button (by bob)" in after.transitions[-1].reason
    assert m.decode(m.encode(after), m.LowlevelStatus) == after

    path = tmp_path / "two.mcap"
    _write(path, [before, after])
    changes = [(e["previous"], e["state"]) for e in mcap_tools.info(path)["supervisor"]["transitions"]]
    assert changes[-2:] == [("IDLE", "ARMED"), ("ARMED", "FAULT")]
    assert changes.count(("ARMED", "FAULT")) == 1  # the status's own state change is not a second event


def test_a_status_with_more_than_transitions_max_transitions_is_refused() -> None:
    table = json.loads(m.encode(_status(0.0, "SAFE")))
    transition = {"t": 1.0, "from_state": "RUNNING", "to_state": "SAFE", "reason": "plan stale"}
    table["transitions"] = [transition] * m.TRANSITIONS_MAX
    assert len(m.decode(json.dumps(table).encode(), m.LowlevelStatus).transitions) == m.TRANSITIONS_MAX
    table["transitions"] = [transition] * (m.TRANSITIONS_MAX + 1)
    with pytest.raises(m.WireError, match="transitions"):
        m.decode(json.dumps(table).encode(), m.LowlevelStatus)
    table["transitions"] = [{**transition, "to_state": "HOPPING"}]
    with pytest.raises(m.WireError, match="to_state"):
        m.decode(json.dumps(table).encode(), m.LowlevelStatus)
