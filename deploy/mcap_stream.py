"""Reading a session MCAP front to back, also when its writer was killed (shared by ``archer log`` tools).

mcap's non-seeking record stream (:class:`mcap.stream_reader.StreamReader`, what
``NonSeekingReader`` iterates with ``log_time_order=False``): a file whose writer was killed
has no summary or footer, so the seeking reader (``make_reader``) cannot open it, but every
complete chunk before the cut is still readable. Reading stops at the first record that is
truncated or corrupt (:attr:`Scan.tail_error`); everything before it is used.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Generator, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import zstandard
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from deploy.errors import McapToolError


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


def stream_messages(path: Path | str, scan: Scan | None = None) -> Generator[tuple[Channel, Message]]:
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
