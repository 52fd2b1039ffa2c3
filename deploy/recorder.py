"""The session recorder: everything on the wire about one robot, into one MCAP file per session.

What it subscribes to (:func:`wire_channels`): one subscriber per published topic
key of :data:`core.topics.TOPICS` (exact keys, not ``archer/<robot>/**``: an ACL
may allow only those), plus a liveliness subscriber on ``alive/*`` (with history,
so the tokens already alive are recorded at the start).

What it writes (``<sessions_dir>/<robot>-<UTC YYYYmmddTHHMMSSZ>.mcap``):

- one channel per wire key (topic = the Zenoh key, ``message_encoding`` "json",
  the JSON Schema of the topic's struct from :func:`core.messages.json_schema`,
  schema encoding "jsonschema"). Payloads are written exactly as received, also
  when they fail to decode (then counted per topic in ``decode_errors``);
- derived channels (:data:`DERIVED`): ``archer/<robot>/derived/pose``
  (``foxglove.PoseInFrame`` from ``state``, frame "world"),
  ``archer/<robot>/derived/supervisor`` (:class:`SupervisorEvent`: supervisor
  transitions and new faults, from ``lowlevel/status``) and
  ``archer/<robot>/derived/alive`` (:class:`LivelinessEvent`);
- the lowlevel's CAN frames when it runs on CAN: ``lowlevel/can`` is a topic like the
  others (:class:`core.messages.CanFrames` batches at 20 Hz of packed records; ``archer
  log info`` summarizes them, ``archer log can`` exports a candump log);
- a metadata record ``archer.session`` (:func:`session_metadata`): profile, robot
  id, software version, git revision, host, start time (UTC), and the full text of
  every config file used.

Times: ``log_time`` is the receive time (ns since the Unix epoch);
``publish_time`` is the message's ``t`` (robot time, s → ns) when it decodes,
else the receive time; ``sequence`` is the message's ``seq`` (mod 2³²) when it
decodes, else a per-channel counter.

Crash safety: chunks are zstd-compressed and at most :data:`DEFAULT_CHUNK_BYTES`
uncompressed, and the writer thread closes the chunk in progress and flushes the
file every :data:`DEFAULT_FLUSH_INTERVAL` s, so a SIGKILL loses at most that much
(plus what was still queued); ``archer log recover`` rebuilds the index.

Failures never take the process down: a sessions directory that cannot be created
or written, or a write error (disk full), is logged once with the path and the OS
error, the recorder reports ``recording=false`` on ``archer/<robot>/recorder/status``
(:class:`RecorderStatus`, every :data:`DEFAULT_STATUS_PERIOD` s and on change) and
retries a new file every ``retry_period`` s. Messages received while not
recording are counted (``unrecorded``). :meth:`Recorder.finish` writes the summary
(index, statistics) and closes the file.

Threads: Zenoh callbacks only time-stamp and enqueue (bounded queue; overflow is
counted as ``dropped``); one writer thread decodes, derives and writes.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import json
import logging
import math
import os
import platform
import queue
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any, Literal, cast

import msgspec
import zenoh
from mcap.writer import CompressionType, Writer

from core import config as core_config
from core.messages import LowlevelStatus, Message, RecorderStatus, State, WireStruct, decode, encode, json_schema
from core.topics import TOPICS, Topic, alive_keyexpr, robot_prefix
from deploy.errors import RecorderError

#: Uncompressed bytes after which a chunk is closed (platform notes: 16–64 KiB lose almost nothing on a crash).
DEFAULT_CHUNK_BYTES = 32 * 1024
#: s between forced chunk closes + file flushes (bounds the data a SIGKILL loses).
DEFAULT_FLUSH_INTERVAL = 0.2
#: s between two recorder status publications.
DEFAULT_STATUS_PERIOD = 1.0
#: s between two attempts to open a file after a failure.
DEFAULT_RETRY_PERIOD = 5.0
#: Largest number of received samples waiting for the writer thread.
DEFAULT_QUEUE_SIZE = 200_000
#: Name of the session metadata record.
SESSION_METADATA = "archer.session"
#: Name of the metadata record written when a file is finished (the recorder's counters).
SESSION_END_METADATA = "archer.session.end"
#: Frame of the derived poses.
WORLD_FRAME = "world"
#: Suffixes (after ``archer/<robot>/``) of the derived channels.
DERIVED = {"pose": "derived/pose", "supervisor": "derived/supervisor", "alive": "derived/alive"}
#: Key suffix of the recorder's own status (proposed for the core.topics table).
STATUS_SUFFIX = "recorder/status"

_LOG = logging.getLogger(__name__)
_NS = 1_000_000_000
_SEQ_MOD = 1 << 32


# --------------------------------------------------------------------------- structs


class SupervisorEvent(WireStruct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """A supervisor transition or a new fault, derived from ``lowlevel/status``.

    ``t`` robot time s of the status that showed it; ``kind`` "transition" |
    "fault"; ``state`` the supervisor state after it; ``previous`` the state
    before ("" for the first status seen); ``reason`` the transition's reason;
    ``code`` / ``message`` the fault's (faults only); ``fault_t`` robot time s the
    lowlevel stamped the fault with.
    """

    t: float
    kind: Literal["transition", "fault"]
    state: str
    previous: str = ""
    reason: str = ""
    code: str = ""
    message: str = ""
    fault_t: float = 0.0


class LivelinessEvent(WireStruct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """A process's liveliness token appeared (``alive`` true) or went away, on ``key``."""

    key: str
    process: str
    alive: bool


