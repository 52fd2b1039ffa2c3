"""``archer status``: one screen of who is alive and how the wire is doing (:mod:`deploy.status`).

Exit codes: 0 when something answered, 1 when no archer process is alive on the
endpoint (the message says how to start one), 2 on a configuration error.
"""

from __future__ import annotations

import argparse
import json
import sys

from core import topics
from deploy import zenoh_session
from deploy.status import DEFAULT_WINDOW_S

#: Exit code when nothing answered.
EXIT_NOTHING_ALIVE = 1


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("status", help="who is alive, supervisor state, rates and latencies (measured over ~2 s)")
    p.add_argument("--robot", default=topics.DEFAULT_ROBOT_ID, metavar="ID", help="robot id (key prefix archer/<id>/)")
    p.add_argument("--json", action="store_true", help="print one JSON object (one per window with --watch)")
    p.add_argument("--watch", action="store_true", help="measure again and again until Ctrl-C")
    p.add_argument(
        "--window",
        type=float,
        default=DEFAULT_WINDOW_S,
        metavar="S",
        help=f"measurement window (default {DEFAULT_WINDOW_S:g} s)",
    )
    p.add_argument(
        "--discover", type=float, default=1.5, metavar="S", help="how long to wait for any process (default 1.5 s)"
    )
    zenoh_session.add_arguments(p)
    p.set_defaults(func=run)


def endpoint_text(config_file: str | None) -> str:
    """The endpoints a config listens on / connects to, for messages."""
    import zenoh

    from deploy.errors import ZenohSessionError

    path = zenoh_session.resolve_config_path(config_file, role="monitor")
    try:
        config = zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise ZenohSessionError(f"Zenoh config {path}: invalid: {exc}") from None
    found: list[str] = []
    for key in ("connect/endpoints", "listen/endpoints"):
        value = json.loads(config.get_json(key))
        if isinstance(value, dict):
            value = value.get("peer", [])
        found += [e for e in value if isinstance(e, str) and e not in found]
    return ", ".join(found) or str(path)


def run(args: argparse.Namespace) -> int:
    from deploy.status import StatusMonitor, format_report, nothing_alive_message

    for name in ("window", "discover"):
        value = getattr(args, name)
        if not 0.0 < value <= 600.0:
            raise SystemExit(f"archer status: --{name} must be within (0, 600] s, got {value}")
    robot_id = topics.validate_robot_id(args.robot)
    endpoint = endpoint_text(args.zenoh_config)
    with zenoh_session.open_session(args.zenoh_config, role="monitor") as session:
        monitor = StatusMonitor(session, robot_id, endpoint)
        try:
            if not monitor.wait_for_anything(args.discover):
                if args.json:
                    sys.stdout.write(json.dumps(monitor.snapshot().to_json()) + "\n")
                print(nothing_alive_message(endpoint), file=sys.stderr)
                return EXIT_NOTHING_ALIVE
            clear = args.watch and not args.json and sys.stdout.isatty()
            while True:
                report = monitor.measure(args.window)
                if args.json:
                    sys.stdout.write(json.dumps(report.to_json()) + "\n")
                else:
                    sys.stdout.write(("\x1b[H\x1b[2J" if clear else "") + format_report(report) + "\n")
                sys.stdout.flush()
                if not args.watch:
                    return 0 if report.anything_alive else EXIT_NOTHING_ALIVE
        finally:
            monitor.close()
