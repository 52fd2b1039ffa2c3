"""``archer mocap``: the motion-capture bridge (``motioncapture`` → ``mocap``), or ``--check`` its alignment.

The bridge and its checks: :mod:`lowlevel.mocap_process`, :mod:`lowlevel.mocap_bridge`; its config
``configs/mocap.toml``; setting up a lab's system: docs/deployment.md, "Motion capture".
``--check`` exits 0 when the body was seen at the expected rate and its orientation agrees with the
IMU (or could not be compared: it says so; ``--require-imu`` makes that a failure), else 1.
"""

from __future__ import annotations

import argparse
import logging
import signal
from typing import TYPE_CHECKING, Any

import msgspec

from core import topics
from deploy import zenoh_session
from deploy.acl import COMMAND_ROLES
from deploy.commands.common import positive_seconds

if TYPE_CHECKING:
    from lowlevel.mocap_config import MocapBridgeConfig


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("mocap", help="run the motion-capture bridge (motioncapture → mocap), or --check its alignment")
    p.add_argument("--system", default=None, help="motioncapture type: mock, optitrack, vicon, ... (mocap.toml)")
    p.add_argument("--host", default=None, help="the system's server (default: mocap.toml hostname)")
    p.add_argument("--rigid-body", default=None, help="the rigid body's name (default: mocap.toml)")
    p.add_argument("--config", default=None, metavar="FILE", help="mocap config (default: configs/mocap.toml)")
    p.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override mocap.toml"
    )
    p.add_argument("--robot", default=topics.DEFAULT_ROBOT_ID, help="robot id (key prefix archer/<id>/)")
    p.add_argument("--duration", type=positive_seconds, default=None, help="stop after this many seconds")
    p.add_argument(
        "--check",
        action="store_true",
        help="print the body's pose in archer's frame, rate, latency, IMU agreement; exit 0/1",
    )
    p.add_argument("--check-seconds", type=positive_seconds, default=3.0, help="how long --check watches (s)")
    p.add_argument("--require-imu", action="store_true", help="--check fails without a lowlevel state to compare")
    zenoh_session.add_arguments(p)
    p.set_defaults(func=run)


def with_calibrated_offset(config: MocapBridgeConfig, robot_id: str) -> MocapBridgeConfig:
    """``config`` with the robot's calibration file's body-to-torso offset (``archer calibrate``,
    ``mocap_body_to_torso_m``) when it has one: the per-robot file decides, as for the IMU and the foot."""
    from lowlevel.calibration import load_calibration

    offset = load_calibration(robot_id=robot_id).mocap_body_to_torso_m
    if offset is None:
        return config
    return msgspec.structs.replace(config, frame=msgspec.structs.replace(config.frame, pivot_offset_torso_m=offset))


def run(args: argparse.Namespace) -> int:
    from core.params import load_robot
    from lowlevel.mocap_config import load_mocap_config
    from lowlevel.mocap_process import MocapBridge, run_check

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    overrides = list(args.overrides)
    for key, value in (("system", args.system), ("hostname", args.host), ("rigid_body", args.rigid_body)):
        if value is not None:
            overrides.append(f'mocap.{key}="{value}"')
    config = with_calibrated_offset(load_mocap_config(args.config, overrides=overrides), args.robot)
    marker = load_robot("hardware").sensors.mocap_marker_offset
    with zenoh_session.open_session(args.zenoh_config, role=COMMAND_ROLES["mocap"]) as session:
        if args.check:
            report = run_check(
                config, marker, session, seconds=args.check_seconds, robot_id=args.robot, require_imu=args.require_imu
            )
            print(report.text(), flush=True)
            return 0 if report.passed else 1
        bridge = MocapBridge(config, marker, session, robot_id=args.robot)

        def handler(signum: int, frame: Any) -> None:
            bridge.stop()

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)
        try:
            bridge.start()
            print(bridge.announce(), flush=True)
            bridge.run(args.duration)
        finally:
            bridge.close()
            status = bridge.status()
            print(f"mocap: stopped; frames {status.frames}, published {status.published}, dropped {status.dropped}")
    return 0
