"""The session recorder: everything on the wire about one robot, into one MCAP file per session.

What it subscribes to (:func:`wire_channels`): one subscriber per published topic
key of :data:`core.topics.TOPICS` (exact keys, not ``archer/<robot>/**``: an ACL
may allow only those), plus a liveliness subscriber on ``alive/*`` (with history,
so the tokens already alive are recorded at the start).

What it writes (``<sessions_dir>/<robot>-<UTC YYYYmmddTHHMMSSZ>.mcap``):

- one channel per wire key and the derived channels (pose, supervisor events, liveliness),
  see :mod:`deploy.recorder_channels`. Payloads are written exactly as received, also
  when they fail to decode (then counted per topic in ``decode_errors``);
- the lowlevel's CAN frames when it runs on CAN: ``lowlevel/can`` is a topic like the
  others (:class:`core.messages.CanFrames` batches at 20 Hz of packed records; ``archer
  log info`` summarizes them, ``archer log can`` exports a candump log);
- a metadata record ``archer.session`` (:func:`session_metadata`): profile, robot
  id, software version, git revision, host, start time (UTC), the config overrides and
  the text of every config file used, with every secret (tokens, passwords, private keys
  and their paths, Zenoh ``usrpwd``) replaced by ``"<redacted>"`` (:mod:`deploy.redact`).

Times: ``log_time`` is the receive time (ns since the Unix epoch);
``publish_time`` is the message's ``t`` (robot time, s → ns) when it decodes,
else the receive time; ``sequence`` is the message's ``seq`` (mod 2³²) when it
decodes, else a per-channel counter.

Files are the owner's only: session files 0600, the directories the recorder creates
0700, whatever the umask (:mod:`deploy.private_files`).

Crash safety: chunks are zstd-compressed and at most :data:`DEFAULT_CHUNK_BYTES`
uncompressed, and the writer thread closes the chunk in progress and flushes the
file every :data:`DEFAULT_FLUSH_INTERVAL` s, so a SIGKILL loses at most that much
(plus what was still queued); ``archer log recover`` rebuilds the index.

Failures never take the process down: a sessions directory that cannot be created
or written, or a write error (disk full), is logged once with the path and the OS
error, the recorder reports ``recording=false`` on ``archer/<robot>/recorder/status``
(:class:`RecorderStatus`, every :data:`DEFAULT_STATUS_PERIOD` s and on change) and
retries a new file every ``retry_period`` s. Messages received while not
recording are counted (``unrecorded``). A file that fails keeps no stub: one without
a single readable message (a full disk at creation, or before its first chunk) is
removed; one with messages is kept as it is, salvageable with ``archer log recover``.
:meth:`Recorder.finish` writes the summary (index, statistics) and closes the file.

Hostile payloads: a payload that fails to decode in any way (a ``WireError``, but also a
``RecursionError`` of a deeply nested document) is written raw and counted in
``decode_errors``; any other exception while handling one message is counted in
``failed`` and logged (the first of each kind per topic, then at most every
:data:`ERROR_LOG_PERIOD` s with the count), and the next message is handled. Should the
writer thread die anyway, :attr:`Recorder.writer_error` says why, the status reports it,
:meth:`Recorder.run_until` returns at once (``archer record`` then exits 1, so the
supervisor sees it) and :meth:`Recorder.finish` counts what was still queued as
``unrecorded``.

Threads: Zenoh callbacks only time-stamp and enqueue (bounded queue; overflow is
counted as ``dropped``); one writer thread decodes, derives and writes.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, cast

import msgspec
import zenoh

from core.messages import LowlevelStatus, Message, RecorderStatus, State, decode, encode
from core.publishers import declare_publisher
from core.topics import alive_key, alive_keyexpr
from deploy.errors import RecorderError
from deploy.rate_limited_log import RateLimitedLog
from deploy.recorder_channels import (
    LivelinessEvent,
    SupervisorTracker,
    derived_channels,
    pose_in_frame,
    wire_channels,
)
from deploy.session_file import SessionFile, SessionFileError
from deploy.session_metadata import SESSION_END_METADATA as SESSION_END_METADATA
from deploy.session_metadata import SESSION_METADATA as SESSION_METADATA
from deploy.session_metadata import config_files, session_metadata
from lowlevel.calibration import calibration_path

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
#: s between two log lines about the same kind of failure on the same topic (the first is logged at once).
ERROR_LOG_PERIOD = 10.0

_LOG = logging.getLogger(__name__)
_NS = 1_000_000_000
_SEQ_MOD = 1 << 32
_U64_MAX = (1 << 64) - 1


# --------------------------------------------------------------------------- counters


@dataclass
class TopicCounters:
    """Per wire key: samples ``received``, ``decode_errors``, ``written`` to a file, payload ``bytes`` received.

    ``failed`` samples the writer thread raised on (not decode errors: counted, logged, skipped).
    """

    received: int = 0
    decode_errors: int = 0
    written: int = 0
    bytes: int = 0
    failed: int = 0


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
    #: The session's stamp (``archer up`` passes its own: a restarted recorder writes the next part,
    #: ``<robot>-<stamp>-1.mcap``); None: the time each file is opened.
    session_stamp: str | None = None


@dataclass
class RecorderSummary:
    """What :meth:`Recorder.finish` reports: every file written, counters per wire key, totals.

    What was lost: ``unrecorded`` (received while no file was open, or still queued when the
    writer thread died), ``dropped`` (the queue was full), ``failed`` (the writer raised on
    them); ``writer_error`` why the writer thread died ("" if it did not).
    """

    files: list[Path]
    topics: dict[str, TopicCounters]
    written: int
    decode_errors: int
    unrecorded: int
    dropped: int
    errors: list[str] = field(default_factory=list)
    failed: int = 0
    writer_error: str = ""


_Sample = tuple[int, bytes, int]  # channel index, payload, receive time ns
_Alive = tuple[str, bool, int]  # key, alive, receive time ns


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
        self._dead = threading.Event()
        self._thread: threading.Thread | None = None
        self._in_hand: _Sample | _Alive | None = None
        self._subscribers: list[Any] = []
        self._publisher: zenoh.Publisher | None = None
        self._file: SessionFile | None = None
        self._files: list[Path] = []
        self._errors: list[str] = []
        self._error = ""
        self._writer_error = ""
        self._error_log = RateLimitedLog(_LOG, ERROR_LOG_PERIOD, "recorder")
        self._retry_at = 0.0
        self._written = 0
        self._unrecorded = 0
        self._dropped = 0
        self._failed = 0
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
            self._publisher = declare_publisher(self._session, self._opt.robot_id, "recorder_status")
        for index, spec in enumerate(self._channels):
            self._subscribers.append(self._session.declare_subscriber(spec.topic, self._sample_callback(index)))
        self._subscribers.append(
            self._session.liveliness().declare_subscriber(
                alive_keyexpr(self._opt.robot_id), self._on_alive, history=True
            )
        )
        # Its own token (`archer status` lists it), undeclared with the subscribers at finish.
        self._subscribers.append(self._session.liveliness().declare_token(alive_key(self._opt.robot_id, "recorder")))
        self._thread = threading.Thread(target=self._run, name="archer-recorder", daemon=True)
        self._thread.start()
        self._publish_status()

    def run_until(self, stop: threading.Event, duration: float | None = None) -> bool:
        """Wait for ``stop`` (or ``duration`` s); False at once if the writer thread dies meanwhile."""
        end = None if duration is None else time.monotonic() + duration
        while not self._dead.is_set():
            wait = 0.25 if end is None else min(0.25, end - time.monotonic())
            if wait <= 0 or stop.wait(wait):
                return True
        return False

    def finish(self) -> RecorderSummary:
        """Stop receiving, write what is queued, finish the file (summary, index), publish a last status.

        When the writer thread had died, what it left in the queue is counted as ``unrecorded``.
        """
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
        self._count_left_in_queue()
        self._close_file(finish=True)
        self._error = self._writer_error or self._error or "finished"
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
    def writer_error(self) -> str:
        """Why the writer thread died ("" while it runs, or after it stopped normally)."""
        return self._writer_error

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
                failed=self._failed,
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
            failed=self._failed,
            writer_error=self._writer_error,
        )

    # ------------------------------------------------------------------ Zenoh callbacks (Zenoh threads)

    def _sample_callback(self, index: int) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            self._enqueue((index, sample.payload.to_bytes(), self._clock()))

        return on_sample

    def _on_alive(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key == alive_key(self._opt.robot_id, "recorder"):  # its own token: the file is the proof of it
            return
        self._enqueue((key, sample.kind == zenoh.SampleKind.PUT, self._clock()))

    def _enqueue(self, item: _Sample | _Alive) -> None:
        if self._dead.is_set():
            self._count_unrecorded(item)
            return
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            with self._lock:
                self._dropped += 1

    def _count_unrecorded(self, item: _Sample | _Alive) -> None:
        with self._lock:
            self._unrecorded += 1
            if not isinstance(item[0], str):
                index, payload, _ = cast(_Sample, item)
                counter = self._counters[self._channels[index].topic]
                counter.received += 1
                counter.bytes += len(payload)

    def _count_left_in_queue(self) -> None:
        while True:
            try:
                self._count_unrecorded(self._queue.get_nowait())
            except queue.Empty:
                return

    # ------------------------------------------------------------------ writer thread

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:
            self._writer_died(exc)
            raise

    def _loop(self) -> None:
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
                self._in_hand = item
                self._handle_guarded(item)
                self._in_hand = None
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

    def _writer_died(self, exc: BaseException) -> None:
        """The writer thread is ending on ``exc``: say so everywhere, keep the file salvageable."""
        self._writer_error = f"recorder writer thread died: {type(exc).__name__}: {exc}"
        self._errors.append(self._writer_error)
        self._dead.set()
        if self._in_hand is not None:
            self._count_unrecorded(self._in_hand)
        _LOG.critical("recorder: %s; nothing more is recorded", self._writer_error)
        with contextlib.suppress(Exception):
            self._close_file(finish=True)
        self._error = self._writer_error
        with contextlib.suppress(Exception):
            self._publish_status()

    def _handle_guarded(self, item: _Sample | _Alive) -> None:
        """:meth:`_handle` ``item``; an exception is counted in ``failed`` and logged, never raised."""
        try:
            self._handle(item)
        except Exception as exc:
            where = item[0] if isinstance(item[0], str) else self._channels[cast(_Sample, item)[0]].topic
            with self._lock:
                self._failed += 1
                if where in self._counters:
                    self._counters[where].failed += 1
            self._error_log.log("cannot record a message", where, exc)

    def _handle(self, item: _Sample | _Alive) -> None:
        if isinstance(item[0], str):
            key, alive, alive_ns = cast(_Alive, item)
            token = LivelinessEvent(key=key, process=key.rsplit("/", 1)[-1], alive=alive)
            self._write_derived("alive", encode(token), alive_ns, alive_ns, 0)
            return
        index, payload, recv_ns = cast(_Sample, item)
        recv_ns = min(max(recv_ns, 0), _U64_MAX)
        spec = self._channels[index]
        wire = spec.wire
        assert wire is not None
        with self._lock:
            counter = self._counters[spec.topic]
            counter.received += 1
            counter.bytes += len(payload)
        msg: Message | None
        try:
            msg = decode(payload, wire.message_type, key=spec.topic)
        except Exception as exc:  # a WireError, or anything a hostile payload makes the decoder raise
            if not isinstance(exc, ValueError):
                self._error_log.log("payload failed to decode (recorded raw)", spec.topic, exc)
            msg = None
        with self._lock:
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
        return self._add(f, channel_id, payload, log_ns, publish_ns, sequence)

    def _write_derived(self, name: str, payload: bytes, log_ns: int, publish_ns: int, sequence: int) -> None:
        f = self._file
        if f is not None:
            self._add(f, f.derived[name], payload, log_ns, publish_ns, sequence)

    def _add(self, f: SessionFile, channel_id: int, payload: bytes, log_ns: int, publish_ns: int, seq: int) -> bool:
        """Add one message to ``f``; a failure (the disk, or the writer raising) ends that file."""
        try:
            f.add(channel_id, payload, log_ns, publish_ns, seq)
        except Exception as exc:  # OSError (disk full) or the writer in an unknown state: the file ends here
            self._fail(f"cannot write {f.path}: {getattr(exc, 'strerror', None) or exc}")
            return False
        with self._lock:
            self._written += 1
        return True

    def _flush(self) -> None:
        f = self._file
        if f is None:
            return
        try:
            f.flush()
        except Exception as exc:
            self._fail(f"cannot write {f.path}: {getattr(exc, 'strerror', None) or exc}")

    # ------------------------------------------------------------------ files

    def _open_file(self) -> None:
        """Open a new session file (0600, in a 0700 directory); on failure report it and retry later."""
        try:
            f = SessionFile.create(
                self._opt.sessions_dir,
                self._opt.robot_id,
                self._channels,
                self._derived,
                lambda: session_metadata(
                    robot_id=self._opt.robot_id,
                    profile=self._opt.profile,
                    files=config_files(
                        self._opt.profile, (*self._opt.extra_config_files, calibration_path(self._opt.robot_id))
                    ),
                    start=datetime.now(UTC),
                    overrides=self._opt.overrides,
                ),
                chunk_bytes=self._opt.chunk_bytes,
                stamp=self._opt.session_stamp,
            )
        except SessionFileError as exc:
            self._report_failure(str(exc))
            return
        self._file = f
        self._files.append(f.path)
        self._error = ""
        _LOG.info("recorder: recording to %s", f.path)
        self._publish_status()

    def _fail(self, reason: str) -> None:
        """A write failed: drop the file (kept if a message reached the disk: recoverable), report, retry later."""
        self._close_file(finish=False)
        self._report_failure(reason)

    def _report_failure(self, reason: str) -> None:
        self._error = reason
        self._errors.append(reason)
        self._retry_at = time.monotonic() + self._opt.retry_period
        _LOG.error("recorder: %s; not recording (retrying every %.0f s)", reason, self._opt.retry_period)
        self._publish_status()

    def _close_file(self, *, finish: bool) -> None:
        """Close the open file (``finish``: with its summary); a file that kept no message is removed."""
        f = self._file
        if f is None:
            return
        self._file = None
        error = f.close(self._end_metadata() if finish else None)
        if error:
            self._errors.append(error)
        if f.removed:
            self._files.remove(f.path)

    def _end_metadata(self) -> dict[str, str]:
        status = self.status()
        return {
            "end_time_utc": datetime.now(UTC).isoformat().replace("+00:00", "Z"),
            "received": str(status.received),
            "written": str(status.written),
            "decode_errors": str(status.decode_errors),
            "unrecorded": str(status.unrecorded),
            "dropped": str(status.dropped),
            "failed": str(status.failed),
            "writer_error": self._writer_error,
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
    return min(round(t * _NS), _U64_MAX)
