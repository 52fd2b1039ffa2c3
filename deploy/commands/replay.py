"""``archer replay FILE``: republish a recorded session into Zenoh under another robot id (default ``replay``).

``archer dashboard --robot replay`` then shows it, with a timeline (play /
pause, speed, scrub). Options: ``--speed S`` (default 1), ``--from T`` (s into
the session), ``--robot-id ID``, ``--loop``, ``--paused`` (start paused),
``--lossless`` (never drop or skip a message), ``--exit-at-end`` (quit when the
end is reached instead of waiting paused for a seek), ``--zenoh-config FILE``.

It refuses a robot id the file was recorded under, or one with active
processes (a lowlevel, a service): a replay publishes plans and setpoints.
Prints ``replaying FILE ...`` once publishing (a readiness line), runs until
SIGINT / SIGTERM (or the end with ``--exit-at-end``), then prints the counts.
See :mod:`deploy.replay`.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path
from types import FrameType

from deploy import zenoh_session

DEFAULT_REPLAY_ID = "replay"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="republish a recorded MCAP session under another robot id")
    p.add_argument("file", type=Path, help="the session .mcap (finished or not)")
    p.add_argument("--speed", type=float, default=1.0, help="playback rate, 0 < S <= 100 (default: 1 = real time)")
    p.add_argument("--from", dest="start", type=float, default=0.0, metavar="T", help="start T s into the session")
    p.add_argument(
        "--robot-id",
        default=DEFAULT_REPLAY_ID,
        help=f"robot id to publish under (default: {DEFAULT_REPLAY_ID}); never the recorded one",
    )
    p.add_argument("--loop", action="store_true", help="start over at the end")
    p.add_argument("--paused", action="store_true", help="start paused (play from the dashboard or cmd/replay)")
    p.add_argument(
        "--lossless", action="store_true", help="BLOCK congestion on every key and no skipping of late messages"
    )
    p.add_argument("--exit-at-end", action="store_true", help="quit at the end instead of waiting paused")
    p.add_argument("--endpoint", default=None, help="strict loopback Zenoh endpoint instead of the config (tests)")
    zenoh_session.add_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from deploy.replay import Replayer, ReplayOptions, check_replay_id
    from deploy.replay_session import SessionFile

    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    source = SessionFile.open(args.file)
    check_replay_id(source, args.robot_id)  # before touching Zenoh
    options = ReplayOptions(
        robot_id=args.robot_id,
        speed=args.speed,
        start=args.start,
        loop=args.loop,
        paused=args.paused,
        lossless=args.lossless,
    )
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with zenoh_session.open_session(args.zenoh_config, endpoint=args.endpoint, role="replay") as session:
            replayer = Replayer(session, source, options)
            replayer.start()
            try:
                state = "finished" if source.finished else f"UNFINISHED, up to its cut ({source.tail_error})"
                print(
                    f"replaying {source.path} ({state}; recorded as {', '.join(sorted(source.robot_ids))}, "
                    f"{source.duration:.3f} s, {source.message_count} messages) into archer/{replayer.robot_id}/** "
                    f"at x{options.speed:g} from {options.start:g} s",
                    flush=True,
                )
                while not stop.is_set():
                    if args.exit_at_end and replayer.ended.is_set():
                        break
                    stop.wait(0.1)
            finally:
                replayer.stop()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    c = replayer.counters
    for key in sorted(set(c.published) | set(c.skipped)):
        print(f"  {key}: {c.published.get(key, 0)} published, {c.skipped.get(key, 0)} skipped (late)")
    print(f"  total: {sum(c.published.values())} published, {c.loops} loops, {c.seeks} seeks", flush=True)
    return 0
