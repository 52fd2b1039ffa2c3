"""``archer lowlevel --backend twin|canopen``: the real-time loop as a Zenoh process.

It refuses to start (before the backend starts) when a lowlevel or a replay is already alive
under its robot id (:mod:`deploy.stack_guard`).
"""

from __future__ import annotations

import argparse
import logging

from core.params import load_robot
from deploy import zenoh_session
from deploy.commands.common import add_process_arguments
from deploy.stack_guard import RobotIdInUseError, ensure_robot_id_free


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("lowlevel", help="run the lowlevel loop (estimator, PD + feed-forward, safety)")
    p.add_argument("--backend", default="twin", help="twin (in-process MuJoCo) or canopen (default: twin)")
    p.add_argument("--autostart", action="store_true", help="arm at start (sim/hil profiles)")
    p.add_argument("--auto-resume", action="store_true", help="a fresh plan takes SAFE back to RUNNING")
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="no real-time pacing (twin: one physics step per cycle; canopen: the plant's lockstep)",
    )
    p.add_argument("--seed", type=int, default=0, help="twin sensor-noise seed")
    add_process_arguments(
        p,
        set_help="override lowlevel.toml (canopen.* keys: configs/canopen.toml)",
        duration_help="stop after this many seconds of robot time",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lowlevel.backends import open_backend
    from lowlevel.config import load_lowlevel_config
    from lowlevel.loop import LowlevelLoop
    from lowlevel.node import LowlevelNode, install_signal_handlers
    from lowlevel.supervisor import SupervisorConfig

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    robot = load_robot(args.limits)
    canopen_overrides = tuple(o for o in args.overrides if o.startswith("canopen."))
    config = load_lowlevel_config(overrides=tuple(o for o in args.overrides if not o.startswith("canopen.")))
    options: dict[str, object] = {}
    if args.backend == "twin":
        options = {"seed": args.seed, "realtime": not args.lockstep}
    elif args.backend == "canopen":
        options = {
            "lockstep": args.lockstep,
            "zenoh_config": args.zenoh_config,
            "robot_id": args.robot,
            "overrides": canopen_overrides,
        }
    backend = open_backend(args.backend, robot, **options)
    loop = LowlevelLoop(
        robot,
        config,
        backend,
        supervisor_config=SupervisorConfig.from_lowlevel(config, auto_resume=args.auto_resume),
        autostart=args.autostart,
    )
    with zenoh_session.open_session(args.zenoh_config) as session:
        try:  # before this process's token and before the backend starts (node.run commissions the drives)
            ensure_robot_id_free(session, args.robot, ("lowlevel",))
        except RobotIdInUseError:
            backend.close()  # the canopen backend's mocap session
            raise
        node = LowlevelNode(loop, session, robot_id=args.robot)
        install_signal_handlers(node)
        print(f"lowlevel: backend {backend.name}, robot {args.robot}, {config.rate_hz:.0f} Hz", flush=True)
        try:
            node.run(args.duration)
        finally:
            node.close()
    return 0
