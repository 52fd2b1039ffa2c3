"""``archer service``: the long-running MPC service on Zenoh.

It refuses to start when a service or a replay is already alive under its robot id
(:mod:`deploy.stack_guard`).

``--limits`` is required: the MPC must plan with the limits (wheel torque, spring) of the lowlevel it
serves, and a service alone cannot know them (``archer up`` passes its profile's to every process).
"""

from __future__ import annotations

import argparse
import logging
import signal
from typing import Any

from deploy import zenoh_session
from deploy.commands.common import add_process_arguments, describe_limits
from deploy.errors import DeployError
from deploy.stack_guard import ensure_robot_id_free


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("service", help="run the MPC service (state + setpoint in, plan + stats out)")
    add_process_arguments(
        p,
        set_help="override mpc.toml (e.g. weights.position=12); service.toml keys with a service. prefix",
        duration_help="stop after this many seconds",
        limits_help="robot.toml limits profile the MPC plans with: those of the lowlevel it serves (required)",
    )
    p.add_argument(
        "--qp-dir",
        default=None,
        metavar="DIR",
        help="where QPs that do not solve are saved (default: $ARCHER_QP_DIR, else ./sessions/qp; archer log qp)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from core.params import load_robot
    from service.config import load_mpc_config
    from service.node import ServiceNode
    from service.qp_archive import QpArchive, qp_dir
    from service.settings import load_service_settings

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.limits is None:
        raise DeployError(
            "give --limits sim|hardware: the MPC must plan with the limits of the lowlevel it serves "
            "(archer up passes its profile's: sim → sim, hil and hardware → hardware)"
        )
    service_overrides = tuple(o.removeprefix("service.") for o in args.overrides if o.startswith("service."))
    mpc_overrides = tuple(o for o in args.overrides if not o.startswith("service."))
    robot = load_robot(args.limits)
    config = load_mpc_config(overrides=mpc_overrides)
    settings = load_service_settings(overrides=service_overrides)
    with zenoh_session.open_session(args.zenoh_config, role="service") as session:
        ensure_robot_id_free(session, args.robot, ("service",))  # before this process's own token
        archive = QpArchive(qp_dir(args.qp_dir))
        node = ServiceNode(robot, config, settings, session, robot_id=args.robot, qp_archive=archive)

        def handler(signum: int, frame: Any) -> None:
            node.stop()

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)
        print(
            f"service: MPC N={config.horizon} at {config.rate_hz:g} Hz for robot {args.robot}; "
            f"{describe_limits(robot)}",
            flush=True,
        )
        try:
            node.run(args.duration)
        finally:
            node.close()
    return 0
