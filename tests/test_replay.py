"""``archer replay``: the pure timeline, the file index, and replays over real Zenoh of a recorded session.

- :class:`deploy.replay_session.Timeline` with explicit wall times (no clocks): speed,
  ``--from``, pause, seek, speed changes, the end (pause or loop), bad values;
- :class:`deploy.replay_session.SessionFile` on a session written by the real recorder
  (fed by real Zenoh publishers of the synthetic hopper): which channels are
  replayed (wire keys only: no derived channels, no recorder/replay status),
  reading from a position, an unfinished (cut) copy of the file;
- a replay over real Zenoh (``lossless``): a subscriber under the replay id gets
  every replayable message of the file, byte for byte, in file order per key,
  and publishing spans at least a fraction of the scaled duration (a lower
  bound: the replay cannot be early; nothing is asserted about being late);
- refusing the recorded robot id (in-process and through ``archer replay``) and a
  replay id with an active process; a process appearing mid-replay pauses it;
- ``cmd/replay`` pause / seek / speed change what ``replay/status`` says; bad
  parameters get an error reply.

Waits are for outcomes (a message, a status), bounded by :data:`DEADLINE`, never asserted.
"""

from __future__ import annotations

import shutil
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader
from support import free_port

from core import topics
from core.messages import CommandReply, CommandRequest, ReplayStatus, Setpoint, decode, encode
from core.params import Robot
from dashboard.synthetic import Feeder
from deploy import cli
from deploy.recorder import Recorder, RecorderOptions
from deploy.replay import Replayer, ReplayOptions
from deploy.replay_session import ReplayError, SessionFile, Timeline
from deploy.zenoh_session import open_session

DEADLINE = 30.0
RECORDED_ID = "rec"
STATE_MESSAGES = 120


def wait_for(condition: Callable[[], bool], what: str, deadline: float = DEADLINE) -> None:
    end = time.monotonic() + deadline
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


# --------------------------------------------------------------------------- timeline (pure)


def test_timeline_speed_and_from() -> None:
    tl = Timeline(10.0, wall=100.0, start=2.0, speed=2.0)
    assert tl.position(100.0) == 2.0 and tl.origin == 2.0
    assert tl.position(101.5) == pytest.approx(5.0)
    assert tl.wall_at(6.0) == pytest.approx(102.0)
    offsets = [2.0, 2.5, 3.0, 4.0, 8.0]
    assert tl.due(offsets, 100.0) == 1
    assert tl.due(offsets, 100.5) == 3
    assert tl.due(offsets, 101.0) == 4
    assert tl.due(offsets, 200.0) == 5
    assert tl.position(200.0) == 10.0  # clamped at the end


def test_timeline_pause_and_resume_keep_the_position() -> None:
    tl = Timeline(10.0, wall=0.0)
    tl.set_playing(3.0, False)
    assert tl.position(3.0) == pytest.approx(3.0)
    assert tl.position(50.0) == pytest.approx(3.0)  # frozen while paused
    assert tl.wall_at(4.0) is None and tl.due([1.0, 3.0, 3.5], 50.0) == 2
    tl.set_playing(50.0, True)
    assert tl.position(51.0) == pytest.approx(4.0)
    assert tl.wall_at(5.0) == pytest.approx(52.0)
    assert tl.generation == 0  # pausing is no jump


def test_timeline_speed_change_is_continuous() -> None:
    tl = Timeline(100.0, wall=0.0, speed=1.0)
    tl.set_speed(10.0, 4.0)
    assert tl.position(10.0) == pytest.approx(10.0)
    assert tl.position(12.0) == pytest.approx(18.0)
    tl.set_speed(12.0, 0.5)
    assert tl.position(14.0) == pytest.approx(19.0)
    assert tl.generation == 0


def test_timeline_seek_is_a_jump() -> None:
    tl = Timeline(10.0, wall=0.0)
    tl.seek(1.0, 7.5)
    assert tl.generation == 1 and tl.origin == 7.5
    assert tl.position(1.0) == 7.5 and tl.position(2.0) == pytest.approx(8.5)
    tl.set_playing(2.0, False)
    tl.seek(9.0, 1.0)  # seeking while paused stays paused
    assert tl.generation == 2 and not tl.playing and tl.position(30.0) == 1.0
    with pytest.raises(ReplayError, match="seek 11"):
        tl.seek(9.0, 11.0)
    with pytest.raises(ReplayError, match="seek -1"):
        tl.seek(9.0, -1.0)


