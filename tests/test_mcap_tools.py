"""``archer log info`` / ``archer log recover`` on MCAP files with known content.

The files are written with mcap's own writer, the recorder's channel specs
(:func:`deploy.recorder.wire_channels`) and chosen log times, so counts, rates,
gaps, transitions and percentiles have exact expected values. Damaged files
are made by cutting a finished file's bytes, as a killed writer leaves them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from core import messages as m
from core.topics import TOPICS
from deploy import cli, mcap_tools
from deploy.errors import McapToolError
from deploy.recorder import SESSION_METADATA, wire_channels

ROBOT = "archer"
T0_NS = 1_700_000_000 * 1_000_000_000  # log time of the first message, ns
STATE_PERIOD_NS = 5_000_000  # 200 Hz
STATE_COUNT = 400  # 2 s of state
PAUSE_AFTER = 199  # the 200th state is followed by a silence
PAUSE_NS = 100_000_000  # 0.1 s > 3 periods (15 ms)
SOLVE_MS = tuple(float(x) for x in np.linspace(1.0, 5.0, 41))
STATES_SEQUENCE = ("IDLE", "IDLE", "ARMED", "ARMED", "RUNNING", "RUNNING", "FAULT", "FAULT")


def state_msg(i: int) -> m.State:
    return m.State(
        seq=i,
        t=0.005 * i,
        position=(0.01 * i, 0.0, 0.5),
        quat_wxyz=(1.0, 0.0, 0.0, 0.0),
        velocity=(0.0, 0.0, 0.0),
        angular_velocity_body=(0.0, 0.0, 0.0),
        contact=False,
        wheel_angles=(0.0, 0.0, 0.0),
        wheel_speeds=(0.0, 0.0, 0.0),
        foot_deflection=0.0,
        foot_velocity=0.0,
    )


def status_msg(i: int, state: str, faults: tuple[m.Fault, ...] = ()) -> m.LowlevelStatus:
    return m.LowlevelStatus(
        seq=i,
        t=0.05 * i,
        state=state,  # type: ignore[arg-type]
        reason=f"to {state}",
        backend="twin",
        loop_period_ms_p50=1.0,
        loop_period_ms_p99=1.2,
        loop_period_ms_max=2.0,
        wheel_torques=(0.0, 0.0, 0.0),
        foot_force=0.0,
        faults=faults,
    )


def state_times() -> list[int]:
    """Log times of the states: 200 Hz with one pause."""
    times, t = [], T0_NS
    for i in range(STATE_COUNT):
        times.append(t)
        t += STATE_PERIOD_NS + (PAUSE_NS if i == PAUSE_AFTER else 0)
    return times


def write_session(path: Path, *, chunk_size: int = 8 * 1024) -> None:
    """A finished session: states with one pause, statuses with transitions and a fault, MPC stats."""
    with path.open("wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        w.start(profile="", library="test")
        ids = {}
        for spec in wire_channels(ROBOT):
            sid = w.register_schema(spec.schema_name, "jsonschema", json.dumps(spec.schema).encode())
            ids[spec.wire.name if spec.wire else spec.topic] = w.register_channel(spec.topic, "json", sid)
        w.add_metadata(SESSION_METADATA, {"robot_id": ROBOT, "profile": "sim", "config:robot.toml": "[torso]\n"})
        fault = m.Fault(t=0.3, code="drive_fault", message="node 2 EMCY 0x8311")
        events: list[tuple[int, str, m.Message]] = []
        for i, s in enumerate(STATES_SEQUENCE):
            events.append(
                (T0_NS + i * 50_000_000, "lowlevel_status", status_msg(i, s, (fault,) if s == "FAULT" else ()))
            )
        for i, t in enumerate(state_times()):
            events.append((t, "state", state_msg(i)))
        for i, solve in enumerate(SOLVE_MS):
            stats = m.MpcStats(seq=i, t=0.01 * i, solve_ms=solve, status="solved")
            events.append((T0_NS + i * 10_000_000, "mpc_stats", stats))
        events.sort(key=lambda e: e[0])
        for t, name, msg in events:
            w.add_message(ids[name], log_time=t, data=m.encode(msg), publish_time=int(msg.t * 1e9), sequence=msg.seq)
        w.add_message(ids["mpc_stats"], log_time=events[-1][0] + 1, data=b"{broken", publish_time=0)
        w.finish()


@pytest.fixture
def session_file(tmp_path: Path) -> Path:
    path = tmp_path / "s.mcap"
    write_session(path)
    return path


def test_info_counts_rates_gaps_transitions_percentiles(session_file: Path) -> None:
    s = mcap_tools.info(session_file)
    assert s["finished"] and not s["truncated"]
    state_key, status_key, stats_key = (TOPICS[n].key(ROBOT) for n in ("state", "lowlevel_status", "mpc_stats"))
    assert s["message_count"] == STATE_COUNT + len(STATES_SEQUENCE) + len(SOLVE_MS) + 1
    st = s["topics"][state_key]
    assert st["count"] == STATE_COUNT and st["nominal_rate_hz"] == 200.0
    assert st["gaps"] == [{"start_s": PAUSE_AFTER * 0.005, "duration_s": (STATE_PERIOD_NS + PAUSE_NS) / 1e9}]
    span = (STATE_COUNT - 1) * STATE_PERIOD_NS + PAUSE_NS
    assert st["rate_hz"] == pytest.approx((STATE_COUNT - 1) / (span / 1e9), abs=1e-3)
    assert s["topics"][status_key]["count"] == len(STATES_SEQUENCE)
    assert s["topics"][stats_key]["decode_errors"] == 1
    assert s["duration_s"] == pytest.approx(span / 1e9)
    transitions = [(e["previous"], e["state"]) for e in s["supervisor"]["transitions"]]
    assert transitions == [("", "IDLE"), ("IDLE", "ARMED"), ("ARMED", "RUNNING"), ("RUNNING", "FAULT")]
    assert [e["time_s"] for e in s["supervisor"]["transitions"]] == [0.0, 0.1, 0.2, 0.3]
    assert [(f["code"], f["fault_t"]) for f in s["supervisor"]["faults"]] == [("drive_fault", 0.3)]
    solve = s["mpc_solve_ms"]
    assert solve["count"] == len(SOLVE_MS)
    for p in mcap_tools.PERCENTILES:
        assert solve[f"p{p}"] == pytest.approx(np.percentile(SOLVE_MS, p), abs=1e-4)
    assert solve["max"] == 5.0
    assert s["session"] == {"robot_id": ROBOT, "profile": "sim"} and s["config_files"] == ["robot.toml"]


def test_cli_info_json_and_text(session_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["log", "info", str(session_file), "--json"]) == 0
    parsed = json.loads(capsys.readouterr().out)
    assert parsed == json.loads(json.dumps(mcap_tools.info(session_file)))
    assert cli.main(["log", "info", str(session_file)]) == 0
    text = capsys.readouterr().out
    assert "status:    finished" in text and "gap of 0.105 s at 0.995 s" in text
    assert "RUNNING -> FAULT" in text and "FAULT drive_fault" in text and "mpc solve: 41 updates" in text


def _cut(src: Path, dst: Path, size: int) -> Path:
    dst.write_bytes(src.read_bytes()[:size])
    return dst


def _mid_chunk(path: Path, which: int) -> int:
    """An offset in the middle of the chunk ``which`` (0 = first, -1 = last) of a finished file."""
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) > 3
    chunk = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[which]
    return chunk.chunk_start_offset + chunk.chunk_length // 2


def test_unfinished_file_info_and_recover(session_file: Path, tmp_path: Path) -> None:
    full = mcap_tools.info(session_file)
    cut = _cut(session_file, tmp_path / "cut.mcap", _mid_chunk(session_file, -2))
    with cut.open("rb") as f, pytest.raises(McapError):
        list(make_reader(f).iter_messages())
    s = mcap_tools.info(cut)
    assert not s["finished"] and s["truncated"] and s["tail_error"]
    assert 0 < s["message_count"] < full["message_count"]
    out = tmp_path / "fixed.mcap"
    report = mcap_tools.recover(cut, out)
    assert report.messages == s["message_count"] and not report.source_finished
    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == report.messages
        got = list(reader.iter_messages())
        names = {md.name for md in reader.iter_metadata()}
    assert len(got) == report.messages
    assert {SESSION_METADATA, mcap_tools.RECOVERY_METADATA} <= names
    # every recovered message is byte-identical to the original at the same position
    with session_file.open("rb") as f:
        original = [
            (c.topic, msg.log_time, msg.data) for _, c, msg in make_reader(f).iter_messages(log_time_order=False)
        ]
    assert [(c.topic, msg.log_time, msg.data) for _, c, msg in got] == original[: len(got)]
    fixed = mcap_tools.info(out)
    assert fixed["finished"] and fixed["topics"].keys() <= full["topics"].keys()


def test_recover_at_every_kind_of_cut(session_file: Path, tmp_path: Path) -> None:
    """Cuts anywhere (header, mid-chunk, mid-index, summary) never fail: the output is always valid."""
    size = session_file.stat().st_size
    previous = -1
    for k, cut_at in enumerate(
        sorted({8, 30, _mid_chunk(session_file, 0), _mid_chunk(session_file, -1), size // 2, size - 40, size})
    ):
        cut = _cut(session_file, tmp_path / f"c{k}.mcap", cut_at)
        report = mcap_tools.recover(cut, tmp_path / f"r{k}.mcap")
        with (tmp_path / f"r{k}.mcap").open("rb") as f:
            assert sum(1 for _ in make_reader(f).iter_messages()) == report.messages
        assert report.messages >= previous
        previous = report.messages
    assert report.messages == mcap_tools.info(session_file)["message_count"] and report.source_finished


def test_recover_cli_report_and_refusals(
    session_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cut = _cut(session_file, tmp_path / "cut.mcap", _mid_chunk(session_file, 1))
    assert cli.main(["log", "recover", str(cut), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert Path(report["output"]) == mcap_tools.default_output(cut) and report["messages"] > 0
    assert cli.main(["log", "recover", str(cut)]) == 2  # output exists
    assert "already exists" in capsys.readouterr().err
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(McapToolError, match="not an MCAP"):
        mcap_tools.info(junk)
    assert cli.main(["log", "info", str(tmp_path / "missing.mcap")]) == 2
    assert "cannot open" in capsys.readouterr().err
