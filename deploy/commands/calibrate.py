"""``archer calibrate``: measure the robot at rest on its stand and write its calibration file (docs/deployment.md,
Calibration and drive set-up).

Its own CANopen master (configs/canopen.toml; ``--set canopen.KEY=VALUE``), like ``archer preflight``, so it
refuses to run while a lowlevel or a preflight is alive under the robot id
(:func:`deploy.stack_guard.ensure_robot_id_free`). It commissions the drives, keeps them disabled for
``--rest`` s and writes :func:`lowlevel.calibration.calibration_path` (``$ARCHER_CALIBRATION_DIR`` or
configs/calibration/, ``<robot>.toml``; ``--out`` another file): the IMU's gyro bias and mounting
alignment, the foot zero and the mocap bridge's body-to-torso offset (configs/mocap.toml, recorded).
Prints the file's text (``--json``: the values as one object). Exit status 0 written, 1 refused.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import msgspec

from core import topics
from core.params import load_robot
from deploy import zenoh_session
from deploy.acl import COMMAND_ROLES
from deploy.commands.common import add_stand_tool_arguments
from deploy.stack_guard import ensure_robot_id_free

#: Processes calibrate must not run next to (it would be a second master on the bus).
CONFLICTS = ("lowlevel", "preflight")
#: s to wait for the mesh's liveliness replies (as ``archer preflight``: a loaded computer answers late).
GUARD_TIMEOUT_S = 2.0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="measure IMU bias / alignment and the foot zero at rest; write the file")
    p.add_argument("--rest", type=float, default=3.0, metavar="S", help="seconds at rest to average (default 3)")
    p.add_argument("--out", default=None, metavar="FILE", help="write here (default: the robot's calibration file)")
    p.add_argument("--json", action="store_true", help="print the calibration as one JSON object")
    add_stand_tool_arguments(p, set_help="override canopen.* (configs/canopen.toml)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lowlevel.calibration import CalibrationError, calibration_path, calibration_toml, measure_at_rest
    from lowlevel.canopen_config import load_canopen_config
    from lowlevel.mocap_config import load_mocap_config

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if not 0.1 <= args.rest <= 600.0:
        print(f"archer calibrate: --rest {args.rest:g} s must be within 0.1..600", file=sys.stderr)
        return 1
    robot = load_robot(args.limits)
    cfg = load_canopen_config(overrides=tuple(args.overrides))
    robot_id = topics.validate_robot_id(args.robot)
    out = Path(args.out) if args.out else calibration_path(robot_id)
    offset = tuple(float(v) for v in load_mocap_config().frame.pivot_offset_torso_m)
    with zenoh_session.open_session(args.zenoh_config, role=COMMAND_ROLES["calibrate"]) as session:
        ensure_robot_id_free(session, robot_id, CONFLICTS, what="archer calibrate", timeout_s=GUARD_TIMEOUT_S)
        try:
            calibration = measure_at_rest(
                robot, cfg, robot_id=robot_id, rest_s=args.rest, mocap_body_to_torso_m=(offset[0], offset[1], offset[2])
            )
        except CalibrationError as exc:
            print(f"archer calibrate: {exc}", file=sys.stderr)
            return 1
    from lowlevel.calibration import write_calibration

    write_calibration(calibration, out)
    if args.json:
        print(json.dumps({"path": str(out), **msgspec.to_builtins(calibration)}), flush=True)
    else:
        print(f"# {out}\n{calibration_toml(calibration)}", end="", flush=True)
    return 0
