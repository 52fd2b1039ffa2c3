"""Arguments every long-running ``archer`` process takes (service, lowlevel, ...)."""

from __future__ import annotations

import argparse
import math

from core import topics
from core.params import LIMITS_PROFILES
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


def add_process_arguments(p: argparse.ArgumentParser, *, set_help: str, duration_help: str) -> None:
    """``--limits``, ``--robot``, ``--duration``, ``--set KEY=VALUE`` (repeatable) and ``--zenoh-config``."""
    p.add_argument("--limits", choices=LIMITS_PROFILES, default="sim", help="robot.toml limits profile")
    p.add_argument("--robot", default=topics.DEFAULT_ROBOT_ID, help="robot id (key prefix archer/<id>/)")
    p.add_argument("--duration", type=positive_seconds, default=None, help=duration_help)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    zenoh_session.add_arguments(p)
