"""What the canopen master commissions as each drive's max torque 0x6072, and what it refuses.

The robot's limits profile (``configs/robot.toml``) decides the torque a drive may give: a wheel
drive the profile's ``wheel_torque_max`` τ_w (N·m at the wheel motor), the foot drive the foot
motor's ``motor_torque_max`` τ_f (N·m at the motor, a cable pull of τ_f · gear / pulley radius N).
0x6072 is that torque in ‰ of the drive's rated torque 0x6076 (mN·m): ``round(τ · 1e6 / rated)``.

Two refusals, both raising :class:`~lowlevel.errors.LowlevelError` before a drive is enabled:

- the ``sim`` limits profile (15 N·m wheels, the paper's simulation) on real drives, unless the
  caller opts in (``allow_sim_limits``: ``archer lowlevel --allow-sim-limits``), logged as a warning;
- a torque above ``rated · peak_torque_ratio`` (``configs/canopen.toml``): more than the drive's
  peak current can give. With the ``sim`` opt-in this is a warning too (the rehearsal asked for it).
"""

from __future__ import annotations

import logging

from core.params import Robot
from lowlevel.canopen_config import DriveEntry
from lowlevel.errors import LowlevelError

_LOG = logging.getLogger("archer.lowlevel.canopen")

#: The limits profile the canopen backend runs without an opt-in.
HARDWARE_LIMITS = "hardware"
#: The command-line opt-in that lets the canopen backend run another limits profile.
ALLOW_SIM_LIMITS_FLAG = "--allow-sim-limits"


def check_limits_profile(robot: Robot, *, allow_sim_limits: bool) -> None:
    """Refuse a limits profile other than ``hardware`` on the drives unless ``allow_sim_limits``."""
    if robot.profile == HARDWARE_LIMITS:
        return
    limits = robot.limits
    what = (
        f"the {robot.profile!r} limits profile (wheel torque {limits.wheel_torque_max:g} N·m, wheel speed "
        f"{limits.wheel_speed_max:g} rad/s, spring {limits.spring_stiffness:g} N/m)"
    )
    if not allow_sim_limits:
        raise LowlevelError(
            f"canopen: refusing to drive real motors with {what}: the drives would be commissioned for a "
            f"robot that does not exist. Run with --limits {HARDWARE_LIMITS} (the default for --backend canopen), "
            f"or, for a HIL rehearsal of the simulation's limits only, pass {ALLOW_SIM_LIMITS_FLAG}"
        )
    _LOG.warning(
        "canopen: running the drives with %s (%s): NOT the robot's hardware limits; HIL rehearsal only",
        what,
        ALLOW_SIM_LIMITS_FLAG,
    )


def max_torque_nm(robot: Robot, entry: DriveEntry) -> float:
    """The torque (N·m at the drive's motor) the limits give ``entry``'s drive."""
    return robot.limits.wheel_torque_max if entry.kind == "wheel" else robot.foot.motor_torque_max


def max_torque_permille(robot: Robot, entry: DriveEntry, rated_torque_mnm: int) -> int:
    """0x6072 (‰ of ``rated_torque_mnm``, u16) for ``entry``'s drive under ``robot``'s limits."""
    return min(0xFFFF, round(max_torque_nm(robot, entry) * 1e6 / rated_torque_mnm))


def check_torque_rating(
    robot: Robot, entry: DriveEntry, rated_torque_mnm: int, peak_torque_ratio: float, *, allow_sim_limits: bool
) -> None:
    """Refuse a max torque above ``rated_torque_mnm · peak_torque_ratio`` (warn only for opted-in sim limits)."""
    asked_nm = max_torque_nm(robot, entry)
    allowed_nm = rated_torque_mnm * 1e-3 * peak_torque_ratio
    if asked_nm <= allowed_nm * (1.0 + 1e-9):
        return
    if entry.kind == "wheel":
        drive = f"drive node {entry.node} (wheel {entry.wheel})"
        asked = f"wheel torque {asked_nm:g} N·m ({robot.profile} limits, configs/robot.toml wheel_torque_max)"
        fix = f"lower [limits.{robot.profile}] wheel_torque_max in configs/robot.toml to at most {allowed_nm:.4g} N·m"
    else:
        drive = f"drive node {entry.node} (foot)"
        asked = f"foot force {robot.foot.cable_force_max:g} N ({asked_nm:g} N·m at the motor, foot.motor_torque_max)"
        fix = f"lower foot.motor_torque_max in configs/robot.toml to at most {allowed_nm:.4g} N·m"
    message = (
        f"canopen: {drive}: the limits ask {asked}, above what the drive allows: rated torque 0x6076 "
        f"{rated_torque_mnm} mN·m × canopen.peak_torque_ratio {peak_torque_ratio:g} = {allowed_nm:.4g} N·m. "
        f"Fix: {fix}, or, only if this drive's peak current really is higher, raise peak_torque_ratio "
        "in configs/canopen.toml"
    )
    if allow_sim_limits and robot.profile != HARDWARE_LIMITS:
        _LOG.warning("%s (allowed by %s)", message, ALLOW_SIM_LIMITS_FLAG)
        return
    raise LowlevelError(message)