def status_key(robot_id: str) -> str:
    """``archer/<robot_id>/recorder/status``."""
    return f"{robot_prefix(robot_id)}/{STATUS_SUFFIX}"


#: Foxglove's ``foxglove.PoseInFrame`` as a JSON Schema (its published definition).
POSE_IN_FRAME_SCHEMA: Mapping[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
            "description": "Timestamp of pose",
        },
        "frame_id": {"type": "string", "description": "Frame of reference for pose position and orientation"},
        "pose": {
            "title": "foxglove.Pose",
            "description": "Pose in 3D space",
            "type": "object",
            "properties": {
                "position": {
                    "title": "foxglove.Vector3",
                    "description": "Point denoting position in 3D space",
                    "type": "object",
                    "properties": {c: {"type": "number"} for c in "xyz"},
                },
                "orientation": {
                    "title": "foxglove.Quaternion",
                    "description": "Quaternion denoting orientation in 3D space",
                    "type": "object",
                    "properties": {c: {"type": "number"} for c in "xyzw"},
                },
            },
        },
    },
}


def pose_in_frame(state: State) -> dict[str, Any]:
    """``state``'s torso pose as a ``foxglove.PoseInFrame`` (timestamp = robot time ``t``, frame "world")."""
    t = max(state.t, 0.0)
    sec = math.floor(t)
    w, x, y, z = state.quat_wxyz
    px, py, pz = state.position
    return {
        "timestamp": {"sec": sec, "nsec": min(round((t - sec) * _NS), _NS - 1)},
        "frame_id": WORLD_FRAME,
        "pose": {"position": {"x": px, "y": py, "z": pz}, "orientation": {"x": x, "y": y, "z": z, "w": w}},
    }


