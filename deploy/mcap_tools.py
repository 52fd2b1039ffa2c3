"""Inspecting and salvaging session MCAP files (``archer log info`` / ``archer log recover``).

Both read the file once, front to back (:mod:`deploy.mcap_stream`: also a file whose writer
was killed, up to the first truncated or corrupt record, :attr:`Scan.tail_error`).

:func:`info` summarizes a file (works on unfinished files, and says so):
duration, messages per topic and their rates, gaps longer than
:data:`GAP_PERIODS` nominal periods (nominal rates from :data:`core.topics.TOPICS`),
supervisor transitions and faults (from ``lowlevel/status``, with the recorder's
:class:`~deploy.recorder.SupervisorTracker`), MPC solve-time percentiles (from
``mpc/stats`` ``solve_ms``), the CAN frames (:mod:`deploy.mcap_can`), the session metadata,
and the lowlevel's audit trail of operator commands (``LowlevelStatus.audit``, each command once).
A fault the lowlevel counts (``Fault.count``) is one event with its latest ``count`` and ``last_t``;
:func:`format_info` prints consecutive identical events once (:func:`collapse`: same transition
and reason, or same fault code and message, numbers masked) with "×N, first t … last t …".
A recorded payload is untrusted (the recorder keeps what it received): one that does not
decode is counted per topic (``decode_errors``) and the first :data:`BAD_MESSAGES_LISTED`
are listed under ``invalid_messages`` with their topic, log time and error; none stops it.

:func:`recover` rewrites what a truncated file holds (header, schemas, channels,
messages, metadata, attachments) as a new, finished and indexed MCAP (0600, as session
files are), adding an ``archer.recovery`` metadata record.

``archer log can`` (:func:`export_can`) lives in :mod:`deploy.mcap_can`.
"""

from __future__ import annotations

import json
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from mcap.records import Channel
from mcap.writer import CompressionType, Writer

from core.messages import LowlevelStatus, MpcStats, decode
from core.topics import topic_for_key
from deploy.errors import McapToolError
from deploy.mcap_can import CAN_DTYPE as CAN_DTYPE
from deploy.mcap_can import CAN_TIME_BASES as CAN_TIME_BASES
from deploy.mcap_can import CAN_TOPIC, CanSummary, decode_can_batch
from deploy.mcap_can import CanExportReport as CanExportReport
from deploy.mcap_can import can_topics as can_topics
from deploy.mcap_can import default_can_output as default_can_output
from deploy.mcap_can import export_can as export_can
from deploy.mcap_stream import Scan, stream_messages
from deploy.private_files import create_private
from deploy.recorder import DEFAULT_CHUNK_BYTES, SESSION_END_METADATA, SESSION_METADATA
from deploy.recorder_channels import SupervisorTracker
from lowlevel.supervisor import fault_key

#: A gap is a silence longer than this many nominal periods of a topic.
GAP_PERIODS = 3.0
#: Name of the metadata record :func:`recover` adds.
RECOVERY_METADATA = "archer.recovery"
#: Percentiles of the MPC solve time reported by :func:`info`.
PERCENTILES = (50, 90, 99)
#: Messages that failed to decode that :func:`info` lists one by one (all are counted).
BAD_MESSAGES_LISTED = 20
#: Operator commands of the audit trail that :func:`info` lists (the first ones).
AUDIT_LISTED = 10_000
_NS = 1e9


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
    fault_events: dict[tuple[float, str], dict[str, Any]] = {}
    audit: dict[tuple[float, str, str, bool], tuple[int, dict[str, Any]]] = {}
    solve_ms = array("d")
    decode_errors: dict[str, int] = {}
    can: dict[str, CanSummary] = {}
    bad: list[tuple[int, str, str]] = []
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
                batch, records, _ = decode_can_batch(msg.data, channel.topic)
                can.setdefault(channel.topic, CanSummary()).add(batch, records)
            else:
                status = decode(msg.data, LowlevelStatus)
                for event in tracker.update(status):
                    events.append((msg.log_time, _event_dict(event)))
                    if event.kind == "fault":
                        fault_events[(event.fault_t, event.code)] = events[-1][1]
                _count_faults(status, fault_events)
                for entry in status.audit:
                    ident = (entry.t, entry.verb, entry.operator, entry.ok)
                    if ident not in audit and len(audit) < AUDIT_LISTED:
                        audit[ident] = (msg.log_time, {f: getattr(entry, f) for f in entry.__struct_fields__})
        except Exception as exc:  # a recorded payload is untrusted: a WireError, or what a hostile one raises
            decode_errors[channel.topic] = decode_errors.get(channel.topic, 0) + 1
            if topic.name == CAN_TOPIC:
                can.setdefault(channel.topic, CanSummary()).bad_batches += 1
            if len(bad) < BAD_MESSAGES_LISTED:
                bad.append((msg.log_time, channel.topic, f"{type(exc).__name__}: {exc}"[:300]))
    for channel in scan.channels.values():
        if channel.id not in topics:
            schema = scan.schemas.get(channel.schema_id)
            topics[channel.id] = _TopicAcc(channel.topic, schema.name if schema else "")
    if scan.finished:
        scan.bytes_read = scan.bytes_total
    summary = _summarize(scan, topics, events, solve_ms, decode_errors)
    summary["can"] = {key: acc.summary() for key, acc in sorted(can.items())}
    t0 = _first_log_time(topics)
    summary["audit"] = [{"time_s": round((ns - t0) / _NS, 6), **e} for ns, e in sorted(audit.values(), key=_by_t)]
    summary["invalid_messages"] = [
        {"topic": topic, "time_s": round((ns - t0) / _NS, 6), "log_time_utc": _utc(ns), "error": error}
        for ns, topic, error in bad
    ]
    return summary


