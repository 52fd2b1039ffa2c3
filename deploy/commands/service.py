"""``archer service``: the long-running MPC service on Zenoh."""

from __future__ import annotations

import argparse
import logging
import signal
from typing import Any

from core import topics
from core.params import LIMITS_PROFILES
from deploy import zenoh_session


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("service", help="run the MPC service (state + setpoint in, plan + stats out)")
    p.add_argument("--limits", choices=LIMITS_PROFILES, default="sim", help="robot.toml limits profile")
    p.add_argument("--robot", default=topics.DEFAULT_ROBOT_ID, help="robot id (key prefix archer/<id>/)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override mpc.toml (e.g. weights.position=12); service.toml keys with a service. prefix",
    )
    zenoh_session.add_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from core.params import load_robot
    from service.config import load_mpc_config
    from service.node import ServiceNode
    from service.settings import load_service_settings

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.duration is not None and not args.duration > 0:
        raise SystemExit("archer service: --duration must be > 0 s")
    service_overrides = tuple(o.removeprefix("service.") for o in args.overrides if o.startswith("service."))
    mpc_overrides = tuple(o for o in args.overrides if not o.startswith("service."))
    robot = load_robot(args.limits)
    config = load_mpc_config(overrides=mpc_overrides)
    settings = load_service_settings(overrides=service_overrides)
    with zenoh_session.open_session(args.zenoh_config) as session:
        node = ServiceNode(robot, config, settings, session, robot_id=args.robot)

        def handler(signum: int, frame: Any) -> None:
            node.stop()

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)
        print(f"service: MPC N={config.horizon} at {config.rate_hz:.0f} Hz for robot {args.robot}", flush=True)
        try:
            node.run(args.duration)
        finally:
            node.close()
    return 0
