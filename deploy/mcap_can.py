"""The lowlevel's recorded CAN frames (``lowlevel/can``): their summary in ``archer log info`` and ``archer log can``.

:class:`core.messages.CanFrames` batches at 20 Hz are summarized by :class:`CanSummary`
(frames, rate, received / sent, frames the master's tap dropped, batches and frames lost on
the wire, frames per arbitration id, batches that are not valid) and exported by
:func:`export_can` to python-can's candump ``.log`` format. A recorded batch is untrusted
input (the recorder keeps what it received): :func:`decode_can_batch` turns anything wrong
with one (not JSON, padded or invalid base64, records that are not ``count`` × 24 bytes,
more records than ``total``) into :class:`core.errors.WireError`, and the tools count it,
with its log time, and go on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from core.errors import WireError
from core.messages import CAN_FLAG_ERROR, CAN_FLAG_RX, CAN_RECORD_SIZE, CanFrame, CanFrames, decode
from core.topics import topic_for_key
from deploy.errors import McapToolError
from deploy.mcap_stream import Scan, stream_messages
from deploy.private_files import create_private

#: Name of the CAN frames topic (:data:`core.topics.TOPICS`).
CAN_TOPIC = "lowlevel_can"
#: Time bases of :func:`export_can`: wall clock (as ``candump -L``) or the robot's clock.
CAN_TIME_BASES = ("epoch", "robot")
#: :data:`core.messages.CAN_RECORD` as a numpy record (vectorized summaries).
CAN_DTYPE = np.dtype([("t", "<f8"), ("id", "<u4"), ("flags", "u1"), ("dlc", "u1"), ("pad", "V2"), ("data", "u1", (8,))])
assert CAN_DTYPE.itemsize == CAN_RECORD_SIZE
_NS = 1e9


def decode_can_batch(data: bytes, key: str | None = None) -> tuple[CanFrames, np.ndarray, list[CanFrame]]:
    """A recorded ``lowlevel/can`` payload as its batch, its records (:data:`CAN_DTYPE`) and frames.

    Raises :class:`WireError` for anything wrong with it (see the module docstring); a decoder
    failure of another kind (a deeply nested document) is reported as one too.
    """
    try:
        batch = decode(data, CanFrames, key=key)
        frames = batch.frames()
        raw = batch.raw()
    except WireError:
        raise
    except Exception as exc:  # the decoder on a hostile payload (RecursionError...): still a bad batch
        raise WireError(f"{key or 'lowlevel/can'}: cannot decode: {type(exc).__name__}: {exc}") from None
    return batch, np.frombuffer(raw, dtype=CAN_DTYPE), frames


@dataclass
class _CanRun:
    """Batches of one lowlevel process (``seq`` restarts at 1 with a new process)."""

    last_seq: int = 0
    counted: int = 0
    last_total: int = 0

    def lost_frames(self) -> int:
        return max(0, self.last_total - self.counted)


@dataclass
class CanSummary:
    """What ``archer log info`` gathers of one ``lowlevel/can`` channel."""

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
    bad_batches: int = 0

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
            "bad_batches": self.bad_batches,
        }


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
    acc = CanSummary()
    offset: float | None = 0.0 if time_base == "robot" else None
    decode_errors = 0
    first: float | None = None
    last: float | None = None
    try:
        out = create_private(dst, text=True)
    except OSError as exc:
        raise McapToolError(f"{dst}: cannot create: {exc.strerror or exc}") from None
    try:
        with out:
            writer = can.CanutilsLogWriter(out)
            for channel, msg in stream_messages(src, scan):
                if channel.topic != topic:
                    continue
                try:
                    batch, records, frames = decode_can_batch(msg.data, topic)
                except WireError:
                    decode_errors += 1
                    continue
                acc.add(batch, records)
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
