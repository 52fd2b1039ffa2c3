"""What a replay plays and when (``archer replay``, see :mod:`deploy.replay`): the session file's
index and reader (:class:`SessionFile`) and the playback position over wall time (:class:`Timeline`).

Both are pure of Zenoh: :class:`SessionFile` reads an MCAP file, :class:`Timeline` takes the wall
time as an argument of every method. :class:`deploy.replay.Replayer` publishes what they give.
"""

from __future__ import annotations

import bisect
import math
import struct
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Footer, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from core import topics
from core.topics import Topic
from deploy.errors import DeployError

#: Topics never republished (names of :data:`core.topics.TOPICS`).
NOT_REPLAYED = frozenset({"recorder_status", "replay_status"})
#: Highest playback speed (the ReplayStatus schema's bound).
MAX_SPEED = 100.0

_NS = 1_000_000_000
_READ_ERRORS = (McapError, struct.error, EOFError, ValueError, zlib.error, zstandard.ZstdError, MemoryError)


class ReplayError(DeployError):
    """A session cannot be replayed (names the file, the robot id or the option concerned)."""


# --------------------------------------------------------------------------- timeline (pure)


class Timeline:
    """Where a replay is in the session (s, within ``[0, duration]``) at a wall time (s, any monotonic clock).

    The position is ``anchor_position + (wall - anchor_wall) * speed`` while
    playing, ``anchor_position`` while paused; every change re-anchors at the
    wall time it happens. ``generation`` counts the jumps (seeks, loops) after
    which a reader must restart, from ``origin`` (the position jumped to, or the
    start): messages between it and the current position are overdue, not lost.
    Not thread-safe: :class:`Replayer` holds a lock.
    """

    def __init__(
        self,
        duration: float,
        *,
        wall: float,
        start: float = 0.0,
        speed: float = 1.0,
        playing: bool = True,
        loop: bool = False,
    ) -> None:
        if not (math.isfinite(duration) and duration >= 0.0):
            raise ReplayError(f"session duration {duration!r} s: must be finite and >= 0")
        self.duration = duration
        self.loop = loop
        self.speed = _check_speed(speed)
        self.playing = playing
        self.generation = 0
        self._anchor_wall = wall
        self._anchor_position = self.check_position(start, "start")
        self.origin = self._anchor_position

    def position(self, wall: float) -> float:
        """The session position (s) at ``wall``, clamped to ``[0, duration]``."""
        if not self.playing:
            return self._anchor_position
        p = self._anchor_position + (wall - self._anchor_wall) * self.speed
        return min(max(p, 0.0), self.duration)

    def wall_at(self, position: float) -> float | None:
        """The wall time at which the position reaches ``position`` (past or future); None while paused."""
        if not self.playing:
            return None
        return self._anchor_wall + (position - self._anchor_position) / self.speed

    def due(self, offsets: Sequence[float], wall: float) -> int:
        """How many of the sorted ``offsets`` (s into the session) are due at ``wall``."""
        return bisect.bisect_right(offsets, self.position(wall))

    @property
    def at_end(self) -> bool:
        """Paused at the end of the session (where a non-looping replay stops)."""
        return not self.playing and self._anchor_position >= self.duration

    def set_playing(self, wall: float, playing: bool) -> None:
        """Play or pause; playing from the end starts over from 0 (a jump)."""
        if playing and self.at_end:
            self.seek(wall, 0.0)
        self._reanchor(wall)
        self.playing = playing

    def set_speed(self, wall: float, speed: float) -> None:
        self._reanchor(wall)
        self.speed = _check_speed(speed)

    def seek(self, wall: float, position: float) -> None:
        """Jump to ``position`` s (within ``[0, duration]``); playing or paused as before."""
        self._anchor_position = self.check_position(position, "seek")
        self._anchor_wall = wall
        self.origin = self._anchor_position
        self.generation += 1

    def advance(self, wall: float) -> bool:
        """Handle the end at ``wall``: loop back to 0 (keeping the cadence) or pause at the end. True if so."""
        if not self.playing or self.position(wall) < self.duration:
            return False
        if self.loop and self.duration > 0.0:
            end_wall = self.wall_at(self.duration)
            self.seek(end_wall if end_wall is not None else wall, 0.0)
        else:
            self._anchor_position = self.duration
            self._anchor_wall = wall
            self.playing = False
        return True

    def _reanchor(self, wall: float) -> None:
        self._anchor_position = self.position(wall)
        self._anchor_wall = wall

    def check_position(self, position: float, what: str) -> float:
        """``position`` if it lies within ``[0, duration]``, else :class:`ReplayError` naming ``what``."""
        if not (math.isfinite(position) and 0.0 <= position <= self.duration):
            raise ReplayError(f"{what} {position!r} s: must be within [0, {self.duration:g}] s (the session)")
        return float(position)


def _check_speed(speed: float) -> float:
    if not (math.isfinite(speed) and 0.0 < speed <= MAX_SPEED):
        raise ReplayError(f"speed {speed!r}: must be > 0 and <= {MAX_SPEED:g}")
    return float(speed)


# --------------------------------------------------------------------------- the file


@dataclass(frozen=True)
class ReplayChannel:
    """A replayable channel: the recorded ``key`` of ``robot_id`` and its wire ``topic``."""

    channel_id: int
    key: str
    robot_id: str
    topic: Topic