class SupervisorTracker:
    """Turns a stream of :class:`LowlevelStatus` into :class:`SupervisorEvent` (also used by ``archer log info``).

    A transition when ``state`` differs from the previous status's (and for the
    first status); a fault for every entry of ``faults`` not seen before
    (identified by its time and code; the last ``memory`` are remembered).
    """

    def __init__(self, memory: int = 4096) -> None:
        self._state = ""
        self._seen: set[tuple[float, str]] = set()
        self._order: deque[tuple[float, str]] = deque()
        self._memory = memory

    def update(self, status: LowlevelStatus) -> list[SupervisorEvent]:
        """The events ``status`` reveals, transition first."""
        events: list[SupervisorEvent] = []
        if status.state != self._state:
            events.append(
                SupervisorEvent(
                    t=status.t, kind="transition", state=status.state, previous=self._state, reason=status.reason
                )
            )
            self._state = status.state
        for fault in status.faults:
            ident = (fault.t, fault.code)
            if ident in self._seen:
                continue
            self._seen.add(ident)
            self._order.append(ident)
            if len(self._order) > self._memory:
                self._seen.discard(self._order.popleft())
            events.append(
                SupervisorEvent(
                    t=status.t,
                    kind="fault",
                    state=status.state,
                    reason=status.reason,
                    code=fault.code,
                    message=fault.message,
                    fault_t=fault.t,
                )
            )
        return events


# --------------------------------------------------------------------------- channels


@dataclass(frozen=True)
class ChannelSpec:
    """One MCAP channel: its ``topic``, schema name and JSON Schema, channel metadata, wire topic if any."""

    topic: str
    schema_name: str
    schema: Mapping[str, Any]
    metadata: Mapping[str, str]
    wire: Topic | None = None


def wire_channels(robot_id: str) -> list[ChannelSpec]:
    """A channel per topic of :data:`core.topics.TOPICS` for ``robot_id`` (topic = the Zenoh key).

    The recorder's own status is not recorded (its counters would count themselves).
    """
    out = []
    for topic in TOPICS.values():
        if topic.name == "recorder_status":
            continue
        meta = {
            "source": "zenoh",
            "topic_name": topic.name,
            "congestion": topic.congestion,
            "rate_hz": "" if topic.rate_hz is None else repr(topic.rate_hz),
        }
        schema_name = f"archer.{topic.message_type.__name__}"
        out.append(ChannelSpec(topic.key(robot_id), schema_name, json_schema(topic.message_type), meta, topic))
    return out


def derived_channels(robot_id: str) -> dict[str, ChannelSpec]:
    """The derived channels (:data:`DERIVED`) for ``robot_id``, by short name."""
    prefix = robot_prefix(robot_id)
    state_key = TOPICS["state"].key(robot_id)
    status_topic_key = TOPICS["lowlevel_status"].key(robot_id)
    return {
        "pose": ChannelSpec(
            f"{prefix}/{DERIVED['pose']}",
            "foxglove.PoseInFrame",
            POSE_IN_FRAME_SCHEMA,
            {"source": "derived", "from": state_key},
        ),
        "supervisor": ChannelSpec(
            f"{prefix}/{DERIVED['supervisor']}",
            "archer.SupervisorEvent",
            json_schema(SupervisorEvent),
            {"source": "derived", "from": status_topic_key},
        ),
        "alive": ChannelSpec(
            f"{prefix}/{DERIVED['alive']}",
            "archer.LivelinessEvent",
            json_schema(LivelinessEvent),
            {"source": "derived", "from": alive_keyexpr(robot_id)},
        ),
    }


# --------------------------------------------------------------------------- metadata


def software_version() -> str:
    """The installed ``archer`` distribution's version, else "unknown"."""
    try:
        return importlib.metadata.version("archer")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def git_revision(repo: Path | None = None) -> str:
    """``git rev-parse HEAD`` of the source tree (``+dirty`` when tracked files changed), else "unknown"."""
    where = repo or Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, timeout=5.0, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=where,
            capture_output=True,
            text=True,
            timeout=5.0,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{rev}+dirty" if dirty else rev


def config_files(profile: str | None, extra: Sequence[Path] = ()) -> list[Path]:
    """The config files a session used: ``configs/*.toml``, the profile's overlay, and ``extra`` (Zenoh config)."""
    root = core_config.config_dir()
    files = sorted(root.glob("*.toml"))
    if profile:
        overlay = root / "profiles" / f"{profile}.toml"
        if overlay.is_file():
            files.append(overlay)
    files.extend(p for p in extra if p.is_file())
    return files


