"""``archer hil``: the simulated motor bus (socketcand drives, VN-100 pty, mocap) fed by the twin."""

from __future__ import annotations

import argparse
import logging
import signal
from typing import TYPE_CHECKING, Any

from core import topics
from core.params import LIMITS_PROFILES
from deploy import zenoh_session
from deploy.commands.common import describe_limits

if TYPE_CHECKING:
    from hil.config import HilConfig


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("hil", help="run the simulated motor bus: CiA 402 drives, VN-100 and mocap fed by the twin")
    p.add_argument("--port", type=int, default=None, help="socketcand TCP port (default: configs/hil.toml, 29536)")
    p.add_argument("--robot", default=topics.DEFAULT_ROBOT_ID, help="robot id (key prefix archer/<id>/)")
    p.add_argument("--lockstep", action="store_true", help="advance the physics one period per SYNC (tests)")
    p.add_argument("--imu-link", default=None, metavar="PATH", help="symlink to the VN-100 pty (default: hil.toml)")
    p.add_argument("--seed", type=int, default=None, help="sensor-noise and fault seed (default: hil.toml)")
    p.add_argument(
        "--limits",
        choices=LIMITS_PROFILES,
        default=None,
        help="robot.toml limits profile of the simulated robot and its drives (default: hil.toml's, hardware)",
    )
    p.add_argument("--faults", default=None, metavar="FILE", help="TOML with [[faults]] (at = s after release)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--stats-file", default=None, metavar="FILE", help="rewrite a JSON stats object every second")
    p.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override hil.toml"
    )
    zenoh_session.add_arguments(p)
    p.set_defaults(func=run)


def hil_config(args: argparse.Namespace) -> HilConfig:
    """configs/hil.toml with ``--set`` and ``--limits`` (which wins) applied."""
    from hil.config import load_hil_config

    limits = () if args.limits is None else (f'hil.limits="{args.limits}"',)
    return load_hil_config(overrides=(*args.overrides, *limits))


def run(args: argparse.Namespace) -> int:
    from core.params import load_robot
    from hil.faults import load_fault_schedule
    from hil.process import HilProcess

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.duration is not None and not args.duration > 0:
        raise SystemExit("archer hil: --duration must be > 0 s")
    if args.port is not None and not 0 <= args.port <= 65535:
        raise SystemExit(f"archer hil: --port {args.port} outside 0..65535")
    config = hil_config(args)
    robot = load_robot(config.limits)
    schedule = load_fault_schedule(args.faults) if args.faults else ()
    with zenoh_session.open_session(args.zenoh_config, role="hil") as session:
        process = HilProcess(
            robot,
            config,
            session,
            robot_id=args.robot,
            lockstep=args.lockstep,
            port=args.port,
            imu_link=args.imu_link,
            seed=args.seed,
            schedule=schedule,
            stats_file=args.stats_file,
        )

        def handler(signum: int, frame: Any) -> None:
            process.stop()

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)
        try:
            process.start()
            print(f"{process.announce()}; {describe_limits(robot)}", flush=True)
            process.run(args.duration)
        finally:
            process.close()
            print(f"hil: stopped {process.stats()}", flush=True)
    return 0
