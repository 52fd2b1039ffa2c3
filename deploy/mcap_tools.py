"""Inspecting and salvaging session MCAP files (``archer log info`` / ``archer log recover``).

Both read the file once, front to back, with mcap's non-seeking record stream
(:class:`mcap.stream_reader.StreamReader`, what ``NonSeekingReader`` iterates
with ``log_time_order=False``): a file whose writer was killed has no summary
or footer, so the seeking reader (``make_reader``) cannot open it, but every
complete chunk before the cut is still readable. Reading stops at the first
record that is truncated or corrupt (:attr:`Scan.tail_error`); everything before
it is used.

:func:`info` summarizes a file (works on unfinished files, and says so):
duration, messages per topic and their rates, gaps longer than
:data:`GAP_PERIODS` nominal periods (nominal rates from :data:`core.topics.TOPICS`),
supervisor transitions and faults (from ``lowlevel/status``, with the recorder's
:class:`~deploy.recorder.SupervisorTracker`), MPC solve-time percentiles (from
``mpc/stats`` ``solve_ms``), the session metadata.

:func:`recover` rewrites what a truncated file holds (header, schemas, channels,
messages, metadata, attachments) as a new, finished and indexed MCAP, adding an
``archer.recovery`` metadata record.

The lowlevel's CAN frames (``lowlevel/can``, :class:`core.messages.CanFrames` batches at
20 Hz) are summarized by :func:`info` under ``can`` (frames, rate, received / sent, frames
the master's tap dropped, batches and frames lost on the wire, frames per arbitration id)
and exported by :func:`export_can` to python-can's candump ``.log`` format
(``archer log can``).
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from array import array
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from core.errors import WireError
from core.messages import (
    CAN_FLAG_ERROR,
    CAN_FLAG_RX,
    CAN_RECORD_SIZE,
    CanFrames,
    LowlevelStatus,
    MpcStats,
    decode,
)
from core.topics import topic_for_key
from deploy.errors import McapToolError
from deploy.recorder import DEFAULT_CHUNK_BYTES, SESSION_END_METADATA, SESSION_METADATA, SupervisorTracker

#: A gap is a silence longer than this many nominal periods of a topic.
GAP_PERIODS = 3.0
#: Name of the metadata record :func:`recover` adds.
RECOVERY_METADATA = "archer.recovery"
#: Percentiles of the MPC solve time reported by :func:`info`.
PERCENTILES = (50, 90, 99)
#: Name of the CAN frames topic (:data:`core.topics.TOPICS`).
CAN_TOPIC = "lowlevel_can"
#: Time bases of :func:`export_can`: wall clock (as ``candump -L``) or the robot's clock.
CAN_TIME_BASES = ("epoch", "robot")
_NS = 1e9
#: :data:`core.messages.CAN_RECORD` as a numpy record (vectorized summaries).
CAN_DTYPE = np.dtype([("t", "<f8"), ("id", "<u4"), ("flags", "u1"), ("dlc", "u1"), ("pad", "V2"), ("data", "u1", (8,))])
assert CAN_DTYPE.itemsize == CAN_RECORD_SIZE


# --------------------------------------------------------------------------- streaming


@dataclass
class Scan:
    """What a front-to-back read found besides the messages.

    ``finished`` the footer was reached (the writer called ``finish``);
    ``tail_error`` why reading stopped early ("" when it did not); ``bytes_read``
    offset up to which the file was understood; ``bytes_total`` file size.
    """

    path: Path
    bytes_total: int
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    finished: bool = False
    tail_error: str = ""
    bytes_read: int = 0
    messages: int = 0


def stream_messages(path: Path | str, scan: Scan | None = None) -> Iterator[tuple[Channel, Message]]:
    """Yield ``(channel, message)`` in file order; fill ``scan`` (schemas, channels, metadata, tail state).

    Raises :class:`McapToolError` when the file cannot be opened or is not an MCAP at all.
    """
    path = Path(path)
    try:
        f = path.open("rb")
    except OSError as exc:
        raise McapToolError(f"{path}: cannot open: {exc.strerror or exc}") from None
    with f:
        size = path.stat().st_size
        if scan is None:
            scan = Scan(path, size)
        else:
            scan.bytes_total = size
        if f.read(8) != b"\x89MCAP0\r\n":
            raise McapToolError(f"{path}: not an MCAP file (bad magic)")
        f.seek(0)
        yield from _records(f, scan)


def _records(f: IO[bytes], scan: Scan) -> Iterator[tuple[Channel, Message]]:
    reader = StreamReader(f, validate_crcs=True, record_size_limit=1 << 30)
    records = reader.records
    while True:
        try:
            record = next(records)
        except StopIteration:
            break
        except (McapError, struct.error, EOFError, ValueError, zlib.error, zstandard.ZstdError, MemoryError) as exc:
            # a record cut by the crash: short read, bad CRC, undecompressible chunk
            scan.tail_error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            break
        scan.bytes_read = f.tell()
        if isinstance(record, Message):
            channel = scan.channels.get(record.channel_id)
            if channel is None:
                scan.tail_error = f"message on unknown channel id {record.channel_id}"
                break
            scan.messages += 1
            yield channel, record
        elif isinstance(record, Schema):
            scan.schemas[record.id] = record
        elif isinstance(record, Channel):
            scan.channels[record.id] = record
        elif isinstance(record, Metadata):
            scan.metadata.append(record)
        elif isinstance(record, Attachment):
            scan.attachments.append(record)
        elif isinstance(record, Header):
            scan.header = record
        elif isinstance(record, Footer):
            scan.finished = True


# --------------------------------------------------------------------------- info


@dataclass
class _TopicAcc:
    topic: str
    schema: str
    times: array = field(default_factory=lambda: array("q"))


def info(path: Path | str) -> dict[str, Any]:
    """A JSON-ready summary of a session file (see the module docstring for what it holds).

    Times: ``duration_s`` between the first and last message's log time; gap
    ``start_s`` relative to the first message of the file; supervisor event
    ``time_s`` likewise, plus the robot time ``t``.
    """
    scan = Scan(Path(path), 0)
    topics: dict[int, _TopicAcc] = {}
    tracker = SupervisorTracker()
    events: list[tuple[int, dict[str, Any]]] = []
    solve_ms = array("d")
    decode_errors: dict[str, int] = {}
    can: dict[str, _CanAcc] = {}
    for channel, msg in stream_messages(path, scan):
        acc = topics.get(channel.id)
        if acc is None:
            schema = scan.schemas.get(channel.schema_id)
            acc = topics[channel.id] = _TopicAcc(channel.topic, schema.name if schema else "")
        acc.times.append(msg.log_time)
        match = topic_for_key(channel.topic)
        if match is None or match[1].name not in ("lowlevel_status", "mpc_stats", CAN_TOPIC):
            continue
        topic = match[1]
        try:
            if topic.name == "mpc_stats":
                solve_ms.append(decode(msg.data, MpcStats).solve_ms)
            elif topic.name == CAN_TOPIC:
                batch = decode(msg.data, CanFrames)
                records = np.frombuffer(batch.raw(), dtype=CAN_DTYPE)
                can.setdefault(channel.topic, _CanAcc()).add(batch, records)
            else:
                for event in tracker.update(decode(msg.data, LowlevelStatus)):
                    events.append((msg.log_time, _event_dict(event)))
        except WireError:
            decode_errors[channel.topic] = decode_errors.get(channel.topic, 0) + 1
    for channel in scan.channels.values():
        if channel.id not in topics:
            schema = scan.schemas.get(channel.schema_id)
            topics[channel.id] = _TopicAcc(channel.topic, schema.name if schema else "")
    if scan.finished:
        scan.bytes_read = scan.bytes_total
    summary = _summarize(scan, topics, events, solve_ms, decode_errors)
    summary["can"] = {key: acc.summary() for key, acc in sorted(can.items())}
    return summary


@dataclass
class _CanRun:
    """Batches of one lowlevel process (``seq`` restarts at 1 with a new process)."""

    last_seq: int = 0
    counted: int = 0
    last_total: int = 0

    def lost_frames(self) -> int:
        return max(0, self.last_total - self.counted)


@dataclass
class _CanAcc:
    """What :func:`info` gathers of one ``lowlevel/can`` channel."""

    batches: int = 0
    frames: int = 0
    rx: int = 0
    errors: int = 0
    dropped: int = 0
    lost_batches: int = 0
    runs: list[_CanRun] = field(default_factory=list)
    t_min: float = math.inf
    t_max: float = -math.inf
    channels: set[str] = field(default_factory=set)
    ids: list[np.ndarray] = field(default_factory=list)

    def add(self, batch: CanFrames, records: np.ndarray) -> None:
        if not self.runs or batch.seq <= self.runs[-1].last_seq:
            self.runs.append(_CanRun())
        run = self.runs[-1]
        if run.last_seq and batch.seq > run.last_seq + 1:
            self.lost_batches += batch.seq - run.last_seq - 1
        run.last_seq, run.last_total = batch.seq, batch.total
        run.counted += batch.count + batch.dropped
        self.batches += 1
        self.frames += batch.count
        self.dropped += batch.dropped
        self.channels.add(batch.channel)
        if len(records):
            flags = records["flags"]
            self.rx += int(np.count_nonzero(flags & CAN_FLAG_RX))
            self.errors += int(np.count_nonzero(flags & CAN_FLAG_ERROR))
            t = records["t"]
            self.t_min, self.t_max = min(self.t_min, float(t.min())), max(self.t_max, float(t.max()))
            self.ids.append(records["id"].copy())

    def summary(self) -> dict[str, Any]:
        span = self.t_max - self.t_min if self.frames > 1 else 0.0
        ids: dict[str, int] = {}
        if self.ids:
            values, counts = np.unique(np.concatenate(self.ids), return_counts=True)
            ids = {f"0x{int(v):03X}": int(c) for v, c in zip(values, counts, strict=True)}
        return {
            "channels": sorted(self.channels),
            "batches": self.batches,
            "frames": self.frames,
            "frames_per_s": round((self.frames - 1) / span, 1) if span > 0 else None,
            "rx": self.rx,
            "tx": self.frames - self.rx,
            "error_frames": self.errors,
            "first_t": round(self.t_min, 6) if self.frames else None,
            "last_t": round(self.t_max, 6) if self.frames else None,
            "dropped": self.dropped,
            "lost_batches": self.lost_batches,
            "lost_frames": sum(run.lost_frames() for run in self.runs),
            "runs": len(self.runs),
            "ids": ids,
        }


def _event_dict(event: Any) -> dict[str, Any]:
    keys = ("kind", "t", "state", "previous", "reason", "code", "message", "fault_t")
    return {k: getattr(event, k) for k in keys}


def _summarize(
    scan: Scan,
    topics: dict[int, _TopicAcc],
    events: list[tuple[int, dict[str, Any]]],
    solve_ms: array,
    decode_errors: dict[str, int],
) -> dict[str, Any]:
    starts = [acc.times[0] for acc in topics.values() if acc.times]
    ends = [acc.times[-1] for acc in topics.values() if acc.times]
    t0 = min(starts) if starts else 0
    t1 = max(ends) if ends else 0
    out_topics: dict[str, Any] = {}
    for acc in sorted(topics.values(), key=lambda a: a.topic):
        times = np.sort(np.frombuffer(acc.times, dtype=np.int64))
        span = (times[-1] - times[0]) / _NS if len(times) > 1 else 0.0
        match = topic_for_key(acc.topic)
        nominal = match[1].rate_hz if match else None
        gaps: list[dict[str, float]] = []
        if nominal and len(times) > 1:
            diffs = np.diff(times) / _NS
            for i in np.flatnonzero(diffs > GAP_PERIODS / nominal):
                gaps.append({"start_s": round((times[i] - t0) / _NS, 6), "duration_s": round(float(diffs[i]), 6)})
        out_topics[acc.topic] = {
            "schema": acc.schema,
            "count": len(times),
            "rate_hz": round((len(times) - 1) / span, 3) if span > 0 else None,
            "nominal_rate_hz": nominal,
            "first_s": round((times[0] - t0) / _NS, 6) if len(times) else None,
            "last_s": round((times[-1] - t0) / _NS, 6) if len(times) else None,
            "gaps": gaps,
            "decode_errors": decode_errors.get(acc.topic, 0),
        }
    transitions = [{"time_s": round((ns - t0) / _NS, 6), **e} for ns, e in events if e["kind"] == "transition"]
    faults = [{"time_s": round((ns - t0) / _NS, 6), **e} for ns, e in events if e["kind"] == "fault"]
    for item in (*transitions, *faults):
        item.pop("kind")
    solve: dict[str, Any] = {"count": len(solve_ms)}
    if len(solve_ms):
        values = np.frombuffer(solve_ms, dtype=np.float64)
        solve.update({f"p{p}": round(float(np.percentile(values, p)), 4) for p in PERCENTILES})
        solve["max"] = round(float(values.max()), 4)
        solve["mean"] = round(float(values.mean()), 4)
    meta = next((m.metadata for m in scan.metadata if m.name == SESSION_METADATA), {})
    end = next((m.metadata for m in scan.metadata if m.name == SESSION_END_METADATA), None)
    return {
        "file": str(scan.path),
        "finished": scan.finished,
        "truncated": bool(scan.tail_error),
        "tail_error": scan.tail_error,
        "bytes_total": scan.bytes_total,
        "bytes_read": scan.bytes_read,
        "library": scan.header.library if scan.header else "",
        "start_time_utc": _utc(t0) if starts else None,
        "end_time_utc": _utc(t1) if ends else None,
        "duration_s": round((t1 - t0) / _NS, 6),
        "message_count": scan.messages,
        "topics": out_topics,
        "supervisor": {"transitions": transitions, "faults": faults},
        "mpc_solve_ms": solve,
        "session": {k: v for k, v in meta.items() if not k.startswith("config:")},
        "recorder": _recorder_counters(end),
        "config_files": sorted(k.split(":", 1)[1] for k in meta if k.startswith("config:")),
        "metadata": sorted({m.name for m in scan.metadata}),
        "attachments": len(scan.attachments),
    }


def _recorder_counters(end: dict[str, str] | None) -> dict[str, Any] | None:
    """The recorder's own counters from the ``archer.session.end`` record (None in an unfinished file)."""
    if end is None:
        return None
    out: dict[str, Any] = {}
    for k, v in end.items():
        try:
            out[k] = json.loads(v) if k != "end_time_utc" else v
        except ValueError:
            out[k] = v
    return out


