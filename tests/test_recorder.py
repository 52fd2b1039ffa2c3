"""The MCAP recorder against real Zenoh publishers on a private loopback port.

- in-process: a synthetic session of every topic; the file's per-topic counts
  equal the publishers' own counters, it opens with mcap's standard reader, every
  schema is a valid JSON Schema that validates its messages (except the garbage
  payloads published on purpose, which are recorded raw and counted), derived
  pose / supervisor / liveliness channels, metadata, status, ``log info``;
- subprocess ``archer record``: SIGKILL mid-session then ``log recover`` (valid
  file, less than 0.5 s missing at the end); a file that cannot grow (EFBIG, as
  a full disk) and an unwritable sessions directory leave the process alive
  reporting ``recording=false``; it retries into a new file, and SIGTERM
  finishes that file validly;
- ``deploy.zenoh_session``: listen-or-connect from a config file, config resolution;
- the lowlevel's CAN frames: ``archer lowlevel``'s node on the ``canopen`` backend against
  the simulated bus (``hil.remote.PlantProcess``) publishes ``lowlevel/can``; every batch
  lands in the MCAP, and ``archer log can`` exports a candump log that python-can's
  ``can.LogReader`` reads back as the same frames.

Sessions: :func:`deploy.zenoh_session.open_session` with ``endpoint=`` (peer,
one loopback endpoint, multicast and gossip off). The recorder's session is
opened first and listens; the publishers' session finds the port taken and
connects to it (the listen-or-connect path).
"""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

import can
import jsonschema
import msgspec
import numpy as np
import pytest
import zenoh
from mcap.exceptions import McapError
from mcap.reader import make_reader
from support import free_port

from core import messages as m
from core.params import Robot
from core.topics import TOPICS, alive_key
from deploy import cli, mcap_tools
from deploy.errors import ZenohSessionError
from deploy.recorder import (
    SESSION_METADATA,
    Recorder,
    RecorderOptions,
    RecorderStatus,
)
from deploy.recorder_channels import status_key
from deploy.zenoh_session import ephemeral_endpoint, open_session, resolve_config_path
from hil.config import load_hil_config
from hil.remote import PlantProcess
from lowlevel.backends.canopen import CanopenBackend
from lowlevel.calibration import CALIBRATION_DIR_ENV, Calibration, calibration_path, write_calibration
from lowlevel.canopen_config import load_canopen_config
from lowlevel.config import load_lowlevel_config
from lowlevel.loop import LowlevelLoop
from lowlevel.node import LowlevelNode

ROOT = Path(__file__).resolve().parent.parent
#: Upper bound on any wait for a condition (never asserted as a duration).
DEADLINE = 30.0
GARBAGE = (b"not json", b'{"seq": -1}', b"\xff\xfe")


def wait_for(condition: Callable[[], bool], what: str, deadline: float = DEADLINE) -> None:
    end = time.monotonic() + deadline
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def matched(pub: zenoh.Publisher) -> bool:
    """The publisher has a matching subscriber (the stub types ``matching_status`` as bool; it is a MatchingStatus)."""
    status: Any = pub.matching_status
    return bool(status.matching)


# --------------------------------------------------------------------------- messages


def kin(cls: type[m.State] | type[m.Truth], i: int) -> m.State | m.Truth:
    return cls(
        seq=i,
        t=0.005 * i,
        position=(0.001 * i, -0.002 * i, 0.5),
        quat_wxyz=(0.0, 0.0, 0.0, 1.0),
        velocity=(0.1, 0.0, 0.0),
        angular_velocity_body=(0.0, 0.0, 0.1),
        contact=i % 2 == 0,
        wheel_angles=(0.0, 0.0, 0.0),
        wheel_speeds=(1.0, 2.0, 3.0),
        foot_deflection=0.01,
        foot_velocity=0.0,
    )


def status(i: int, state: str, faults: tuple[m.Fault, ...] = ()) -> m.LowlevelStatus:
    return m.LowlevelStatus(
        seq=i,
        t=0.05 * i,
        state=state,  # type: ignore[arg-type]
        reason=f"test: {state}",
        backend="twin",
        loop_period_ms_p50=1.0,
        loop_period_ms_p99=1.5,
        loop_period_ms_max=3.0,
        wheel_torques=(0.0, 0.0, 0.0),
        foot_force=0.0,
        faults=faults,
    )


