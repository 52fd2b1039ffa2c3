"""``archer record``: record everything on the wire about one robot into ``<sessions-dir>/<robot>-<UTC>.mcap``.

Runs until SIGINT or SIGTERM (or ``--duration`` s), then finishes the file
(summary and index) and prints one line per wire key with its counts and the totals
of what was lost (unrecorded, dropped, failed). Exits 1 if the recorder's writer thread
died (the file is finished with what it had; ``archer up`` sees the exit). Prints
``recording to PATH`` once the file is open (a readiness line for ``archer up``);
when the sessions directory cannot be written it says why, keeps running, reports
``recording=false`` on ``archer/<robot>/recorder/status`` and retries.
See :mod:`deploy.recorder`.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path
from types import FrameType

from core.topics import DEFAULT_ROBOT_ID, validate_robot_id
from deploy import zenoh_session
from deploy.errors import DeployError
from deploy.recorder import (
    DEFAULT_CHUNK_BYTES,
    DEFAULT_FLUSH_INTERVAL,
    DEFAULT_RETRY_PERIOD,
    Recorder,
    RecorderOptions,
)

#: Default directory of recorded sessions (relative to the working directory).
DEFAULT_SESSIONS_DIR = "sessions"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="record every topic of a robot into an MCAP session file")
    p.add_argument("--sessions-dir", default=DEFAULT_SESSIONS_DIR, help="where session files go (default: ./sessions)")
    p.add_argument("--robot", default=DEFAULT_ROBOT_ID, help=f"robot id (default: {DEFAULT_ROBOT_ID})")
    p.add_argument("--profile", default=None, help="profile name stored in the session metadata (sim, hil, hardware)")
    zenoh_session.add_arguments(p)
    p.add_argument(
        "--duration", type=float, default=None, help="stop after this many seconds (default: run until a signal)"
    )
    p.add_argument(
        "--chunk-kib", type=int, default=DEFAULT_CHUNK_BYTES // 1024, help="uncompressed chunk size, KiB (default: 32)"
    )
    p.add_argument(
        "--flush-interval",
        type=float,
        default=DEFAULT_FLUSH_INTERVAL,
        help=f"s between chunk closes + file flushes: the most a crash loses (default: {DEFAULT_FLUSH_INTERVAL})",
    )
    p.add_argument(
        "--retry-period",
        type=float,
        default=DEFAULT_RETRY_PERIOD,
        help=f"s between attempts to open a new file after a failure (default: {DEFAULT_RETRY_PERIOD:g})",
    )
    p.add_argument(
        "--session-stamp",
        default=None,
        metavar="YYYYmmddTHHMMSSZ",
        help="the session's UTC start stamp in file names (archer up passes its own: a restarted recorder "
        "writes the session's next part, <robot>-<stamp>-1.mcap); default: when each file opens",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config overrides in effect for this session (recorded in the metadata)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    robot = validate_robot_id(args.robot)
    if args.duration is not None and args.duration <= 0:
        raise DeployError(f"--duration must be > 0 s, got {args.duration!r}")
    if args.chunk_kib <= 0 or args.flush_interval <= 0 or args.retry_period <= 0:
        raise DeployError("--chunk-kib, --flush-interval and --retry-period must be > 0")
    config_path = zenoh_session.resolve_config_path(args.zenoh_config, role="monitor")
    options = RecorderOptions(
        robot_id=robot,
        sessions_dir=Path(args.sessions_dir),
        profile=args.profile,
        extra_config_files=(config_path,),
        overrides=tuple(args.overrides),
        chunk_bytes=args.chunk_kib * 1024,
        flush_interval=args.flush_interval,
        retry_period=args.retry_period,
        session_stamp=_stamp(args.session_stamp),
    )
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with zenoh_session.open_session(config_path) as session:
            recorder = Recorder(session, options)
            recorder.start()
            if recorder.recording:
                print(f"recording to {recorder.path}", flush=True)
            writer_alive = recorder.run_until(stop, args.duration)
            summary = recorder.finish()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    for path in summary.files:
        print(f"wrote {path}")
    for key, c in summary.topics.items():
        failed = f", {c.failed} failed" if c.failed else ""
        print(f"  {key}: {c.received} received, {c.written} written, {c.decode_errors} failed to decode{failed}")
    print(
        f"  total: {summary.written} messages written (incl. derived), {summary.unrecorded} unrecorded, "
        f"{summary.dropped} dropped, {summary.failed} failed",
        flush=True,
    )
    for error in summary.errors:
        print(f"  error: {error}", file=sys.stderr)
    return 0 if writer_alive else 1


def _stamp(text: str | None) -> str | None:
    """``--session-stamp`` checked against :data:`deploy.session_file.STAMP_FORMAT`."""
    from datetime import datetime

    from deploy.session_file import STAMP_FORMAT

    if text is None:
        return None
    try:
        datetime.strptime(text, STAMP_FORMAT)
    except ValueError:
        raise DeployError(f"--session-stamp {text!r}: expected UTC YYYYmmddTHHMMSSZ, e.g. 20261224T031727Z") from None
    return text