def _utc(ns: int) -> str:
    return datetime.fromtimestamp(ns / _NS, UTC).isoformat().replace("+00:00", "Z")


def format_info(summary: dict[str, Any]) -> str:
    """``info``'s result as text for people."""
    lines = [f"file:      {summary['file']}"]
    if not summary["finished"]:
        how = f"stopped at byte {summary['bytes_read']} of {summary['bytes_total']}"
        reason = f" ({summary['tail_error']})" if summary["tail_error"] else ""
        lines.append(f"status:    UNFINISHED (no summary: the writer did not finish; {how}{reason})")
        lines.append("           read with the non-seeking reader; `archer log recover` rebuilds an indexed file")
    else:
        lines.append("status:    finished")
    s = summary["session"]
    if s:
        lines.append(
            f"session:   robot {s.get('robot_id', '?')}, profile {s.get('profile') or '-'}, "
            f"version {s.get('software_version', '?')}, git {s.get('git_revision', '?')}, host {s.get('host', '?')}"
        )
    lines.append(f"start:     {summary['start_time_utc'] or '-'}   end: {summary['end_time_utc'] or '-'}")
    lines.append(f"duration:  {summary['duration_s']:.3f} s, {summary['message_count']} messages")
    lines.append("topics:")
    width = max((len(t) for t in summary["topics"]), default=10)
    for topic, t in summary["topics"].items():
        rate = f"{t['rate_hz']:.1f} Hz" if t["rate_hz"] is not None else "- Hz"
        nominal = f" (nominal {t['nominal_rate_hz']:g})" if t["nominal_rate_hz"] else ""
        errors = f", {t['decode_errors']} invalid" if t["decode_errors"] else ""
        lines.append(f"  {topic:<{width}}  {t['count']:>8}  {rate:>10}{nominal}{errors}  [{t['schema']}]")
        for gap in t["gaps"]:
            lines.append(f"  {'':<{width}}  gap of {gap['duration_s']:.3f} s at {gap['start_s']:.3f} s")
    sup = summary["supervisor"]
    if sup["transitions"] or sup["faults"]:
        lines.append("supervisor:")
        for e in sup["transitions"]:
            prev = e["previous"] or "(start)"
            lines.append(f"  {e['time_s']:9.3f} s  {prev} -> {e['state']}  {e['reason']}")
        for e in sup["faults"]:
            lines.append(f"  {e['time_s']:9.3f} s  FAULT {e['code']}: {e['message']} (state {e['state']})")
    rec = summary["recorder"]
    if rec:
        lines.append(
            f"recorder:  {rec.get('received')} received, {rec.get('decode_errors')} failed to decode (kept raw), "
            f"{rec.get('unrecorded')} unrecorded, {rec.get('dropped')} dropped"
        )
    solve = summary["mpc_solve_ms"]
    if solve["count"]:
        pct = ", ".join(f"p{p} {solve[f'p{p}']:.3f}" for p in PERCENTILES)
        lines.append(f"mpc solve: {solve['count']} updates, {pct}, max {solve['max']:.3f} ms")
    for topic, c in summary.get("can", {}).items():
        rate = f"{c['frames_per_s']:.0f} frames/s" if c["frames_per_s"] is not None else "- frames/s"
        lines.append(
            f"can:       {topic} ({', '.join(c['channels']) or '-'}): {c['frames']} frames in {c['batches']} batches, "
            f"{rate} ({c['rx']} received, {c['tx']} sent, {c['error_frames']} error frames)"
        )
        lines.append(
            f"           not recorded: {c['dropped']} dropped by the master's tap, "
            f"{c['lost_batches']} batches / {c['lost_frames']} frames lost on the wire"
        )
        busiest = sorted(c["ids"].items(), key=lambda kv: -kv[1])[:12]
        if busiest:
            lines.append("           ids: " + ", ".join(f"{k} {v}" for k, v in busiest))
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- recover