@dataclass(frozen=True)
class _Block:
    """A chunk (or a message outside chunks) at file ``offset`` whose replayable messages span these log times."""

    offset: int
    first_ns: int
    last_ns: int


@dataclass(frozen=True)
class ReplayMessage:
    """A message to publish: ``offset`` s into the session, on ``channel``, its ``payload``, ``publish_ns``."""

    offset: float
    channel: ReplayChannel
    payload: bytes
    publish_ns: int


@dataclass
class SessionFile:
    """The index of a session file (one pass at :meth:`open`); :meth:`messages` reads from a position.

    ``channels`` the replayable channels by id; ``counts`` replayable messages
    per recorded key; ``start_ns`` / ``end_ns`` log times of the first and last
    replayable message; ``robot_ids`` the ids the file was recorded under;
    ``finished`` / ``tail_error`` whether the file was finished, where reading stopped.
    """

    path: Path
    channels: dict[int, ReplayChannel]
    counts: dict[str, int]
    start_ns: int
    end_ns: int
    robot_ids: frozenset[str]
    finished: bool
    tail_error: str
    blocks: list[_Block] = field(repr=False)

    @property
    def duration(self) -> float:
        return (self.end_ns - self.start_ns) / _NS

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())

    @classmethod
    def open(cls, path: Path | str) -> SessionFile:
        """Index ``path``; :class:`ReplayError` when it is not an MCAP or holds nothing to replay."""
        src = Path(path)
        try:
            f = src.open("rb")
        except OSError as exc:
            raise ReplayError(f"{src}: cannot open: {exc.strerror or exc}") from None
        with f:
            if f.read(8) != b"\x89MCAP0\r\n":
                what = "empty file (0 bytes)" if src.stat().st_size == 0 else "bad magic"
                raise ReplayError(f"{src}: not an MCAP file ({what})")
            f.seek(0)
            indexer = _Indexer()
            indexer.run(f)
        if not indexer.counts:
            cut = f" (reading stopped: {indexer.tail_error})" if indexer.tail_error else ""
            raise ReplayError(f"{src}: no messages on wire keys archer/<robot>/<topic>: nothing to replay{cut}")
        return cls(
            path=src,
            channels=indexer.replayable,
            counts=indexer.counts,
            start_ns=indexer.first_ns,
            end_ns=indexer.last_ns,
            robot_ids=frozenset(c.robot_id for c in indexer.replayable.values()),
            finished=indexer.finished,
            tail_error=indexer.tail_error,
            blocks=indexer.blocks,
        )

    def messages(self, position: float) -> Iterator[ReplayMessage]:
        """The replayable messages from ``position`` s into the session on, in file order."""
        target = self.start_ns + round(position * _NS)
        i = next((k for k, b in enumerate(self.blocks) if b.last_ns >= target), None)
        if i is None:
            return
        with self.path.open("rb") as f:
            f.seek(self.blocks[i].offset)
            records = StreamReader(f, skip_magic=True, validate_crcs=True, record_size_limit=1 << 30).records
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    return
                except _READ_ERRORS:
                    return  # the cut of an unfinished file (already reported by the index)
                if isinstance(record, Footer):
                    return
                if not isinstance(record, Message) or record.log_time < target:
                    continue
                channel = self.channels.get(record.channel_id)
                if channel is not None:
                    yield ReplayMessage(
                        (record.log_time - self.start_ns) / _NS, channel, record.data, record.publish_time
                    )


class _Indexer:
    """The one pass of :meth:`SessionFile.open` over the top-level records (chunks broken up, not kept)."""

    def __init__(self) -> None:
        self.channels: dict[int, Channel] = {}
        self.replayable: dict[int, ReplayChannel] = {}
        self.counts: dict[str, int] = {}
        self.blocks: list[_Block] = []
        self.first_ns = 0
        self.last_ns = 0
        self.finished = False
        self.tail_error = ""

    def run(self, f: IO[bytes]) -> None:
        records = StreamReader(f, emit_chunks=True, validate_crcs=True, record_size_limit=1 << 30).records
        while True:
            offset = f.tell()
            try:
                record = next(records)
                inner = breakup_chunk(record, validate_crc=True) if isinstance(record, Chunk) else [record]
            except StopIteration:
                return
            except _READ_ERRORS as exc:
                self.tail_error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                return
            if isinstance(record, Footer):
                self.finished = True
                return
            span: tuple[int, int] | None = None
            for r in inner:
                if isinstance(r, Channel):
                    self._channel(r)
                elif isinstance(r, Message) and r.channel_id in self.replayable:
                    key = self.replayable[r.channel_id].key
                    self.counts[key] = self.counts.get(key, 0) + 1
                    span = (
                        (r.log_time, r.log_time)
                        if span is None
                        else (min(span[0], r.log_time), max(span[1], r.log_time))
                    )
            if span is not None:
                self.blocks.append(_Block(offset, *span))
                self.first_ns = span[0] if len(self.blocks) == 1 else min(self.first_ns, span[0])
                self.last_ns = max(self.last_ns, span[1])

    def _channel(self, channel: Channel) -> None:
        self.channels[channel.id] = channel
        match = topics.topic_for_key(channel.topic)
        if match is None or match[1].name in NOT_REPLAYED:
            return
        self.replayable[channel.id] = ReplayChannel(channel.id, channel.topic, match[0], match[1])