def test_timeline_end_pauses_or_loops() -> None:
    tl = Timeline(2.0, wall=0.0)
    assert not tl.advance(1.0)
    assert tl.advance(2.5)
    assert tl.at_end and not tl.playing and tl.position(99.0) == 2.0 and tl.generation == 0
    tl.set_playing(10.0, True)  # play from the end starts over
    assert tl.generation == 1 and tl.position(10.0) == 0.0 and tl.position(11.0) == pytest.approx(1.0)

    looping = Timeline(2.0, wall=0.0, speed=2.0, loop=True)
    assert looping.advance(1.25)  # the end was at wall 1.0
    assert looping.playing and looping.generation == 1 and looping.origin == 0.0
    assert looping.position(1.25) == pytest.approx(0.5)  # the cadence is kept across the loop


def test_timeline_rejects_bad_values() -> None:
    for speed in (0.0, -1.0, 101.0, float("nan")):
        with pytest.raises(ReplayError, match="speed"):
            Timeline(1.0, wall=0.0, speed=speed)
    with pytest.raises(ReplayError, match="start 5"):
        Timeline(1.0, wall=0.0, start=5.0)
    tl = Timeline(1.0, wall=0.0)
    with pytest.raises(ReplayError, match="speed"):
        tl.set_speed(0.0, float("inf"))


# --------------------------------------------------------------------------- a recorded session


@dataclass(frozen=True)
class Recorded:
    path: Path
    payloads: dict[str, list[bytes]]  # replayable payloads per recorded key, in file order
    derived: int  # messages on derived channels


def record_session(tmp: Path, robot: Robot, robot_id: str, endpoint: str) -> Path:
    """Record the synthetic hopper (real publishers, the real recorder) until ``STATE_MESSAGES`` states."""
    with open_session(endpoint=endpoint) as rec_session, open_session(endpoint=endpoint) as pub_session:
        rec = Recorder(rec_session, RecorderOptions(robot_id=robot_id, sessions_dir=tmp, profile="sim"))
        rec.start()
        token = pub_session.liveliness().declare_token(topics.alive_key(robot_id, "lowlevel"))
        setpoints = pub_session.declare_publisher(
            topics.key(robot_id, "setpoint"), congestion_control=zenoh.CongestionControl.BLOCK
        )
        feeder = Feeder(pub_session, robot, robot_id, state_hz=100.0, plan_hz=25.0, status_hz=10.0).start()
        state_key = topics.key(robot_id, "state")
        wait_for(lambda: rec.counters()[state_key].received >= 10, "the recorder receiving")
        setpoints.put(encode(Setpoint(position=(0.3, 0.0), seq=1, source="test")))
        wait_for(lambda: rec.counters()[state_key].received >= STATE_MESSAGES, "a recorded session")
        feeder.stop()
        token.undeclare()
        setpoints.undeclare()
        summary = rec.finish()
    (path,) = summary.files
    return path


def file_payloads(path: Path) -> tuple[dict[str, list[bytes]], int]:
    payloads: dict[str, list[bytes]] = {}
    derived = 0
    with path.open("rb") as f:
        for _, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            if "/derived/" in channel.topic:
                derived += 1
            else:
                payloads.setdefault(channel.topic, []).append(msg.data)
    return payloads, derived


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory, robot: Robot) -> Recorded:
    tmp = tmp_path_factory.mktemp("sessions")
    path = record_session(tmp, robot, RECORDED_ID, f"tcp/127.0.0.1:{free_port()}")
    payloads, derived = file_payloads(path)
    return Recorded(path, payloads, derived)


def test_session_file_index(recorded: Recorded, tmp_path: Path) -> None:
    source = SessionFile.open(recorded.path)
    assert source.finished and source.tail_error == ""
    assert source.robot_ids == {RECORDED_ID}
    assert recorded.derived > 0  # pose, supervisor, alive: in the file, not replayed
    assert source.counts == {k: len(v) for k, v in recorded.payloads.items()}
    assert {c.topic.name for c in source.channels.values()} >= {"state", "truth", "plan", "setpoint"}
    assert source.duration > 0.5  # 120 states at 100 Hz
    everything = list(source.messages(0.0))
    assert len(everything) == source.message_count
    assert [m.offset for m in everything] == sorted(m.offset for m in everything)
    later = list(source.messages(source.duration / 2))
    assert later and all(m.offset >= source.duration / 2 for m in later)
    assert later == everything[-len(later) :]
    assert list(source.messages(source.duration + 1.0)) == []

    cut = tmp_path / "cut.mcap"
    data = recorded.path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    partial = SessionFile.open(cut)
    assert not partial.finished and 0 < partial.message_count < source.message_count
    assert len(list(partial.messages(0.0))) == partial.message_count


def test_session_file_errors(tmp_path: Path) -> None:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(ReplayError, match="empty file"):
        SessionFile.open(empty)
    text = tmp_path / "notes.mcap"
    text.write_text("hello")
    with pytest.raises(ReplayError, match="not an MCAP file"):
        SessionFile.open(text)
    with pytest.raises(ReplayError, match="cannot open"):
        SessionFile.open(tmp_path / "missing.mcap")