@dataclass
class RecoverReport:
    """What :func:`recover` salvaged: messages per topic, the log-time span, where and why reading stopped."""

    source: Path
    output: Path
    messages: int
    topics: dict[str, int]
    schemas: int
    channels: int
    metadata: int
    attachments: int
    first_log_time_ns: int | None
    last_log_time_ns: int | None
    bytes_read: int
    bytes_total: int
    source_finished: bool
    tail_error: str

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (paths as strings)."""
        out = dict(vars(self))
        out["source"] = str(self.source)
        out["output"] = str(self.output)
        return out


def default_output(path: Path) -> Path:
    """``x.mcap`` → ``x.recovered.mcap``."""
    return path.with_name(f"{path.stem}.recovered{path.suffix or '.mcap'}")


def recover(
    path: Path | str, output: Path | str | None = None, *, chunk_bytes: int = DEFAULT_CHUNK_BYTES
) -> RecoverReport:
    """Rewrite everything readable in ``path`` as a finished, indexed MCAP at ``output``.

    ``output`` defaults to :func:`default_output`; it must not exist (nor be
    ``path``). Raises :class:`McapToolError` when the input is not an MCAP or the
    output cannot be written. A file without a single readable message still
    gives a valid (empty) output.
    """
    src = Path(path)
    dst = Path(output) if output is not None else default_output(src)
    if dst.exists():
        raise McapToolError(f"{dst}: already exists (choose another output with -o)")
    scan = Scan(src, 0)
    try:
        out = dst.open("xb")
    except OSError as exc:
        raise McapToolError(f"{dst}: cannot create: {exc.strerror or exc}") from None
    topics: dict[str, int] = {}
    first: int | None = None
    last: int | None = None
    try:
        with out:
            writer = Writer(out, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
            started = False
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            for channel, msg in stream_messages(src, scan):
                if not started:
                    _start(writer, scan)
                    started = True
                new_channel = channel_ids.get(channel.id)
                if new_channel is None:
                    new_channel = channel_ids[channel.id] = _copy_channel(writer, scan, channel, schema_ids)
                writer.add_message(new_channel, msg.log_time, msg.data, msg.publish_time, msg.sequence)
                topics[channel.topic] = topics.get(channel.topic, 0) + 1
                first = msg.log_time if first is None else min(first, msg.log_time)
                last = msg.log_time if last is None else max(last, msg.log_time)
            if not started:
                _start(writer, scan)
            for channel in scan.channels.values():
                if channel.id not in channel_ids:
                    channel_ids[channel.id] = _copy_channel(writer, scan, channel, schema_ids)
            for meta in scan.metadata:
                writer.add_metadata(meta.name, meta.metadata)
            for att in scan.attachments:
                writer.add_attachment(att.create_time, att.log_time, att.name, att.media_type, att.data)
            report = RecoverReport(
                source=src,
                output=dst,
                messages=scan.messages,
                topics=topics,
                schemas=len(schema_ids),
                channels=len(channel_ids),
                metadata=len(scan.metadata),
                attachments=len(scan.attachments),
                first_log_time_ns=first,
                last_log_time_ns=last,
                bytes_read=scan.bytes_read,
                bytes_total=scan.bytes_total,
                source_finished=scan.finished,
                tail_error=scan.tail_error,
            )
            writer.add_metadata(
                RECOVERY_METADATA,
                {
                    "source": str(src),
                    "recovered_utc": datetime.now(UTC).isoformat().replace("+00:00", "Z"),
                    "report": json.dumps(report.to_json()),
                },
            )
            writer.finish()
    except McapToolError:
        dst.unlink(missing_ok=True)
        raise
    except OSError as exc:
        dst.unlink(missing_ok=True)
        raise McapToolError(f"{dst}: cannot write: {exc.strerror or exc}") from None
    return report


def _start(writer: Writer, scan: Scan) -> None:
    header = scan.header
    writer.start(profile=header.profile if header else "", library=header.library if header else "archer log recover")


def _copy_channel(writer: Writer, scan: Scan, channel: Channel, schema_ids: dict[int, int]) -> int:
    schema_id = 0
    if channel.schema_id != 0:
        schema_id = schema_ids.get(channel.schema_id, 0)
        schema = scan.schemas.get(channel.schema_id)
        if schema_id == 0 and schema is not None:
            schema_id = schema_ids[channel.schema_id] = writer.register_schema(
                schema.name, schema.encoding, schema.data
            )
    return writer.register_channel(channel.topic, channel.message_encoding, schema_id, dict(channel.metadata))


# --------------------------------------------------------------------------- CAN export


@dataclass
class CanExportReport:
    """What :func:`export_can` wrote: frames, batches, the time base and offset, what was not recorded."""

    source: Path
    output: Path
    topic: str
    frames: int
    batches: int
    rx: int
    tx: int
    time_base: str
    offset_s: float
    first_timestamp: float | None
    last_timestamp: float | None
    dropped: int
    lost_batches: int
    lost_frames: int
    decode_errors: int
    source_finished: bool

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (paths as strings)."""
        out = dict(vars(self))
        out["source"] = str(self.source)
        out["output"] = str(self.output)
        return out


