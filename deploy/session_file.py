"""One MCAP session file being written: created private, never left behind as a stub.

:meth:`SessionFile.create` makes the sessions directory (0700 where it creates it), a new
``<robot>-<UTC YYYYmmddTHHMMSSZ>[-n].mcap`` (0600, whatever the umask: :mod:`deploy.private_files`),
and writes the header, every schema and channel and the ``archer.session`` metadata; if any of
that fails (a full disk) the file is removed and :class:`SessionFileError` says why.
:meth:`SessionFile.close` finishes it (summary, index, fsync) or just closes it; a file that
was not finished is read back (up to its first message): without one readable message it is
removed, with one it is kept for ``archer log recover``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
from collections.abc import Callable, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import IO

from mcap.writer import CompressionType, Writer

from deploy.errors import McapToolError, RecorderError
from deploy.mcap_stream import stream_messages
from deploy.private_files import create_private, make_private_dirs
from deploy.recorder_channels import ChannelSpec
from deploy.session_metadata import SESSION_END_METADATA, SESSION_METADATA, software_version

_LOG = logging.getLogger(__name__)


class SessionFileError(RecorderError):
    """A session file could not be created (the message names the path and the OS error)."""


#: A session stamp: the UTC time a session started, ``YYYYmmddTHHMMSSZ``.
STAMP_FORMAT = "%Y%m%dT%H%M%SZ"


def new_stamp() -> str:
    """The session stamp of now (:data:`STAMP_FORMAT`)."""
    return datetime.now(UTC).strftime(STAMP_FORMAT)


def new_path(sessions_dir: Path, robot_id: str, stamp: str | None = None) -> Path:
    """``<sessions_dir>/<robot_id>-<stamp>.mcap`` (``stamp`` default: :func:`new_stamp`), with ``-1``, ``-2``...
    when that exists: the next part of the same session (a restarted recorder given the session's stamp)."""
    stamp = new_stamp() if stamp is None else stamp
    base = sessions_dir / f"{robot_id}-{stamp}"
    path = base.with_suffix(".mcap")
    n = 1
    while path.exists():
        path = Path(f"{base}-{n}.mcap")
        n += 1
    return path


class SessionFile:
    """An MCAP file being written: its ``path``, channel ids (``ids`` by wire spec index, ``derived`` by name).

    ``sequences`` the per-channel counters of messages without their own ``seq``;
    ``removed`` :meth:`close` removed it (a stub).
    """

    def __init__(self, path: Path, stream: IO[bytes], writer: Writer, ids: list[int], derived: dict[str, int]):
        self.path = path
        self.ids = ids
        self.derived = derived
        self.sequences: dict[int, int] = {}
        self.removed = False
        self._stream = stream
        self._writer = writer

    @classmethod
    def create(
        cls,
        sessions_dir: Path,
        robot_id: str,
        channels: Sequence[ChannelSpec],
        derived: Mapping[str, ChannelSpec],
        metadata: Callable[[], dict[str, str]],
        *,
        chunk_bytes: int,
        stamp: str | None = None,
    ) -> SessionFile:
        """Create and start a new session file (see the module docstring); raises :class:`SessionFileError`."""
        stream: IO[bytes] | None = None
        path: Path | None = None
        try:
            make_private_dirs(sessions_dir)
            path = new_path(sessions_dir, robot_id, stamp)
            stream = create_private(path)
            writer = Writer(stream, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
            writer.start(profile="", library=f"archer-recorder {software_version()}")
            ids = [_register(writer, spec) for spec in channels]
            derived_ids = {name: _register(writer, spec) for name, spec in derived.items()}
            writer.add_metadata(SESSION_METADATA, metadata())
            writer.flush()
        except Exception as exc:
            if stream is not None:
                with contextlib.suppress(OSError):
                    stream.close()
            if path is not None and stream is not None:
                remove_stub(path)
            if isinstance(exc, OSError):
                raise SessionFileError(
                    f"cannot record into {exc.filename or path or sessions_dir}: {exc.strerror or exc}"
                ) from None
            raise SessionFileError(f"cannot record into {path or sessions_dir}: {type(exc).__name__}: {exc}") from None
        return cls(path, stream, writer, ids, derived_ids)

    def add(self, channel_id: int, payload: bytes, log_ns: int, publish_ns: int, sequence: int) -> None:
        """Add one message (raises what the writer raises: :class:`OSError` on a full disk)."""
        self._writer.add_message(channel_id, log_time=log_ns, data=payload, publish_time=publish_ns, sequence=sequence)

    def flush(self) -> None:
        """Close the chunk in progress and flush the file (raises what the writer raises)."""
        self._writer.flush()

    def close(self, end_metadata: dict[str, str] | None) -> str:
        """Finish the file with ``end_metadata`` (None: just close it); "" or why finishing failed.

        A file left unfinished without a single readable message is removed.
        """
        error = ""
        finished = False
        try:
            if end_metadata is not None:
                self._writer.add_metadata(SESSION_END_METADATA, end_metadata)
                self._writer.finish()
                self._stream.flush()
                os.fsync(self._stream.fileno())
                finished = True
        except OSError as exc:
            error = f"cannot finish {self.path}: {exc}"
            _LOG.error("recorder: %s (recover it with `archer log recover`)", error)
        finally:
            with contextlib.suppress(OSError):
                self._stream.close()
        if not finished and not holds_a_message(self.path):
            remove_stub(self.path)
            self.removed = True
        return error


def holds_a_message(path: Path) -> bool:
    """``path`` is an MCAP with at least one readable message (read up to the first one only)."""
    messages = stream_messages(path)
    try:
        return next(messages, None) is not None
    except McapToolError:
        return False
    finally:
        messages.close()


def remove_stub(path: Path) -> None:
    """Remove a session file that holds no message (it could not be written): no stub stays behind."""
    try:
        path.unlink(missing_ok=True)
    except OSError as exc:
        _LOG.error("recorder: cannot remove the unwritten file %s: %s", path, exc)
    else:
        _LOG.info("recorder: removed %s (not one message of it could be written)", path)


def _register(writer: Writer, spec: ChannelSpec) -> int:
    schema_id = writer.register_schema(spec.schema_name, "jsonschema", json.dumps(spec.schema).encode())
    return writer.register_channel(spec.topic, "json", schema_id, dict(spec.metadata))
