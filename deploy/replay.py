"""Replaying a recorded session into Zenoh under another robot id (``archer replay``).

What is republished: every message of a channel whose topic is a wire key
``archer/<recorded id>/<suffix>`` of :data:`core.topics.TOPICS`
(:func:`core.topics.topic_for_key`), on ``archer/<replay id>/<suffix>``, payload
unchanged. Never republished: the derived channels (``derived/*``, they are not
wire keys), ``cmd/*`` (queries are not topics), and the status of a recorder or
of an earlier replay (``recorder/status``, ``replay/status``).

Safety: a replay publishes ``plan``, ``setpoint`` and ``state`` — what drives a
robot. :class:`Replayer` therefore refuses (:class:`ReplayError`) a replay id
the file was recorded under, and a replay id under which an active process
holds a liveliness token (anything but :data:`PASSIVE_PROCESSES`: a lowlevel, a
service, a HIL bus would act on the replayed messages; another replay would
interleave with this one). While it runs it keeps watching: when such a
process appears it pauses and refuses to play until it is gone.

Timing: a message is due when the session position reaches its offset, the
message's ``log_time`` (the recorder's receive time) minus the first replayable
message's. The position moves with wall time times the speed while playing
(:class:`Timeline`, pure: every method takes the wall time, so it is tested
without clocks). Seeking, pausing and speed changes re-anchor it; a seek (or
the loop) restarts the file reader at the new position. A seek while paused shows the
session there: the reader restarts :data:`PAUSED_SEEK_PREVIEW_S` s before the position and
publishes at once what lies at or before it (the newest state there last), then waits. Messages of
latest-wins topics (congestion "drop") more than ``late_skip_s`` behind their
due time are skipped (counted) so a slow machine keeps the timeline honest;
``lossless`` publishes everything (BLOCK congestion on every key, no skipping).

Reading: one pass over the file at start builds a small index
(:class:`SessionFile`: the file offset and time span of every chunk, the
channels, counts); playback then reads from the first chunk that reaches the
position, with mcap's record stream, so memory does not grow with the session.
Unfinished files (a killed recorder) replay up to their cut. Within a file,
messages are replayed in file order, which is their ``log_time`` order for the
recorder and ``sim/mcaplog``.
The reader and the timeline (pure, no Zenoh) are :mod:`deploy.replay_session`;
this module is the Zenoh executor and its ``cmd/replay`` controls.

On the wire, under the replay id: :class:`~core.messages.ReplayStatus` on
``replay/status`` every ``status_period`` s and on every change; a liveliness
token ``alive/replay``; a ``cmd/replay`` queryable taking a
:class:`~core.messages.CommandRequest` whose ``params`` hold any of
``playing`` (0 | 1), ``speed`` (0 < s ≤ 100) and ``seek`` (s into the session),
answered by a :class:`~core.messages.CommandReply` (``state`` "playing" |
"paused"; ``detail`` position, duration, speed). Anyone may send it: it moves a
timeline, never a robot (see Safety), so the dashboard lets viewers use it.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import zenoh

from core import topics
from core.errors import WireError
from core.messages import CommandReply, CommandRequest, ReplayStatus, decode, encode
from core.publishers import PRIORITY, declare_publisher
from deploy.replay_session import _NS, ReplayError, ReplayMessage, SessionFile, Timeline, _check_speed

#: Robot id a replay publishes under when none is given.
DEFAULT_REPLAY_ID = "replay"
#: Name of the replay's liveliness token (``alive/replay``) and command verb (``cmd/replay``).
PROCESS = "replay"
#: Processes whose tokens under the replay id do not stop a replay: they only watch.
PASSIVE_PROCESSES = frozenset({"dashboard", "recorder", "status"})
#: s between two ReplayStatus publications.
DEFAULT_STATUS_PERIOD = 0.1
#: A latest-wins message this many s behind its due time is skipped.
DEFAULT_LATE_SKIP_S = 0.25
#: s to wait for liveliness replies when checking the replay id is free.
LIVELINESS_CHECK_S = 0.5
#: Command parameters of ``cmd/replay``.
COMMAND_PARAMS = ("playing", "speed", "seek")
#: How far before a paused replay's position its reader restarts, s: what it publishes at once after a seek.
PAUSED_SEEK_PREVIEW_S = 0.25

_LOG = logging.getLogger(__name__)


# --------------------------------------------------------------------------- the Zenoh executor


def check_replay_id(source: SessionFile, robot_id: str) -> str:
    """``robot_id`` if it is valid and not one ``source`` was recorded under, else :class:`ReplayError`."""
    topics.validate_robot_id(robot_id)
    if robot_id in source.robot_ids:
        raise ReplayError(
            f"{source.path}: recorded under robot id {robot_id!r}; replaying into the same id would "
            f"drive that robot (plan, setpoint, state); choose another with --robot-id (default "
            f"{DEFAULT_REPLAY_ID!r})"
        )
    return robot_id


@dataclass(frozen=True)
class ReplayOptions:
    """How a :class:`Replayer` runs (see the module docstring)."""

    robot_id: str = DEFAULT_REPLAY_ID
    speed: float = 1.0
    start: float = 0.0
    loop: bool = False
    paused: bool = False
    lossless: bool = False
    status_period: float = DEFAULT_STATUS_PERIOD
    late_skip_s: float = DEFAULT_LATE_SKIP_S


@dataclass
class ReplayCounters:
    """Messages ``published`` and ``skipped`` (late, latest-wins) per replay key; loops and seeks done."""

    published: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)
    loops: int = 0
    seeks: int = 0


class Replayer:
    """Replays ``source`` on ``session`` (open; the caller closes it after :meth:`stop`).

    :meth:`start` checks the replay id (see Safety in the module docstring),
    declares the publishers, the token and the queryable and starts the
    playback thread; :meth:`stop` ends it. ``clock`` is the wall clock (s).
    """

    def __init__(
        self,
        session: zenoh.Session,
        source: SessionFile,
        options: ReplayOptions,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.robot_id = check_replay_id(source, options.robot_id)
        if not options.status_period > 0.0:
            raise ReplayError(f"status period {options.status_period!r} s: must be > 0")
        if not (math.isfinite(options.start) and 0.0 <= options.start <= source.duration):
            raise ReplayError(f"--from {options.start:g} s: must be within the session, 0 to {source.duration:.3f} s")
        self._session = session
        self._source = source
        self._opt = options
        self._clock = clock
        self._cond = threading.Condition()
        self.timeline = self._new_timeline()
        self.counters = ReplayCounters()
        self._blockers: set[str] = set()
        self._stop = threading.Event()
        self.ended = threading.Event()
        self._thread: threading.Thread | None = None
        self._publishers: dict[int, zenoh.Publisher] = {}
        self._keys: dict[int, str] = {}
        self._status_pub: zenoh.Publisher | None = None
        self._declared: list[Any] = []
        self._status_seq = 0
        self._status_due = 0.0
        self._changed = True
        self._robot_t = 0.0

    def _new_timeline(self) -> Timeline:
        opt = self._opt
        return Timeline(
            self._source.duration,
            wall=self._clock(),
            start=opt.start,
            speed=opt.speed,
            playing=not opt.paused,
            loop=opt.loop,
        )

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Check the replay id is free of active processes, declare everything, start playing."""
        if self._thread is not None:
            raise ReplayError("replay: already started")
        active = self._active_processes()
        if active:
            raise ReplayError(
                f"robot id {self.robot_id!r} has active processes ({', '.join(sorted(active))}): replaying into "
                "it would drive them; choose another --robot-id"
            )
        for cid, channel in self._source.channels.items():
            key = channel.topic.key(self.robot_id)
            block = self._opt.lossless or channel.topic.congestion == "block"
            cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
            self._keys[cid] = key
            priority = PRIORITY[channel.topic.congestion]
            self._publishers[cid] = self._session.declare_publisher(key, congestion_control=cc, priority=priority)
        self._status_pub = declare_publisher(self._session, self.robot_id, "replay_status")
        liveliness = self._session.liveliness()
        self._declared.append(
            liveliness.declare_subscriber(topics.alive_keyexpr(self.robot_id), self._on_alive, history=True)
        )
        self._declared.append(liveliness.declare_token(topics.alive_key(self.robot_id, PROCESS)))
        self._declared.append(
            self._session.declare_queryable(topics.cmd_key(self.robot_id, PROCESS), self._on_query, complete=True)
        )
        with self._cond:
            self.timeline = self._new_timeline()  # the session starts now, not when the replayer was made
        self._thread = threading.Thread(target=self._run, name="archer-replay", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop playing, publish a last status (paused), undeclare everything."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        with self._cond:
            self.timeline.set_playing(self._clock(), False)
            self._changed = True
        self._publish_status(force=True)
        for handle in reversed(self._declared):
            with contextlib.suppress(zenoh.ZError):
                handle.undeclare()
        self._declared.clear()
        for pub in [*self._publishers.values(), self._status_pub]:
            if pub is not None:
                with contextlib.suppress(zenoh.ZError):
                    pub.undeclare()
        self._publishers.clear()
        self._status_pub = None

    def __enter__(self) -> Replayer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _active_processes(self) -> set[str]:
        replies = self._session.liveliness().get(topics.alive_keyexpr(self.robot_id), timeout=LIVELINESS_CHECK_S)
        found = set()
        for reply in replies:
            if reply.ok is not None:
                process = str(reply.ok.key_expr).rsplit("/", 1)[-1]
                if process not in PASSIVE_PROCESSES:
                    found.add(process)
        return found

    # ------------------------------------------------------------------ control

    def status(self) -> ReplayStatus:
        """The current :class:`ReplayStatus`."""
        with self._cond:
            return self._status_locked(self._clock())

    def _status_locked(self, wall: float) -> ReplayStatus:
        self._status_seq += 1
        tl = self.timeline
        return ReplayStatus(
            seq=self._status_seq,
            t=self._robot_t,
            source=str(self._source.path),
            robot_id=",".join(sorted(self._source.robot_ids)),
            position=tl.position(wall),
            duration=tl.duration,
            playing=tl.playing,
            speed=tl.speed,
        )

    def command(self, params: Mapping[str, float]) -> CommandReply:
        """Apply ``cmd/replay`` ``params`` (all or nothing); the reply says the resulting state."""
        unknown = sorted(set(params) - set(COMMAND_PARAMS))
        if unknown:
            return self._reply(False, f"unknown parameter(s) {unknown}; have {list(COMMAND_PARAMS)}")
        with self._cond:
            wall = self._clock()
            tl = self.timeline
            playing = params.get("playing")
            if playing is not None and playing not in (0.0, 1.0):
                return self._reply_locked(False, f"playing {playing!r}: must be 0 or 1", wall)
            if playing == 1.0 and self._blockers:
                return self._reply_locked(False, self._blocked_text(), wall)
            try:
                if "speed" in params:
                    _check_speed(params["speed"])
                if "seek" in params:
                    tl.check_position(params["seek"], "seek")
            except ReplayError as exc:
                return self._reply_locked(False, str(exc), wall)
            if "speed" in params:
                tl.set_speed(wall, params["speed"])
            if "seek" in params:
                tl.seek(wall, params["seek"])
                self.counters.seeks += 1
            if playing is not None:
                tl.set_playing(wall, playing == 1.0)
            self._changed = True
            self._cond.notify_all()
            return self._reply_locked(True, "", wall)

    def _reply(self, ok: bool, error: str) -> CommandReply:
        with self._cond:
            return self._reply_locked(ok, error, self._clock())

    def _reply_locked(self, ok: bool, error: str, wall: float) -> CommandReply:
        tl = self.timeline
        return CommandReply(
            ok=ok,
            error=error,
            state="playing" if tl.playing else "paused",
            detail={"position": tl.position(wall), "duration": tl.duration, "speed": tl.speed},
        )

    def _blocked_text(self) -> str:
        return (
            f"refusing to play: active process(es) {sorted(self._blockers)} under robot id {self.robot_id!r} "
            "would act on the replayed messages"
        )

    def _on_query(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b"{}"
        try:
            request = decode(payload, CommandRequest, key=str(query.key_expr))
        except WireError as exc:
            reply = self._reply(False, f"invalid request: {exc}")
        else:
            reply = self.command(request.params)
        query.reply(query.key_expr, encode(reply))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        process = str(sample.key_expr).rsplit("/", 1)[-1]
        if process in PASSIVE_PROCESSES or process == PROCESS:  # its own token (another was refused at start)
            return
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self._blockers.add(process)
                if self.timeline.playing:
                    self.timeline.set_playing(self._clock(), False)
                    _LOG.warning("replay paused: %s", self._blocked_text())
            else:
                self._blockers.discard(process)
            self._changed = True
            self._cond.notify_all()

    # ------------------------------------------------------------------ playback thread

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._cond:
                generation = self.timeline.generation
                position = self.timeline.origin
                if not self.timeline.playing:  # paused: show the session at the position (module docstring)
                    position = max(position - PAUSED_SEEK_PREVIEW_S, 0.0)
            restarted = False
            for msg in self._source.messages(position):
                outcome = self._wait_due(msg.offset, generation)
                if outcome == "stop":
                    return
                if outcome == "restart":
                    restarted = True
                    break
                self._publish(msg)
            if not restarted and not self._wait_end(generation):
                return

    def _wait_due(self, offset: float, generation: int) -> str:
        """Wait until ``offset`` is due: "due", "restart" (a jump happened) or "stop"."""
        while True:
            with self._cond:
                if self._stop.is_set():
                    return "stop"
                if self.timeline.generation != generation:
                    return "restart"
                wall = self._clock()
                due = self.timeline.wall_at(offset)
                if due is not None and wall >= due:
                    return "due"
                if due is None and offset <= self.timeline.position(wall):  # paused past it (after a seek)
                    return "due"
                timeout = self._status_timeout(wall)
                if due is not None:
                    timeout = min(timeout, due - wall)
                if not self._changed:
                    self._cond.wait(max(timeout, 0.0))
            self._publish_status()

    def _wait_end(self, generation: int) -> bool:
        """After the last message: loop, or pause at the end and wait for a jump. False when stopping."""
        while True:
            with self._cond:
                if self._stop.is_set():
                    return False
                wall = self._clock()
                if self.timeline.advance(wall):
                    self._changed = True
                    if self.timeline.generation != generation:
                        self.counters.loops += 1
                    else:
                        self.ended.set()
                if self.timeline.generation != generation:
                    if not self.timeline.at_end:
                        self.ended.clear()
                    return True
                timeout = self._status_timeout(wall)
                end = self.timeline.wall_at(self.timeline.duration)
                if end is not None:
                    timeout = min(timeout, end - wall)
                if not self._changed:
                    self._cond.wait(max(timeout, 0.0))
            self._publish_status()

    def _status_timeout(self, wall: float) -> float:
        return max(self._status_due - wall, 0.0)

    def _publish(self, msg: ReplayMessage) -> None:
        cid = msg.channel.channel_id
        key = self._keys[cid]
        if not self._opt.lossless and msg.channel.topic.congestion == "drop":
            with self._cond:
                due = self.timeline.wall_at(msg.offset)
                late = due is not None and self._clock() - due > self._opt.late_skip_s
            if late:
                self.counters.skipped[key] = self.counters.skipped.get(key, 0) + 1
                return
        self._publishers[cid].put(msg.payload)
        self.counters.published[key] = self.counters.published.get(key, 0) + 1
        if msg.channel.topic.name in ("state", "truth"):
            self._robot_t = msg.publish_ns / _NS

    def _publish_status(self, *, force: bool = False) -> None:
        with self._cond:
            wall = self._clock()
            if not (force or self._changed or wall >= self._status_due):
                return
            status = self._status_locked(wall)
            self._changed = False
            self._status_due = wall + self._opt.status_period
        pub = self._status_pub
        if pub is not None:
            pub.put(encode(status))