def default_can_output(path: Path) -> Path:
    """``x.mcap`` → ``x.can.log``."""
    return path.with_name(f"{path.stem}.can.log")


def can_topics(path: Path | str) -> list[str]:
    """The ``lowlevel/can`` channels' topics of a file (reads the whole file)."""
    scan = Scan(Path(path), 0)
    for _ in stream_messages(path, scan):
        pass
    return sorted({c.topic for c in scan.channels.values() if _is_can(c.topic)})


def _is_can(topic: str) -> bool:
    match = topic_for_key(topic)
    return match is not None and match[1].name == CAN_TOPIC


def export_can(
    path: Path | str,
    output: Path | str | None = None,
    *,
    robot_id: str | None = None,
    time_base: str = "epoch",
) -> CanExportReport:
    """Write the recorded CAN frames of ``path`` as a candump ``.log`` (python-can's writer).

    ``output`` defaults to :func:`default_can_output` and must not exist; ``robot_id`` picks
    ``archer/<robot_id>/lowlevel/can`` when the file holds several; ``time_base`` "epoch"
    (the candump ``-L`` convention: robot time plus the offset from the first batch's receive
    time, within the delivery latency) or "robot" (the lowlevel's clock, s; commissioning
    frames come before 0). Frames keep their direction (``R`` received / ``T`` sent by the
    master); the candump format keeps of an error frame only that it is one, and python-can
    writes a remote frame without the length it requests. Batches that fail to decode are
    skipped and counted. Raises
    :class:`McapToolError` when the file has no such channel or the output cannot be written.
    """
    import can

    src = Path(path)
    if time_base not in CAN_TIME_BASES:
        raise McapToolError(f"time base {time_base!r}: choose one of {list(CAN_TIME_BASES)}")
    dst = Path(output) if output is not None else default_can_output(src)
    if dst.exists():
        raise McapToolError(f"{dst}: already exists (choose another output with --out)")
    topics = can_topics(src)
    if robot_id is not None:
        wanted = f"archer/{robot_id}/lowlevel/can"
        if wanted not in topics:
            raise McapToolError(f"{src}: no channel {wanted} (CAN channels: {topics or 'none'})")
        topics = [wanted]
    if not topics:
        raise McapToolError(
            f"{src}: no lowlevel/can channel (the lowlevel ran on the twin, or canopen.record_can was off)"
        )
    if len(topics) > 1:
        raise McapToolError(f"{src}: several CAN channels {topics}: choose one with --robot")
    topic = topics[0]
    scan = Scan(src, 0)
    acc = _CanAcc()
    offset: float | None = 0.0 if time_base == "robot" else None
    decode_errors = 0
    first: float | None = None
    last: float | None = None
    try:
        out = dst.open("x", encoding="ascii", newline="\n")
    except OSError as exc:
        raise McapToolError(f"{dst}: cannot create: {exc.strerror or exc}") from None
    try:
        with out:
            writer = can.CanutilsLogWriter(out)
            for channel, msg in stream_messages(src, scan):
                if channel.topic != topic:
                    continue
                try:
                    batch = decode(msg.data, CanFrames, key=topic)
                    frames = batch.frames()
                except WireError:
                    decode_errors += 1
                    continue
                acc.add(batch, np.frombuffer(batch.raw(), dtype=CAN_DTYPE))
                if offset is None:
                    offset = msg.log_time / _NS - batch.t
                for f in frames:
                    stamp = f.t + offset
                    first = stamp if first is None else first
                    last = stamp
                    writer.on_message_received(
                        can.Message(
                            timestamp=stamp,
                            arbitration_id=f.arbitration_id,
                            is_extended_id=f.extended,
                            is_remote_frame=f.remote,
                            is_error_frame=f.error,
                            is_rx=f.rx,
                            dlc=f.dlc if f.remote else len(f.data),
                            data=None if f.remote else f.data,
                            channel=batch.channel,
                            check=False,
                        )
                    )
            writer.stop()
    except OSError as exc:
        dst.unlink(missing_ok=True)
        raise McapToolError(f"{dst}: cannot write: {exc.strerror or exc}") from None
    summary = acc.summary()
    return CanExportReport(
        source=src,
        output=dst,
        topic=topic,
        frames=acc.frames,
        batches=acc.batches,
        rx=summary["rx"],
        tx=summary["tx"],
        time_base=time_base,
        offset_s=offset or 0.0,
        first_timestamp=first,
        last_timestamp=last,
        dropped=acc.dropped,
        lost_batches=acc.lost_batches,
        lost_frames=summary["lost_frames"],
        decode_errors=decode_errors,
        source_finished=scan.finished,
    )
