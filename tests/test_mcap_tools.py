"""``archer log info`` / ``archer log recover`` on MCAP files with known content.

The files are written with mcap's own writer, the recorder's channel specs
(:func:`deploy.recorder.wire_channels`) and chosen log times, so counts, rates,
gaps, transitions and percentiles have exact expected values. Damaged files
are made by cutting a finished file's bytes, as a killed writer leaves them.
The CAN frames (``lowlevel/can`` batches) are summarized by ``log info`` and
exported by ``log can`` to a candump log that python-can's ``can.LogReader``
reads back as the same frames.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path

import can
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


# --------------------------------------------------------------------------- CAN frames

CAN_KEY = TOPICS["lowlevel_can"].key(ROBOT)
CAN_BATCH_NS = 50_000_000  # 20 Hz


def can_batch(seq: int, t: float, *, dropped: int = 0, total: int, first: bool = False) -> m.CanFrames:
    """SYNC, RPDO1 and TPDO1 of one cycle at robot time ``t`` (plus odd frames in the ``first`` batch)."""
    records = m.CAN_RECORD.pack(t, 0x080, 0, 0, b"")
    records += m.CAN_RECORD.pack(t + 1e-4, 0x201, 0, 4, bytes([0x0F, 0, seq, 0]))
    records += m.CAN_RECORD.pack(t + 3e-4, 0x181, m.CAN_FLAG_RX, 6, bytes([0x27, 0x06, seq, 0, 0, 0]))
    if first:
        records = m.CAN_RECORD.pack(t - 1.0, 0x601, 0, 8, bytes([0x40, 0x18, 0x10, 1, 0, 0, 0, 0])) + records
        records += m.CAN_RECORD.pack(t + 4e-4, 0x1ABCDEF, m.CAN_FLAG_RX | m.CAN_FLAG_EXTENDED, 2, b"\xaa\xbb")
        records += m.CAN_RECORD.pack(t + 5e-4, 0x701, m.CAN_FLAG_RX | m.CAN_FLAG_REMOTE, 1, b"")
        records += m.CAN_RECORD.pack(t + 6e-4, 0x040, m.CAN_FLAG_RX | m.CAN_FLAG_ERROR, 8, bytes(8))
    return m.CanFrames.pack(records, seq=seq, t=t, dropped=dropped, total=total)


def can_batches() -> list[m.CanFrames | None]:
    """Two lowlevel runs: seq 1..6 without 4 (lost on the wire), 3 frames dropped in 2; then a
    restart (seq 1, 2). ``None`` is a payload that does not decode."""
    out: list[m.CanFrames | None] = []
    total = 0
    for seq in range(1, 7):
        first = seq == 1
        dropped = 3 if seq == 2 else 0
        total += (7 if first else 3) + dropped
        batch = can_batch(seq, 0.05 * seq, dropped=dropped, total=total, first=first)
        if seq != 4:
            out.append(batch)
    out.append(None)
    out += [can_batch(1, 0.05, total=3), can_batch(2, 0.1, total=6)]
    return out


def write_can_session(path: Path, *, with_can: bool = True) -> list[int]:
    """A finished file with the batches of :func:`can_batches` at 20 Hz (log times returned)."""
    times = []
    with path.open("wb") as f:
        w = Writer(f, chunk_size=256, compression=CompressionType.ZSTD)
        w.start(profile="", library="test")
        ids = {}
        for spec in wire_channels(ROBOT):
            if spec.wire and (spec.wire.name == "lowlevel_can" and not with_can):
                continue
            sid = w.register_schema(spec.schema_name, "jsonschema", json.dumps(spec.schema).encode())
            ids[spec.wire.name if spec.wire else spec.topic] = w.register_channel(spec.topic, "json", sid)
        w.add_message(ids["state"], log_time=T0_NS, data=m.encode(state_msg(0)), publish_time=0)
        if with_can:
            for i, batch in enumerate(can_batches()):
                log_time = T0_NS + (i + 1) * CAN_BATCH_NS
                data = b"{not json" if batch is None else m.encode(batch)
                w.add_message(ids["lowlevel_can"], log_time=log_time, data=data, publish_time=0)
                times.append(log_time)
        w.finish()
    return times


def expected_frames() -> list[m.CanFrame]:
    return [f for b in can_batches() if b is not None for f in b.frames()]


def test_info_summarizes_the_can_frames(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "can.mcap"
    write_can_session(path)
    s = mcap_tools.info(path)
    frames = expected_frames()
    assert s["topics"][CAN_KEY]["count"] == 8 and s["topics"][CAN_KEY]["nominal_rate_hz"] == 20.0
    assert s["topics"][CAN_KEY]["decode_errors"] == 1
    span = max(f.t for f in frames) - min(f.t for f in frames)
    assert s["can"] == {
        CAN_KEY: {
            "channels": ["can0"],
            "batches": 7,
            "frames": len(frames),
            "frames_per_s": round((len(frames) - 1) / span, 1),
            "rx": sum(f.rx for f in frames),
            "tx": sum(not f.rx for f in frames),
            "error_frames": 1,
            "first_t": -0.95,
            "last_t": 0.3003,
            "dropped": 3,
            "lost_batches": 1,
            "lost_frames": 3,
            "runs": 2,
            "ids": {"0x040": 1, "0x080": 7, "0x181": 7, "0x201": 7, "0x601": 1, "0x701": 1, "0x1ABCDEF": 1},
            "bad_batches": 1,
        }
    }
    assert cli.main(["log", "info", str(path)]) == 0
    text = capsys.readouterr().out
    assert f"can:       {CAN_KEY} (can0): {len(frames)} frames in 7 batches" in text
    assert "3 dropped by the master's tap, 1 batches / 3 frames lost on the wire" in text
    assert "ids: 0x080 7, 0x181 7, 0x201 7" in text


def test_export_can_to_a_candump_log_python_can_reads_back(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "can.mcap"
    log_times = write_can_session(path)
    frames = expected_frames()
    report = mcap_tools.export_can(path, tmp_path / "robot.log", time_base="robot")
    assert (report.frames, report.batches, report.decode_errors, report.offset_s) == (len(frames), 7, 1, 0.0)
    assert (report.dropped, report.lost_batches, report.lost_frames) == (3, 1, 3)
    read = list(can.LogReader(str(tmp_path / "robot.log")))
    assert len(read) == len(frames)
    for got, want in zip(read, frames, strict=True):
        assert got.timestamp == pytest.approx(want.t, abs=1e-6)
        assert got.is_error_frame == want.error
        if want.error:
            continue  # candump keeps only "an error frame"
        assert (got.arbitration_id, got.is_extended_id, got.is_remote_frame) == (
            want.arbitration_id,
            want.extended,
            want.remote,
        )
        # python-can's writer marks a remote frame "R" without the length requested
        assert (bytes(got.data), got.dlc, got.is_rx) == (want.data, 0 if want.remote else want.dlc, want.rx)
        assert got.channel == "can0"
    # epoch time: shifted by the first batch's receive time
    assert cli.main(["log", "can", str(path)]) == 0
    out = capsys.readouterr().out
    default = mcap_tools.default_can_output(path)
    assert out.startswith(f"wrote {default}: {len(frames)} frames from {CAN_KEY} (finished source)")
    assert "3 frames dropped by the master's tap, 1 batches (3 frames) lost on the wire, 1 batches failed" in out
    offset = log_times[0] / 1e9 - 0.05
    stamps = [msg.timestamp for msg in can.LogReader(str(default))]
    assert stamps == pytest.approx([f.t + offset for f in frames], abs=2e-6)
    # an unfinished file gives the frames up to the cut
    cut = _cut(path, tmp_path / "cut.mcap", _mid_chunk(path, -2))
    partial = mcap_tools.export_can(cut, tmp_path / "cut.log", time_base="robot")
    assert not partial.source_finished and 0 < partial.frames < len(frames)
    got = [(msg.arbitration_id, bytes(msg.data)) for msg in can.LogReader(str(tmp_path / "cut.log"))]
    assert got == [(f.arbitration_id if not f.error else 0, f.data if not f.error else b"") for f in frames][: len(got)]


def test_export_can_refusals(tmp_path: Path, session_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "can.mcap"
    write_can_session(path)
    (tmp_path / "exists.log").write_text("")
    with pytest.raises(McapToolError, match=r"exists\.log: already exists"):
        mcap_tools.export_can(path, tmp_path / "exists.log")
    with pytest.raises(McapToolError, match=r"no channel archer/other/lowlevel/can \(CAN channels: \['archer/"):
        mcap_tools.export_can(path, tmp_path / "x.log", robot_id="other")
    with pytest.raises(McapToolError, match=r"time base 'gps': choose one of \['epoch', 'robot'\]"):
        mcap_tools.export_can(path, tmp_path / "x.log", time_base="gps")
    twin = tmp_path / "twin.mcap"
    write_can_session(twin, with_can=False)
    assert cli.main(["log", "can", str(twin)]) == 2
    assert "no lowlevel/can channel (the lowlevel ran on the twin, or canopen.record_can was off)" in (
        capsys.readouterr().err
    )
    assert not mcap_tools.default_can_output(twin).exists()
    # a channel without a single batch: an empty log, and the report says so
    empty = mcap_tools.export_can(session_file, tmp_path / "empty.log")
    assert empty.frames == 0 and (tmp_path / "empty.log").read_text() == ""


def crafted_can_payloads() -> list[tuple[str, bytes]]:
    """Hostile ``lowlevel/can`` batches, each ``(what, payload)``, that decode into no valid batch."""
    good = can_batch(1, 0.05, total=3)
    record = m.CAN_RECORD.pack(0.05, 0x080, 0, 0, b"")
    padded = m.encode(good).replace(good.records.encode(), (good.records[:-2] + "==").encode())
    short = base64.b64encode(record[:-3]).decode()  # 21 bytes: not a multiple of 24, padding-free length
    return [
        ("padded base64", padded),
        ("invalid base64", m.encode(good).replace(good.records.encode(), b"!" * len(good.records))),
        ("21-byte record", json.dumps({"seq": 2, "t": 0.1, "count": 1, "records": short, "total": 9}).encode()),
        ("count beyond total", m.encode(good).replace(b'"total":3', b'"total":1')),
        ("deeply nested", b'{"seq": 3, "t": 0.2, "count": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"),
    ]


def test_info_and_can_export_report_crafted_batches_instead_of_crashing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Padded / invalid base64, records not a multiple of 24 bytes, count > total, a nested document:
    each is counted with its log time by ``log info``, skipped and counted by ``log can``; the good
    batches around them are summarized and exported."""
    crafted = crafted_can_payloads()
    assert b"==" in crafted[0][1] and len(base64.b64decode(json.loads(crafted[0][1])["records"])) % 24 != 0
    path = tmp_path / "crafted.mcap"
    with path.open("wb") as f:
        w = Writer(f, chunk_size=256, compression=CompressionType.ZSTD)
        w.start(profile="", library="test")
        (spec,) = [s for s in wire_channels(ROBOT) if s.wire and s.wire.name == "lowlevel_can"]
        channel = w.register_channel(spec.topic, "json", w.register_schema(spec.schema_name, "jsonschema", b"{}"))
        payloads = [m.encode(can_batch(1, 0.05, total=3))] + [p for _, p in crafted]
        payloads.append(m.encode(can_batch(2, 0.1, total=6)))
        for i, data in enumerate(payloads):
            w.add_message(channel, log_time=T0_NS + i * CAN_BATCH_NS, data=data, publish_time=0)
        w.finish()

    s = mcap_tools.info(path)
    assert s["topics"][CAN_KEY]["decode_errors"] == len(crafted)
    assert s["can"][CAN_KEY]["batches"] == 2 and s["can"][CAN_KEY]["frames"] == 6
    assert s["can"][CAN_KEY]["bad_batches"] == len(crafted)
    invalid = s["invalid_messages"]
    assert [b["time_s"] for b in invalid] == [pytest.approx((i + 1) * CAN_BATCH_NS / 1e9) for i in range(len(crafted))]
    assert all(b["topic"] == CAN_KEY and b["error"] for b in invalid)
    assert "records" in invalid[0]["error"] and invalid[-1]["error"].startswith(
        "WireError"
    )  # the nesting: typed, not a RecursionError
    assert cli.main(["log", "info", str(path)]) == 0
    text = capsys.readouterr().out
    assert f"invalid:   {len(crafted)} messages failed to decode:" in text
    assert f"{len(crafted)} invalid batches" in text

    report = mcap_tools.export_can(path, tmp_path / "crafted.can.log")
    assert (report.batches, report.frames, report.decode_errors) == (2, 6, len(crafted))
    assert len(list(can.LogReader(str(report.output)))) == 6
    assert cli.main(["log", "can", str(path), "--out", str(tmp_path / "cli.can.log")]) == 0