def plan(i: int) -> m.Plan:
    t = 0.01 * i
    return m.Plan(
        seq=i,
        t=t,
        times=(t, t + 0.05, t + 0.1),
        modes=("flight", "flight", "ground"),
        positions=((0.0, 0.0, 0.5),) * 3,
        quats_wxyz=((1.0, 0.0, 0.0, 0.0),) * 3,
        velocities=((0.0, 0.0, 0.0),) * 3,
        angular_velocities_body=((0.0, 0.0, 0.0),) * 3,
        inputs=((0.0, 0.0, 0.0),) * 2,
        status="solved",
        deadline=t + 0.03,
    )


SUPERVISOR = ["IDLE"] * 5 + ["ARMED"] * 5 + ["RUNNING"] * 10 + ["FAULT"] * 5
FAULT = m.Fault(t=1.0, code="sensor_loss", message="IMU silent for 20 ms")
SOLVE_MS = [0.5 + 0.1 * i for i in range(30)]


def session_messages() -> dict[str, list[bytes]]:
    """Payloads per topic name of a short synthetic session (incl. garbage on ``state``)."""
    return {
        "state": [m.encode(kin(m.State, i)) for i in range(300)] + list(GARBAGE),
        "truth": [m.encode(kin(m.Truth, i)) for i in range(200)],
        "lowlevel_status": [m.encode(status(i, s, (FAULT,) if s == "FAULT" else ())) for i, s in enumerate(SUPERVISOR)],
        "mpc_stats": [
            m.encode(m.MpcStats(seq=i, t=0.01 * i, solve_ms=x, status="solved")) for i, x in enumerate(SOLVE_MS)
        ],
        "mocap": [m.encode(m.Mocap(seq=i, t=0.008 * i, position=(0.0, 0.0, 0.5))) for i in range(120)],
        "setpoint": [b'{"position": [0.5, 0.0]}', m.encode(m.Setpoint(seq=1, position=(1.0, -1.0)))],
        "plan": [m.encode(plan(i)) for i in range(10)],
        "lowlevel_can": [m.encode(can_batch(i)) for i in range(1, 21)],
    }


def can_batch(i: int) -> m.CanFrames:
    """Batch ``i`` of a 500 Hz cycle: SYNC, an RPDO1 and a TPDO1 per 2 ms, 0.05 s of them."""
    records = b""
    for k in range(25):
        t = 0.05 * (i - 1) + 0.002 * k
        records += m.CAN_RECORD.pack(t, 0x080, 0, 0, b"")
        records += m.CAN_RECORD.pack(t + 1e-5, 0x201, 0, 4, bytes([0x0F, 0, k, 0]))
        records += m.CAN_RECORD.pack(t + 3e-4, 0x181, m.CAN_FLAG_RX, 6, bytes([0x27, 0x06, k, 0, 0, 0]))
    return m.CanFrames.pack(records, seq=i, t=0.05 * i, total=75 * i)


class Publishers:
    """One BLOCK publisher per topic on ``session``, counting what it put."""

    def __init__(self, session: zenoh.Session, robot: str) -> None:
        self.pubs = {
            name: session.declare_publisher(t.key(robot), congestion_control=zenoh.CongestionControl.BLOCK)
            for name, t in TOPICS.items()
            if name != "recorder_status"
        }
        self.counts = {name: 0 for name in self.pubs}

    def wait_matched(self) -> None:
        wait_for(lambda: all(matched(p) for p in self.pubs.values()), "the recorder's subscribers")

    def put(self, name: str, payload: bytes) -> None:
        self.pubs[name].put(payload)
        self.counts[name] += 1

    def close(self) -> None:
        for p in self.pubs.values():
            p.undeclare()


# --------------------------------------------------------------------------- in-process


