"""``archer model urdf|mjcf``: print the robot models generated from configs/robot.toml."""

from __future__ import annotations

import argparse
import sys

from core import modelgen
from core.params import LIMITS_PROFILES, load_robot


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("model", help="print the generated URDF or MJCF")
    p.add_argument("format", choices=("urdf", "mjcf"), help="which model to print")
    p.add_argument("--limits", choices=LIMITS_PROFILES, default="sim", help="limits profile (default: sim)")
    p.add_argument("--robot-config", default=None, help="robot TOML (default: configs/robot.toml)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a robot.toml value, e.g. --set torso.mass=4.8",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    robot = load_robot(args.limits, args.robot_config, overrides=tuple(args.overrides))
    text = modelgen.urdf(robot) if args.format == "urdf" else modelgen.mjcf(robot)
    sys.stdout.write(text)
    return 0
