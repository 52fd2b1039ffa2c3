"""Arguments every long-running ``archer`` process takes (service, lowlevel, ...)."""

from __future__ import annotations

import argparse
import math

from core import topics
from core.params import LIMITS_PROFILES, Robot
from deploy import zenoh_session


def positive_seconds(text: str) -> float:
    """argparse type: a finite duration > 0 s."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite duration > 0 s")
    return value


def positive_count(text: str) -> int:
    """argparse type: a whole number ≥ 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be at least 1")
    return value


def add_stand_tool_arguments(p: argparse.ArgumentParser, *, set_help: str) -> None:
    """``--robot``, ``--limits`` (default ``hardware``: these tools talk to the drives), ``--set KEY=VALUE``
    (repeatable) and ``--zenoh-config``: the options of the tools a lab runs with the robot on its stand
    (``archer preflight``, ``calibrate``, ``drives``)."""
    p.add_argument("--robot", default=topics.DEFAULT_ROBOT_ID, help="robot id (key prefix archer/<id>/)")
    p.add_argument(
        "--limits", choices=LIMITS_PROFILES, default="hardware", help="robot.toml limits profile (default: hardware)"
    )
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    zenoh_session.add_arguments(p)


def add_process_arguments(p: argparse.ArgumentParser, *, set_help: str, duration_help: str, limits_help: str) -> None:
    """``--limits`` (no default here: each command says what its absence means), ``--robot``,
    ``--duration``, ``--set KEY=VALUE`` (repeatable) and ``--zenoh-config``."""
    p.add_argument("--limits", choices=LIMITS_PROFILES, default=None, help=limits_help)
    p.add_argument("--robot", default=topics.DEFAULT_ROBOT_ID, help="robot id (key prefix archer/<id>/)")
    p.add_argument("--duration", type=positive_seconds, default=None, help=duration_help)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    zenoh_session.add_arguments(p)


def describe_limits(robot: Robot) -> str:
    """One line of the limits ``robot`` runs with (the banners of ``archer up`` and its processes)."""
    lim = robot.limits
    return (
        f"limits {robot.profile}: wheel torque {lim.wheel_torque_max:g} N·m, "
        f"wheel speed {lim.wheel_speed_max:g} rad/s, "
        f"spring {lim.spring_stiffness:g} N/m, foot force {robot.foot.cable_force_max:.0f} N "
        f"({robot.foot.motor_torque_max:g} N·m motor)"
    )