def test_session_recorded_completely_and_valid(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    robot = "r1"
    monkeypatch.setenv(CALIBRATION_DIR_ENV, str(tmp_path / "calibration"))
    write_calibration(Calibration(robot_id=robot, foot_zero_m=0.001), calibration_path(robot))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    statuses: list[RecorderStatus] = []
    payloads = session_messages()
    with open_session(endpoint=endpoint) as rec_session, open_session(endpoint=endpoint) as pub_session:
        rec = Recorder(
            rec_session,
            RecorderOptions(robot_id=robot, sessions_dir=tmp_path / "sessions", profile="sim", status_period=0.1),
        )
        rec.start()
        assert rec.recording
        status_sub = pub_session.declare_subscriber(
            status_key(robot), lambda s: statuses.append(msgspec.json.decode(s.payload.to_bytes(), type=RecorderStatus))
        )
        token = pub_session.liveliness().declare_token(alive_key(robot, "testpub"))
        pubs = Publishers(pub_session, robot)
        pubs.wait_matched()
        longest = max(len(v) for v in payloads.values())
        for i in range(longest):
            for name, items in payloads.items():
                if i < len(items):
                    pubs.put(name, items[i])
        wait_for(
            lambda: all(rec.counters()[TOPICS[n].key(robot)].received == c for n, c in pubs.counts.items()),
            "every published message at the recorder",
        )
        token.undeclare()
        wait_for(lambda: any(s.received == sum(pubs.counts.values()) for s in statuses), "a complete status")
        summary = rec.finish()
        wait_for(lambda: not statuses[-1].recording, "the final status")
        pubs.close()
        status_sub.undeclare()

    # the recorder's counters equal the publishers'
    assert summary.unrecorded == 0 and summary.dropped == 0 and summary.errors == []
    assert summary.decode_errors == len(GARBAGE)
    for name, count in pubs.counts.items():
        c = summary.topics[TOPICS[name].key(robot)]
        assert (c.received, c.written) == (count, count), name
    assert statuses[0].recording and statuses[-1].error == "finished"

    # the file: standard reader, counts, valid schemas that validate their messages
    (path,) = summary.files
    assert path.parent == tmp_path / "sessions" and path.name.startswith(f"{robot}-") and path.suffix == ".mcap"
    per_topic: dict[str, int] = {}
    invalid: dict[str, int] = {}
    validators: dict[int, Any] = {}
    poses: list[dict[str, Any]] = []
    supervisor: list[dict[str, Any]] = []
    alive: list[dict[str, Any]] = []
    with path.open("rb") as f:
        reader = make_reader(f)
        for schema, channel, msg in reader.iter_messages():
            assert schema is not None and schema.encoding == "jsonschema" and channel.message_encoding == "json"
            per_topic[channel.topic] = per_topic.get(channel.topic, 0) + 1
            if schema.id not in validators:
                body = json.loads(schema.data)
                jsonschema.Draft202012Validator.check_schema(body)
                validators[schema.id] = jsonschema.Draft202012Validator(body)
            try:
                doc = json.loads(msg.data)
            except ValueError:
                invalid[channel.topic] = invalid.get(channel.topic, 0) + 1
                continue
            if not validators[schema.id].is_valid(doc):
                invalid[channel.topic] = invalid.get(channel.topic, 0) + 1
                continue
            if channel.topic.endswith("/derived/pose"):
                poses.append(doc)
            elif channel.topic.endswith("/derived/supervisor"):
                supervisor.append(doc)
            elif channel.topic.endswith("/derived/alive"):
                alive.append(doc)
            elif channel.topic == TOPICS["state"].key(robot):
                assert msg.publish_time == round(doc["t"] * 1e9) and msg.sequence == doc["seq"]
        meta = {md.name: md.metadata for md in reader.iter_metadata()}
    assert {TOPICS[n].key(robot): c for n, c in pubs.counts.items() if c}.items() <= per_topic.items()
    assert invalid == {TOPICS["state"].key(robot): len(GARBAGE)}

    # derived channels
    states = [kin(m.State, i) for i in range(300)]
    assert len(poses) == len(states)
    assert poses[7] == {
        "timestamp": {"sec": 0, "nsec": 35_000_000},
        "frame_id": "world",
        "pose": {
            "position": {"x": 0.007, "y": -0.014, "z": 0.5},
            "orientation": {"x": 0.0, "y": 0.0, "z": 1.0, "w": 0.0},
        },
    }
    assert [(e["kind"], e["previous"], e["state"]) for e in supervisor] == [
        ("transition", "", "IDLE"),
        ("transition", "IDLE", "ARMED"),
        ("transition", "ARMED", "RUNNING"),
        ("transition", "RUNNING", "FAULT"),
        ("fault", "", "FAULT"),
    ]
    assert supervisor[-1]["code"] == "sensor_loss"
    assert [(e["process"], e["alive"]) for e in alive] == [("testpub", True), ("testpub", False)]

    # metadata
    session = meta[SESSION_METADATA]
    assert session["robot_id"] == robot and session["profile"] == "sim"
    assert session["config:robot.toml"] == (ROOT / "configs" / "robot.toml").read_text()
    assert session["config:profiles/sim.toml"] == (ROOT / "configs" / "profiles" / "sim.toml").read_text()
    assert session[f"config:{calibration_path(robot)}"] == calibration_path(robot).read_text()  # archer calibrate's
    assert session["software_version"] and session["git_revision"] and session["host"]
    assert session["start_time_utc"].endswith("Z")

    # log info on it
    assert cli.main(["log", "info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["finished"]
    assert {k: v["count"] for k, v in info["topics"].items() if v["count"]} == per_topic
    assert [e["state"] for e in info["supervisor"]["transitions"]] == ["IDLE", "ARMED", "RUNNING", "FAULT"]
    assert info["mpc_solve_ms"]["p50"] == pytest.approx(np.percentile(SOLVE_MS, 50), abs=1e-4)
    assert info["recorder"]["decode_errors"] == len(GARBAGE)


def test_live_pause_shows_as_gap(tmp_path: Path) -> None:
    """A pause in publishing ``state`` (nominal 200 Hz) is reported as a gap by ``log info``."""
    robot = "r2"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    pause = 0.4
    with open_session(endpoint=endpoint) as rec_session, open_session(endpoint=endpoint) as pub_session:
        rec = Recorder(rec_session, RecorderOptions(robot_id=robot, sessions_dir=tmp_path, publish_status=False))
        rec.start()
        pubs = Publishers(pub_session, robot)
        pubs.wait_matched()
        for i in range(100):
            pubs.put("state", m.encode(kin(m.State, i)))
            if i == 49:
                time.sleep(pause)
        wait_for(lambda: rec.counters()[TOPICS["state"].key(robot)].received == 100, "the states")
        summary = rec.finish()
        pubs.close()
    info = mcap_tools.info(summary.files[0])
    state = info["topics"][TOPICS["state"].key(robot)]
    assert state["count"] == 100
    assert max(g["duration_s"] for g in state["gaps"]) >= pause / 2  # the pause (delivery jitter aside)


# --------------------------------------------------------------------------- subprocess


def write_zenoh_config(path: Path, port: int) -> Path:
    """The strict loopback config for a subprocess: listen on and connect to one private port."""
    endpoint = f"tcp/127.0.0.1:{port}"
    table = {
        "mode": "peer",
        "listen": {"endpoints": [endpoint]},
        "connect": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    path.write_text(json.dumps(table))
    return path


def limit_file_size(limit: int) -> None:
    """In the child: regular files cannot grow beyond ``limit`` bytes (writes fail with EFBIG, like a full disk)."""
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))


class RecorderProcess:
    """``python -m deploy.cli record ...`` with its stdout and stderr collected by threads."""

    def __init__(
        self,
        tmp_path: Path,
        port: int,
        robot: str,
        sessions_dir: Path,
        file_size_limit: int | None = None,
        extra: tuple[str, ...] = (),
    ) -> None:
        config = write_zenoh_config(tmp_path / "zenoh.json5", port)
        argv = [sys.executable, "-m", "deploy.cli", "record", "--sessions-dir", str(sessions_dir)]
        argv += ["--robot", robot, "--zenoh-config", str(config), "--profile", "sim", *extra]
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            argv,
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            preexec_fn=None if file_size_limit is None else lambda: limit_file_size(file_size_limit),
        )
        self.out: list[str] = []
        self.err: list[str] = []
        assert self.proc.stdout is not None and self.proc.stderr is not None
        for stream, sink in ((self.proc.stdout, self.out), (self.proc.stderr, self.err)):
            threading.Thread(target=self._drain, args=(stream, sink), daemon=True).start()

    @staticmethod
    def _drain(stream: IO[bytes], sink: list[str]) -> None:
        for line in stream:
            sink.append(line.decode(errors="replace").rstrip("\n"))

    def recording_path(self) -> Path:
        wait_for(lambda: any(line.startswith("recording to ") for line in self.out), "'recording to' on stdout")
        return Path(next(line for line in self.out if line.startswith("recording to "))[len("recording to ") :])

    def wait_exit(self, timeout: float = DEADLINE) -> int:
        """The exit code; a process still running after ``timeout`` s is asked for its threads'
        stacks (``cli.STACKS_SIGNAL``) and the test fails with them (where it hangs)."""
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(cli.STACKS_SIGNAL)
            time.sleep(1.0)
            stderr = "\n".join(self.err[-120:])
            pytest.fail(f"the recorder did not exit within {timeout:g} s; its stderr and threads:\n{stderr}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=DEADLINE)


@pytest.fixture
def recorder_process(tmp_path: Path) -> Iterator[Callable[..., RecorderProcess]]:
    started: list[RecorderProcess] = []

    def start(
        port: int, robot: str, sessions_dir: Path, file_size_limit: int | None = None, extra: tuple[str, ...] = ()
    ) -> RecorderProcess:
        p = RecorderProcess(tmp_path, port, robot, sessions_dir, file_size_limit, extra)
        started.append(p)
        return p

    yield start
    for p in started:
        p.stop()


def test_sigkill_then_recover_loses_less_than_half_a_second(
    tmp_path: Path, recorder_process: Callable[..., RecorderProcess]
) -> None:
    robot = "r3"
    port = free_port()
    proc = recorder_process(port, robot, tmp_path / "sessions")
    path = proc.recording_path()
    published_t: list[float] = []
    with open_session(endpoint=f"tcp/127.0.0.1:{port}") as pub_session:
        pubs = Publishers(pub_session, robot)
        pubs.wait_matched()
        for i in range(300):  # ~1.5 s at 200 Hz
            msg = kin(m.State, i)
            pubs.put("state", m.encode(msg))
            published_t.append(msg.t)
            if i % 10 == 0:
                pubs.put("lowlevel_status", m.encode(status(i // 10, "RUNNING")))
            time.sleep(0.005)
        os.kill(proc.proc.pid, signal.SIGKILL)
        proc.proc.wait(timeout=DEADLINE)
        pubs.close()
    assert proc.proc.returncode == -signal.SIGKILL
    with path.open("rb") as f, pytest.raises(McapError):
        list(make_reader(f).iter_messages())
    unfinished = mcap_tools.info(path)
    assert not unfinished["finished"]
    out = tmp_path / "recovered.mcap"
    report = mcap_tools.recover(path, out)
    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        states = [json.loads(msg.data) for _, _, msg in reader.iter_messages(topics=[TOPICS["state"].key(robot)])]
        assert SESSION_METADATA in {md.name for md in reader.iter_metadata()}
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == report.messages
    assert [s["seq"] for s in states] == list(range(len(states)))  # a prefix of what was published, no holes
    missing_s = published_t[-1] - states[-1]["t"]
    assert missing_s < 0.5, f"{missing_s:.3f} s of state missing after SIGKILL"
    assert report.topics[TOPICS["state"].key(robot)] == len(states)


def test_unwritable_sessions_dir_keeps_running_not_recording(
    tmp_path: Path, recorder_process: Callable[..., RecorderProcess]
) -> None:
    robot = "r5"
    port = free_port()
    blocker = tmp_path / "a-file"
    blocker.write_text("a regular file where the sessions directory's parent should be\n")
    proc = recorder_process(port, robot, blocker / "sessions")
    statuses: list[RecorderStatus] = []
    with open_session(endpoint=f"tcp/127.0.0.1:{port}") as pub_session:
        sub = pub_session.declare_subscriber(
            status_key(robot), lambda s: statuses.append(msgspec.json.decode(s.payload.to_bytes(), type=RecorderStatus))
        )
        wait_for(lambda: len(statuses) >= 2, "two status messages")
        assert proc.proc.poll() is None  # still alive
        assert all(not s.recording for s in statuses)
        assert str(blocker) in statuses[-1].error and "Not a directory" in statuses[-1].error
        pubs = Publishers(pub_session, robot)
        pubs.wait_matched()
        for i in range(5):
            pubs.put("setpoint", m.encode(m.Setpoint(seq=i, position=(0.0, 0.0))))
        wait_for(lambda: statuses[-1].unrecorded == 5, "5 unrecorded messages in the status")
        assert statuses[-1].counts[TOPICS["setpoint"].key(robot)] == 5
        proc.proc.send_signal(signal.SIGTERM)
        assert proc.wait_exit() == 0
        pubs.close()
        sub.undeclare()
    assert any("cannot record into" in line and str(blocker) in line for line in proc.err)
    assert not any(line.startswith("recording to") for line in proc.out)


def test_write_failure_stops_recording_not_the_process_then_sigterm_finishes(
    tmp_path: Path, recorder_process: Callable[..., RecorderProcess]
) -> None:
    """A file that cannot grow (RLIMIT_FSIZE: EFBIG, as on a full disk) stops the recording, not the process.

    The recorder reports ``recording=false`` with the reason, retries into a new
    file (which fits, as nothing more is published), and SIGTERM finishes that
    file validly; the broken one is recoverable.
    """
    robot = "r6"
    port = free_port()
    proc = recorder_process(
        port, robot, tmp_path / "sessions", file_size_limit=96 * 1024, extra=("--retry-period", "0.5")
    )
    path = proc.recording_path()
    statuses: list[RecorderStatus] = []
    with open_session(endpoint=f"tcp/127.0.0.1:{port}") as pub_session:
        sub = pub_session.declare_subscriber(
            status_key(robot), lambda s: statuses.append(msgspec.json.decode(s.payload.to_bytes(), type=RecorderStatus))
        )
        pubs = Publishers(pub_session, robot)
        pubs.wait_matched()
        i = 0
        while not (statuses and not statuses[-1].recording):
            pubs.put("truth", m.encode(kin(m.Truth, i)))
            i += 1
            if i % 100 == 0:
                time.sleep(0.01)
            assert i < 200_000, "the recording never failed"
        failed = statuses[-1]
        assert proc.proc.poll() is None
        assert "File too large" in failed.error and str(path) in failed.error
        wait_for(lambda: statuses[-1].recording and statuses[-1].path != str(path), "recording into a new file")
        second = Path(statuses[-1].path)
        proc.proc.send_signal(signal.SIGTERM)
        assert proc.wait_exit() == 0
        pubs.close()
        sub.undeclare()
    assert any("cannot write" in line and "not recording" in line for line in proc.err)
    with second.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        assert SESSION_METADATA in {md.name for md in reader.iter_metadata()}
    wait_for(lambda: any(line == f"wrote {second}" for line in proc.out), "the summary on stdout")
    report = mcap_tools.recover(path, tmp_path / "recovered.mcap")
    assert 0 < report.topics[TOPICS["truth"].key(robot)] < i


# --------------------------------------------------------------------------- zenoh_session


def test_zenoh_session_listen_or_connect_from_a_config_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two sessions from one config file: the first listens, the second finds the port taken and connects."""
    port = free_port()
    config = write_zenoh_config(tmp_path / "z.json5", port)
    monkeypatch.setenv("ARCHER_ZENOH_CONFIG", str(config))
    assert resolve_config_path() == config.resolve()
    got: list[bytes] = []
    with open_session() as first, open_session(config) as second:
        sub = first.declare_subscriber("archer/zs/state", lambda s: got.append(s.payload.to_bytes()))
        pub = second.declare_publisher("archer/zs/state", congestion_control=zenoh.CongestionControl.BLOCK)
        wait_for(lambda: matched(pub), "the subscriber")
        pub.put(b"hello")
        wait_for(lambda: got == [b"hello"], "the sample")
        pub.undeclare()
        sub.undeclare()
    assert ephemeral_endpoint("tcp/127.0.0.1:7447") == "tcp/127.0.0.1:0"
    monkeypatch.setenv("ARCHER_ZENOH_CONFIG", str(tmp_path / "missing.json5"))
    with pytest.raises(ZenohSessionError, match=r"missing\.json5 \(\$ARCHER_ZENOH_CONFIG\) does not exist"):
        resolve_config_path()
    with pytest.raises(ZenohSessionError, match="loopback"):
        open_session(endpoint="tcp/0.0.0.0:7447")


# --------------------------------------------------------------------------- CAN frames from the canopen lowlevel


def test_canopen_lowlevel_can_frames_recorded_and_exported_to_candump(
    robot_hw: Robot, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    robot = robot_hw  # the canopen backend's limits (the HIL plant's too)
    robot_id = "rcan"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    published: list[m.CanFrames] = []
    with PlantProcess() as plant:
        plant.open(load_hil_config(overrides=['hil.plant.stand="always"']), imu_link=str(tmp_path / "imu"))
        overrides = [f"canopen.bus.port={plant.port}", f"canopen.imu.path={plant.imu_link}"]
        overrides += ['canopen.mocap.source="none"', "canopen.consumer_timeout_ms=500"]
        overrides += ["canopen.drive_heartbeat_timeout_ms=1000", "canopen.missed_cycles_fault=500"]
        backend = CanopenBackend(robot, config=load_canopen_config(overrides=overrides))
        with open_session(endpoint=endpoint) as rec_session, open_session(endpoint=endpoint) as node_session:
            rec = Recorder(rec_session, RecorderOptions(robot_id=robot_id, sessions_dir=tmp_path, publish_status=False))
            rec.start()
            rec_session.declare_subscriber(
                TOPICS["lowlevel_can"].key(robot_id),
                lambda s: published.append(m.decode(s.payload.to_bytes(), m.CanFrames)),
            )
            loop = LowlevelLoop(robot, load_lowlevel_config(), backend)
            node = LowlevelNode(loop, node_session, robot_id=robot_id)
            thread = threading.Thread(target=node.run, daemon=True)
            thread.start()
            key = TOPICS["lowlevel_can"].key(robot_id)
            try:
                wait_for(lambda: rec.counters()[key].received >= 20, "20 CAN batches at the recorder")
            finally:
                node.stop()
                thread.join(timeout=DEADLINE)
                node.close()
            assert not thread.is_alive()
            sent = node.counts["lowlevel_can"]
            own = {
                TOPICS[name].key(robot_id): node.counts[name] for name in ("state", "lowlevel_status", "lowlevel_can")
            }
            wait_for(
                lambda: all(rec.counters()[k].received == n for k, n in own.items()), "everything the node published"
            )
            summary = rec.finish()
        plant.close_plant()

    # the recorder's counts equal the publishing node's own counters; every CAN batch is in the
    # file, in order, with every frame the tap took
    assert {k: summary.topics[k].written for k in own} == own and summary.decode_errors == 0
    assert sent == len(published) and own[TOPICS["state"].key(robot_id)] > 0
    (path,) = summary.files
    with path.open("rb") as f:
        batches = [m.decode(msg.data, m.CanFrames) for _, _, msg in make_reader(f).iter_messages(topics=[key])]
    assert batches == published
    assert [b.seq for b in batches] == list(range(1, sent + 1))
    assert sum(b.dropped for b in batches) == 0 and sum(b.count for b in batches) == batches[-1].total
    frames = [f for b in batches for f in b.frames()]
    assert len(frames) == node.can_frames
    ids = {f.arbitration_id for f in frames if f.t >= 0.0 and not f.rx}
    assert {0x080, 0x201, 0x202, 0x203, 0x204} <= ids
    assert {0x181, 0x182, 0x183, 0x184} <= {f.arbitration_id for f in frames if f.rx}
    assert any(f.t < 0.0 and f.arbitration_id == 0x601 for f in frames)  # commissioning SDOs, before t = 0

    # archer log info: the CAN channel like the other topics, and its frames
    info = mcap_tools.info(path)
    assert info["topics"][key]["count"] == sent and info["topics"][key]["nominal_rate_hz"] == 20.0
    can_info = info["can"][key]
    assert (can_info["frames"], can_info["batches"], can_info["lost_frames"]) == (len(frames), sent, 0)
    assert can_info["ids"]["0x080"] == sum(1 for f in frames if f.arbitration_id == 0x080)

    # archer log can: a candump log python-can reads back as the same frames
    out = tmp_path / "session.log"
    assert cli.main(["log", "can", str(path), "--out", str(out), "--time", "robot", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["frames"] == len(frames) and report["offset_s"] == 0.0
    read = list(can.LogReader(str(out)))
    assert len(read) == len(frames)
    for got, want in zip(read, frames, strict=True):
        assert (got.arbitration_id, bytes(got.data), got.is_rx) == (want.arbitration_id, want.data, want.rx)
        assert (got.is_extended_id, got.is_remote_frame, got.is_error_frame) == (want.extended, want.remote, False)
        assert got.timestamp == pytest.approx(want.t, abs=1e-6)
    epoch = mcap_tools.export_can(path, tmp_path / "epoch.log")
    assert epoch.time_base == "epoch" and epoch.offset_s > 1e9
    stamps = [msg.timestamp for msg in can.LogReader(str(tmp_path / "epoch.log"))]
    assert stamps == pytest.approx([f.t + epoch.offset_s for f in frames], abs=2e-6)


def test_service_plans_and_stats_recorded_as_many_as_the_service_published(robot: Robot, tmp_path: Path) -> None:
    """A real ServiceNode plans from a state stream; the recorder's ``plan`` and ``mpc/stats``
    counts equal the service's own publish counters (``ServiceNode.counts``)."""
    from service.config import load_mpc_config
    from service.node import ServiceNode
    from service.settings import load_service_settings

    robot_id = "svcrec"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # two peers (peers do not route between other peers): the states are put from the
    # service's own session, which delivers them locally to the service and over TCP to the recorder
    with open_session(endpoint=endpoint) as rec_session, open_session(endpoint=endpoint) as svc_session:
        rec = Recorder(
            rec_session, RecorderOptions(robot_id=robot_id, sessions_dir=tmp_path, profile="sim", status_period=0.2)
        )
        rec.start()
        node = ServiceNode(robot, load_mpc_config(), load_service_settings(), svc_session, robot_id=robot_id)
        thread = threading.Thread(target=node.run, kwargs={"duration": 60.0}, daemon=True)
        thread.start()
        pub = svc_session.declare_publisher(TOPICS["state"].key(robot_id))
        plan_key, stats_key = TOPICS["plan"].key(robot_id), TOPICS["mpc_stats"].key(robot_id)
        try:
            wait_for(lambda: matched(pub), "the service's and the recorder's state subscribers")
            for seq in range(1, 301):  # 1.5 s of state at 200 Hz: ~150 updates
                state = m.State(
                    seq=seq,
                    t=0.005 * seq,
                    position=(0.0, 0.0, 0.55),
                    quat_wxyz=(1.0, 0.0, 0.0, 0.0),
                    velocity=(0.0, 0.0, -0.1),
                    angular_velocity_body=(0.0, 0.0, 0.0),
                    contact=False,
                    wheel_angles=(0.0, 0.0, 0.0),
                    wheel_speeds=(0.0, 0.0, 0.0),
                    foot_deflection=0.03,
                    foot_velocity=0.0,
                )
                pub.put(m.encode(state))
                time.sleep(0.005)
        finally:
            node.stop()
            thread.join(timeout=10.0)
        published = dict(node.counts)
        assert published["plans"] > 20 and published["stats"] >= published["plans"], str(published)
        wait_for(
            lambda: (
                rec.counters()[plan_key].received == published["plans"]
                and rec.counters()[stats_key].received == published["stats"]
            ),
            "every plan and stats message at the recorder",
        )
        node.close()
        summary = rec.finish()
    assert summary.dropped == 0 and summary.unrecorded == 0
    assert (summary.topics[plan_key].received, summary.topics[plan_key].written) == (published["plans"],) * 2
    assert (summary.topics[stats_key].received, summary.topics[stats_key].written) == (published["stats"],) * 2


def test_an_archer_process_prints_its_threads_on_the_stacks_signal_and_goes_on(
    tmp_path: Path, recorder_process: Callable[..., RecorderProcess]
) -> None:
    """``kill -USR1`` of an ``archer`` process: every thread's stack on stderr (the recorder's writer
    thread among them), and the process keeps running and exits cleanly after."""
    proc = recorder_process(free_port(), "r9", tmp_path / "sessions")
    proc.recording_path()
    proc.proc.send_signal(cli.STACKS_SIGNAL)
    wait_for(lambda: any("Current thread" in line for line in proc.err), "the stacks on stderr")
    wait_for(lambda: any("recorder.py" in line and "_loop" in line for line in proc.err), "the writer thread's frames")
    assert proc.proc.poll() is None
    proc.proc.send_signal(signal.SIGTERM)
    assert proc.wait_exit() == 0