def session_metadata(
    *, robot_id: str, profile: str | None, files: Sequence[Path], start: datetime, overrides: Sequence[str] = ()
) -> dict[str, str]:
    """The ``archer.session`` metadata record (string → string; each config file's text under ``config:<path>``)."""
    root = core_config.config_dir()
    meta = {
        "robot_id": robot_id,
        "profile": profile or "",
        "software_version": software_version(),
        "git_revision": git_revision(),
        "host": socket.gethostname(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "start_time_utc": start.isoformat().replace("+00:00", "Z"),
        "overrides": json.dumps(list(overrides)),
        "config_files": json.dumps([_rel(p, root) for p in files]),
    }
    for path in files:
        try:
            meta[f"config:{_rel(path, root)}"] = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            meta[f"config:{_rel(path, root)}"] = f"<unreadable: {exc}>"
    return meta


def _rel(path: Path, root: Path) -> str:
    try:
        return str(path.resolve().relative_to(root.resolve()))
    except ValueError:
        return str(path)


# --------------------------------------------------------------------------- counters


@dataclass
class TopicCounters:
    """Per wire key: samples ``received``, ``decode_errors``, ``written`` to a file, payload ``bytes`` received."""

    received: int = 0
    decode_errors: int = 0
    written: int = 0
    bytes: int = 0


@dataclass
class RecorderOptions:
    """How a :class:`Recorder` runs (see the module docstring for the defaults' reasons)."""

    robot_id: str
    sessions_dir: Path
    profile: str | None = None
    extra_config_files: Sequence[Path] = ()
    overrides: Sequence[str] = ()
    chunk_bytes: int = DEFAULT_CHUNK_BYTES
    flush_interval: float = DEFAULT_FLUSH_INTERVAL
    status_period: float = DEFAULT_STATUS_PERIOD
    retry_period: float = DEFAULT_RETRY_PERIOD
    queue_size: int = DEFAULT_QUEUE_SIZE
    publish_status: bool = True


@dataclass
class RecorderSummary:
    """What :meth:`Recorder.finish` reports: every file written, counters per wire key, totals."""

    files: list[Path]
    topics: dict[str, TopicCounters]
    written: int
    decode_errors: int
    unrecorded: int
    dropped: int
    errors: list[str] = field(default_factory=list)


_Sample = tuple[int, bytes, int]  # channel index, payload, receive time ns
_Alive = tuple[str, bool, int]  # key, alive, receive time ns


class _OpenFile:
    """An MCAP file being written: its stream, writer and channel ids (index of the spec → id)."""

    def __init__(self, path: Path, stream: IO[bytes], writer: Writer, ids: list[int], derived: dict[str, int]):
        self.path = path
        self.stream = stream
        self.writer = writer
        self.ids = ids
        self.derived = derived
        self.sequences: dict[int, int] = {}


class Recorder:
    """Records the wire traffic of one robot to MCAP (see the module docstring).

    ``session`` an open Zenoh session (the caller closes it after :meth:`finish`);
    ``clock_ns`` the receive-time clock (ns since the Unix epoch).
    """

    def __init__(
        self, session: zenoh.Session, options: RecorderOptions, *, clock_ns: Callable[[], int] = time.time_ns
    ) -> None:
        if options.chunk_bytes <= 0 or options.flush_interval <= 0 or options.status_period <= 0:
            raise RecorderError("recorder: chunk_bytes, flush_interval and status_period must be > 0")
        self._session = session
        self._opt = options
        self._clock = clock_ns
        self._channels = wire_channels(options.robot_id)
        self._derived = derived_channels(options.robot_id)
        self._counters = {c.topic: TopicCounters() for c in self._channels}
        self._queue: queue.Queue[_Sample | _Alive] = queue.Queue(maxsize=options.queue_size)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._subscribers: list[Any] = []
        self._publisher: zenoh.Publisher | None = None
        self._file: _OpenFile | None = None
        self._files: list[Path] = []
        self._errors: list[str] = []
        self._error = ""
        self._retry_at = 0.0
        self._written = 0
        self._unrecorded = 0
        self._dropped = 0
        self._status_seq = 0
        self._last_t = 0.0
        self._tracker = SupervisorTracker()
        self._started = datetime.now(UTC)
        self._finished = False

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Open the first file (a failure is reported, not raised), declare the subscribers, start writing."""
        if self._thread is not None:
            raise RecorderError("recorder: already started")
        self._open_file()
        if self._opt.publish_status:
            self._publisher = self._session.declare_publisher(
                status_key(self._opt.robot_id), congestion_control=zenoh.CongestionControl.BLOCK
            )
        for index, spec in enumerate(self._channels):
            self._subscribers.append(self._session.declare_subscriber(spec.topic, self._sample_callback(index)))
        self._subscribers.append(
            self._session.liveliness().declare_subscriber(
                alive_keyexpr(self._opt.robot_id), self._on_alive, history=True
            )
        )
        self._thread = threading.Thread(target=self._run, name="archer-recorder", daemon=True)
        self._thread.start()
        self._publish_status()

    def finish(self) -> RecorderSummary:
        """Stop receiving, write what is queued, finish the file (summary, index), publish a last status."""
        if self._finished:
            return self.summary()
        self._finished = True
        for sub in self._subscribers:
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()
        self._subscribers.clear()
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self._close_file(finish=True)
        self._error = self._error or "finished"
        self._publish_status()
        if self._publisher is not None:
            with contextlib.suppress(zenoh.ZError):
                self._publisher.undeclare()
            self._publisher = None
        return self.summary()

    # ------------------------------------------------------------------ reporting

    @property
    def recording(self) -> bool:
        """A file is open and being written."""
        return self._file is not None

    @property
    def path(self) -> Path | None:
        """The file being written, else the last one."""
        return self._file.path if self._file else (self._files[-1] if self._files else None)

    def counters(self) -> dict[str, TopicCounters]:
        """A copy of the per-wire-key counters."""
        with self._lock:
            return {k: TopicCounters(**vars(v)) for k, v in self._counters.items()}

    def status(self) -> RecorderStatus:
        """The current :class:`RecorderStatus`."""
        with self._lock:
            counts = {k: v.received for k, v in self._counters.items()}
            errors = {k: v.decode_errors for k, v in self._counters.items() if v.decode_errors}
            path = self.path
            self._status_seq += 1
            return RecorderStatus(
                seq=self._status_seq,
                t=self._last_t,
                recording=self.recording,
                path=str(path) if path else "",
                error="" if self.recording else self._error,
                received=sum(counts.values()),
                written=self._written,
                decode_errors=sum(errors.values()),
                unrecorded=self._unrecorded,
                dropped=self._dropped,
                counts=counts,
                errors=errors,
                started_utc=self._started.isoformat().replace("+00:00", "Z"),
            )

    def summary(self) -> RecorderSummary:
        """Files written and counters so far."""
        counters = self.counters()
        return RecorderSummary(
            files=list(self._files),
            topics=counters,
            written=self._written,
            decode_errors=sum(c.decode_errors for c in counters.values()),
            unrecorded=self._unrecorded,
            dropped=self._dropped,
            errors=list(self._errors),
        )

    # ------------------------------------------------------------------ Zenoh callbacks (Zenoh threads)

    def _sample_callback(self, index: int) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            self._enqueue((index, sample.payload.to_bytes(), self._clock()))

        return on_sample

    def _on_alive(self, sample: zenoh.Sample) -> None:
        self._enqueue((str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, self._clock()))

    def _enqueue(self, item: _Sample | _Alive) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            with self._lock:
                self._dropped += 1

    # ------------------------------------------------------------------ writer thread

    def _run(self) -> None:
        next_flush = time.monotonic() + self._opt.flush_interval
        next_status = time.monotonic() + self._opt.status_period
        while True:
            now = time.monotonic()
            timeout = max(0.0, min(next_flush, next_status) - now)
            try:
                item = self._queue.get(timeout=timeout)
            except queue.Empty:
                item = None
            if item is not None:
                self._handle(item)
            elif self._stop.is_set():
                return
            now = time.monotonic()
            if now >= next_flush:
                next_flush = now + self._opt.flush_interval
                self._flush()
                if self._file is None and not self._stop.is_set() and now >= self._retry_at:
                    self._open_file()
            if now >= next_status:
                next_status = now + self._opt.status_period
                self._publish_status()

    def _handle(self, item: _Sample | _Alive) -> None:
        if isinstance(item[0], str):
            key, alive, alive_ns = cast(_Alive, item)
            token = LivelinessEvent(key=key, process=key.rsplit("/", 1)[-1], alive=alive)
            self._write_derived("alive", encode(token), alive_ns, alive_ns, 0)
            return
        index, payload, recv_ns = cast(_Sample, item)
        spec = self._channels[index]
        wire = spec.wire
        assert wire is not None
        msg: Message | None
        try:
            msg = decode(payload, wire.message_type, key=spec.topic)
        except ValueError as exc:
            _LOG.debug("recorder: %s", exc)
            msg = None
        with self._lock:
            counter = self._counters[spec.topic]
            counter.received += 1
            counter.bytes += len(payload)
            if msg is None:
                counter.decode_errors += 1
            else:
                self._last_t = msg.t
        publish_ns = _robot_ns(msg.t) if msg is not None else recv_ns
        sequence = msg.seq % _SEQ_MOD if msg is not None else None
        if self._write(index, payload, recv_ns, publish_ns, sequence):
            with self._lock:
                counter.written += 1
        if isinstance(msg, State):
            self._write_derived("pose", json.dumps(pose_in_frame(msg)).encode(), recv_ns, publish_ns, sequence or 0)
        elif isinstance(msg, LowlevelStatus):
            for event in self._tracker.update(msg):
                self._write_derived("supervisor", encode(event), recv_ns, publish_ns, 0)

    def _write(self, index: int, payload: bytes, log_ns: int, publish_ns: int, sequence: int | None) -> bool:
        f = self._file
        if f is None:
            with self._lock:
                self._unrecorded += 1
            return False
        channel_id = f.ids[index]
        if sequence is None:
            sequence = f.sequences.get(channel_id, 0)
            f.sequences[channel_id] = (sequence + 1) % _SEQ_MOD
        try:
            f.writer.add_message(channel_id, log_time=log_ns, data=payload, publish_time=publish_ns, sequence=sequence)
        except OSError as exc:
            self._fail(f"cannot write {f.path}: {exc}")
            return False
        with self._lock:
            self._written += 1
        return True

    def _write_derived(self, name: str, payload: bytes, log_ns: int, publish_ns: int, sequence: int) -> None:
        f = self._file
        if f is None:
            return
        try:
            f.writer.add_message(
                f.derived[name], log_time=log_ns, data=payload, publish_time=publish_ns, sequence=sequence
            )
        except OSError as exc:
            self._fail(f"cannot write {f.path}: {exc}")
            return
        with self._lock:
            self._written += 1

    def _flush(self) -> None:
        f = self._file
        if f is None:
            return
        try:
            f.writer.flush()
        except OSError as exc:
            self._fail(f"cannot write {f.path}: {exc}")

    # ------------------------------------------------------------------ files

    def _new_path(self) -> Path:
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        base = self._opt.sessions_dir / f"{self._opt.robot_id}-{stamp}"
        path = base.with_suffix(".mcap")
        n = 1
        while path.exists():
            path = Path(f"{base}-{n}.mcap")
            n += 1
        return path

    def _open_file(self) -> None:
        """Open a new session file; on failure report it and schedule a retry."""
        stream: IO[bytes] | None = None
        try:
            self._opt.sessions_dir.mkdir(parents=True, exist_ok=True)
            path = self._new_path()
            stream = open(path, "xb")  # closed by _close_file
            writer = Writer(stream, chunk_size=self._opt.chunk_bytes, compression=CompressionType.ZSTD)
            writer.start(profile="", library=f"archer-recorder {software_version()}")
            ids = []
            for spec in self._channels:
                ids.append(self._register(writer, spec))
            derived = {name: self._register(writer, spec) for name, spec in self._derived.items()}
            files = config_files(self._opt.profile, self._opt.extra_config_files)
            meta = session_metadata(
                robot_id=self._opt.robot_id,
                profile=self._opt.profile,
                files=files,
                start=datetime.now(UTC),
                overrides=self._opt.overrides,
            )
            writer.add_metadata(SESSION_METADATA, meta)
            writer.flush()
        except OSError as exc:
            if stream is not None:
                with contextlib.suppress(OSError):
                    stream.close()
            where = getattr(exc, "filename", None) or self._opt.sessions_dir
            self._report_failure(f"cannot record into {where}: {exc.strerror or exc}")
            return
        self._file = _OpenFile(path, stream, writer, ids, derived)
        self._files.append(path)
        self._error = ""
        _LOG.info("recorder: recording to %s", path)
        self._publish_status()

    @staticmethod
    def _register(writer: Writer, spec: ChannelSpec) -> int:
        schema_id = writer.register_schema(spec.schema_name, "jsonschema", json.dumps(spec.schema).encode())
        return writer.register_channel(spec.topic, "json", schema_id, dict(spec.metadata))

    def _fail(self, reason: str) -> None:
        """A write failed: drop the file (it stays on disk, recoverable), report, retry later."""
        self._close_file(finish=False)
        self._report_failure(reason)

    def _report_failure(self, reason: str) -> None:
        self._error = reason
        self._errors.append(reason)
        self._retry_at = time.monotonic() + self._opt.retry_period
        _LOG.error("recorder: %s; not recording (retrying every %.0f s)", reason, self._opt.retry_period)
        self._publish_status()

    def _close_file(self, *, finish: bool) -> None:
        f = self._file
        if f is None:
            return
        self._file = None
        try:
            if finish:
                f.writer.add_metadata(SESSION_END_METADATA, self._end_metadata())
                f.writer.finish()
                f.stream.flush()
                os.fsync(f.stream.fileno())
        except OSError as exc:
            self._errors.append(f"cannot finish {f.path}: {exc}")
            _LOG.error("recorder: cannot finish %s: %s (recover it with `archer log recover`)", f.path, exc)
        finally:
            with contextlib.suppress(OSError):
                f.stream.close()

    def _end_metadata(self) -> dict[str, str]:
        status = self.status()
        return {
            "end_time_utc": datetime.now(UTC).isoformat().replace("+00:00", "Z"),
            "received": str(status.received),
            "written": str(status.written),
            "decode_errors": str(status.decode_errors),
            "unrecorded": str(status.unrecorded),
            "dropped": str(status.dropped),
            "counts": json.dumps(status.counts),
            "errors": json.dumps(status.errors),
        }

    def _publish_status(self) -> None:
        if self._publisher is None:
            return
        try:
            self._publisher.put(msgspec.json.encode(self.status()))
        except zenoh.ZError as exc:
            _LOG.warning("recorder: cannot publish status: %s", exc)


def _robot_ns(t: float) -> int:
    """Robot time ``t`` s → ns, clamped to MCAP's unsigned range."""
    if not math.isfinite(t) or t <= 0.0:
        return 0
    return min(round(t * _NS), (1 << 64) - 1)