def _count_faults(status: LowlevelStatus, fault_events: dict[tuple[float, str], dict[str, Any]]) -> None:
    """Bring each fault event's ``count`` / ``last_t`` / ``message`` up to what ``status`` says of it."""
    for fault in status.faults:
        event = fault_events.get((fault.t, fault.code))
        if event is not None and fault.count >= event["count"]:
            event.update(count=fault.count, last_t=fault.last_t, message=fault.message)


def _by_t(item: tuple[int, dict[str, Any]]) -> float:
    return float(item[1]["t"])


def collapse(events: list[dict[str, Any]], key: Callable[[dict[str, Any]], Any]) -> list[list[dict[str, Any]]]:
    """Runs of consecutive events with the same ``key(event)``, oldest first."""
    runs: list[list[dict[str, Any]]] = []
    for e in events:
        if runs and key(runs[-1][0]) == key(e):
            runs[-1].append(e)
        else:
            runs.append([e])
    return runs


def _repeats(run: list[dict[str, Any]]) -> str:
    """How often a run of events repeated and the (log) times of its first and last, or nothing for one event."""
    if len(run) == 1:
        return ""
    return f"  ×{len(run)}, first t {run[0]['time_s']:.3f} s, last t {run[-1]['time_s']:.3f} s"


def _first_log_time(topics: dict[int, _TopicAcc]) -> int:
    return min((acc.times[0] for acc in topics.values() if acc.times), default=0)


def _event_dict(event: Any) -> dict[str, Any]:
    keys = ("kind", "t", "state", "previous", "reason", "code", "message", "fault_t")
    out = {k: getattr(event, k) for k in keys}
    if event.kind == "fault":
        out.update(count=1, last_t=event.fault_t)
    return out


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
        for run in collapse(sup["transitions"], lambda e: (e["previous"], e["state"], fault_key("", e["reason"]))):
            e = run[0]
            prev = e["previous"] or "(start)"
            lines.append(f"  {e['time_s']:9.3f} s  {prev} -> {e['state']}  {e['reason']}{_repeats(run)}")
        for run in collapse(sup["faults"], lambda e: fault_key(e["code"], e["message"])):
            e, count = run[0], sum(x["count"] for x in run)
            times = f" ×{count} (robot t {e['fault_t']:.3f} … {run[-1]['last_t']:.3f} s)" if count > 1 else ""
            lines.append(
                f"  {e['time_s']:9.3f} s  FAULT {e['code']}: {run[-1]['message']}{times} (state {e['state']})"
                f"{_repeats(run)}"
            )
    if summary.get("audit"):
        lines.append("audit:")
        for run in collapse(summary["audit"], lambda e: (e["verb"], e["operator"], e["ok"], e["reason"])):
            e = run[0]
            result = "accepted" if e["ok"] else "refused"
            who = e["operator"] or "(no operator)"
            lines.append(
                f"  {e['time_s']:9.3f} s  robot t {e['t']:.3f} s  {e['verb']} by {who}: {result} ({e['reason']})"
                f"{_repeats(run)}"
            )
    rec = summary["recorder"]
    if rec:
        lines.append(
            f"recorder:  {rec.get('received')} received, {rec.get('decode_errors')} failed to decode (kept raw), "
            f"{rec.get('unrecorded')} unrecorded, {rec.get('dropped')} dropped, {rec.get('failed', 0)} failed"
        )
        if rec.get("writer_error"):
            lines.append(f"           {rec['writer_error']}")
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
        if c["bad_batches"]:
            lines.append(f"           {c['bad_batches']} invalid batches (not counted above; see invalid:)")
        busiest = sorted(c["ids"].items(), key=lambda kv: -kv[1])[:12]
        if busiest:
            lines.append("           ids: " + ", ".join(f"{k} {v}" for k, v in busiest))
    invalid = summary.get("invalid_messages", [])
    if invalid:
        total = sum(t["decode_errors"] for t in summary["topics"].values())
        lines.append(
            f"invalid:   {total} messages failed to decode"
            + (f", the first {len(invalid)}:" if total > len(invalid) else ":")
        )
        for bad in invalid:
            lines.append(f"  {bad['time_s']:9.3f} s ({bad['log_time_utc']})  {bad['topic']}: {bad['error']}")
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
        out = create_private(dst)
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