# --------------------------------------------------------------------------- replays over Zenoh


class Listener:
    """Everything under ``archer/<robot_id>/**`` on ``session``: wire payloads in order, statuses apart."""

    def __init__(self, session: zenoh.Session, robot_id: str) -> None:
        self.robot_id = robot_id
        self.lock = threading.Lock()
        self.received: list[tuple[str, bytes, float]] = []
        self.statuses: list[ReplayStatus] = []
        self.status_key = topics.key(robot_id, "replay_status")
        self._sub = session.declare_subscriber(topics.robot_keyexpr(robot_id), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        with self.lock:
            if key == self.status_key:
                self.statuses.append(decode(payload, ReplayStatus))
            else:
                self.received.append((key, payload, time.monotonic()))

    def last_status(self) -> ReplayStatus | None:
        with self.lock:
            return self.statuses[-1] if self.statuses else None

    def status_where(self, predicate: Callable[[ReplayStatus], bool], what: str) -> ReplayStatus:
        found: list[ReplayStatus] = []

        def check() -> bool:
            with self.lock:
                found[:] = [s for s in self.statuses if predicate(s)]
            return bool(found)

        wait_for(check, what)
        return found[-1]

    def close(self) -> None:
        self._sub.undeclare()


def command(session: zenoh.Session, robot_id: str, **params: float) -> CommandReply:
    replies = list(
        session.get(topics.cmd_key(robot_id, "replay"), payload=encode(CommandRequest(params=params)), timeout=DEADLINE)
    )
    assert replies and replies[0].ok is not None
    return decode(replies[0].ok.payload.to_bytes(), CommandReply)


@pytest.fixture
def sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(endpoint=endpoint) as a, open_session(endpoint=endpoint) as b:
        yield a, b


def test_replay_republishes_everything_in_order_with_scaled_timing(
    recorded: Recorded, sessions: tuple[zenoh.Session, zenoh.Session]
) -> None:
    replay_session, test_session = sessions
    listener = Listener(test_session, "replay")
    source = SessionFile.open(recorded.path)
    speed = 2.0
    with Replayer(replay_session, source, ReplayOptions(speed=speed, paused=True, lossless=True)) as replayer:
        # the status reaching the listener proves the route; then play from the start
        listener.status_where(lambda s: not s.playing, "a paused status")
        reply = command(test_session, "replay", playing=1)
        assert reply.ok and reply.state == "playing"
        assert replayer.ended.wait(DEADLINE)
        wait_for(lambda: len(listener.received) >= source.message_count, "every replayed message")
        end = listener.status_where(lambda s: s.position == s.duration and not s.playing, "the status at the end")
    listener.close()

    assert end.source == str(recorded.path) and end.robot_id == RECORDED_ID
    assert end.duration == pytest.approx(source.duration)
    got: dict[str, list[bytes]] = {}
    for key, payload, _ in listener.received:
        got.setdefault(key, []).append(payload)
    expected = {
        key.replace(f"archer/{RECORDED_ID}/", "archer/replay/", 1): payloads
        for key, payloads in recorded.payloads.items()
        if not key.endswith("/recorder/status")
    }
    assert got == expected  # every message, byte for byte, in order per key; nothing derived, nothing else
    assert replayer.counters.skipped == {}
    times = [t for _, _, t in listener.received]
    assert times[-1] - times[0] >= 0.5 * source.duration / speed


def test_replay_refuses_the_recorded_robot_id(
    recorded: Recorded, sessions: tuple[zenoh.Session, zenoh.Session], capsys: pytest.CaptureFixture[str]
) -> None:
    replay_session, _ = sessions
    source = SessionFile.open(recorded.path)
    with pytest.raises(ReplayError, match=f"recorded under robot id '{RECORDED_ID}'.*drive that robot"):
        Replayer(replay_session, source, ReplayOptions(robot_id=RECORDED_ID))
    code = cli.main(
        ["replay", str(recorded.path), "--robot-id", RECORDED_ID, "--endpoint", f"tcp/127.0.0.1:{free_port()}"]
    )
    assert code == 2
    assert "would drive that robot" in capsys.readouterr().err


def test_replay_refuses_and_pauses_for_active_processes(
    recorded: Recorded, sessions: tuple[zenoh.Session, zenoh.Session]
) -> None:
    replay_session, test_session = sessions
    source = SessionFile.open(recorded.path)
    token = test_session.liveliness().declare_token(topics.alive_key("busy", "lowlevel"))
    wait_for(
        lambda: any(r.ok is not None for r in replay_session.liveliness().get(topics.alive_keyexpr("busy"))),
        "the token seen by the replay's session",
    )
    with pytest.raises(ReplayError, match=r"active processes \(lowlevel\)"):
        Replayer(replay_session, source, ReplayOptions(robot_id="busy")).start()
    token.undeclare()
    with Replayer(test_session, source, ReplayOptions(robot_id="twice", paused=True)):
        wait_for(
            lambda: any(r.ok is not None for r in replay_session.liveliness().get(topics.alive_keyexpr("twice"))),
            "the first replay's token",
        )
        with pytest.raises(ReplayError, match=r"active processes \(replay\)"):
            Replayer(replay_session, source, ReplayOptions(robot_id="twice")).start()

    listener = Listener(test_session, "guarded")
    with Replayer(replay_session, source, ReplayOptions(robot_id="guarded", loop=True)):
        listener.status_where(lambda s: s.playing, "a playing status")
        service = test_session.liveliness().declare_token(topics.alive_key("guarded", "service"))
        listener.status_where(lambda s: not s.playing, "the replay pausing for the service")
        refused = command(test_session, "guarded", playing=1)
        assert not refused.ok and "service" in refused.error and refused.state == "paused"
        service.undeclare()
        wait_for(lambda: command(test_session, "guarded", playing=1).ok, "play allowed once the service is gone")
    listener.close()


def test_cmd_replay_pause_seek_and_speed_change_the_status(
    recorded: Recorded, sessions: tuple[zenoh.Session, zenoh.Session]
) -> None:
    replay_session, test_session = sessions
    source = SessionFile.open(recorded.path)
    listener = Listener(test_session, "ctl")
    with Replayer(replay_session, source, ReplayOptions(robot_id="ctl", loop=True)) as replayer:
        listener.status_where(lambda s: s.playing and s.speed == 1.0, "a playing status")

        paused = command(test_session, "ctl", playing=0)
        assert paused.ok and paused.state == "paused"
        held = listener.status_where(lambda s: not s.playing, "a paused status")
        with listener.lock:
            before = len(listener.statuses)
        wait_for(lambda: len(listener.statuses) >= before + 3, "more periodic statuses")
        assert listener.last_status() is not None
        assert {s.position for s in listener.statuses[before:]} == {held.position}  # frozen while paused

        target = round(source.duration / 3, 3)
        sought = command(test_session, "ctl", seek=target)
        assert sought.ok and sought.detail["position"] == pytest.approx(target)
        listener.status_where(lambda s: not s.playing and s.position == pytest.approx(target), "the sought position")

        faster = command(test_session, "ctl", speed=3.0, playing=1)
        assert faster.ok and faster.state == "playing"
        listener.status_where(lambda s: s.playing and s.speed == 3.0, "the new speed")

        for bad, why in (({"speed": 0.0}, "speed"), ({"seek": 1e6}, "seek"), ({"volume": 1.0}, "unknown")):
            reply = command(test_session, "ctl", **bad)
            assert not reply.ok and why in reply.error
        assert replayer.counters.seeks == 1
    listener.close()


def test_archer_replay_command_plays_to_the_end(
    recorded: Recorded, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cut = tmp_path / "cut.mcap"
    shutil.copy(recorded.path, cut)
    code = cli.main(
        [
            *("replay", str(cut), "--speed", "8", "--from", "0.2", "--lossless", "--exit-at-end"),
            *("--endpoint", f"tcp/127.0.0.1:{free_port()}"),
        ]
    )
    out = capsys.readouterr().out
    assert code == 0
    assert f"replaying {cut} (finished; recorded as {RECORDED_ID}" in out and "into archer/replay/** at x8" in out
    source = SessionFile.open(cut)
    expected = sum(1 for _ in source.messages(0.2))
    assert f"total: {expected} published" in out


def test_a_paused_seek_publishes_the_session_at_that_position(
    recorded: Recorded, sessions: tuple[zenoh.Session, zenoh.Session]
) -> None:
    """Scrubbing a paused replay moves what is shown: the newest state at or before the position sought is
    published at once (before the fix a paused replay published nothing after a seek: the view stayed put)."""
    replay_session, test_session = sessions
    source = SessionFile.open(recorded.path)
    listener = Listener(test_session, "scrub")
    state_key = topics.key("scrub", "state")
    with Replayer(replay_session, source, ReplayOptions(robot_id="scrub", paused=True)):
        listener.status_where(lambda s: not s.playing, "a paused status")
        for target in (round(0.6 * source.duration, 3), round(0.3 * source.duration, 3)):
            with listener.lock:
                before = len(listener.received)
            assert command(test_session, "scrub", seek=target).ok
            states = [m for m in source.messages(0.0) if m.channel.topic.name == "state" and m.offset <= target]
            expected = states[-1].payload

            def shown(before: int = before, expected: bytes = expected) -> bool:
                got = [p for k, p, _ in listener.received[before:] if k == state_key]
                return bool(got) and got[-1] == expected

            wait_for(shown, f"the recorded state at {target} s")
        assert listener.last_status() is not None and not listener.last_status().playing
    listener.close()
