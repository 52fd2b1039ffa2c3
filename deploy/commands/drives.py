"""``archer drives``: check, apply and (``--store``) store the drive parameters archer needs (docs/deployment.md,
Calibration and drive set-up; the settings: :mod:`lowlevel.drive_setup`).

``--check`` only reads: each setting a drive does not hold, with expected and actual, exit status 1
when any. Without it the settings are written, then checked back (exit 1 if any still differs, e.g. a
read-only rated value). ``--store`` then writes 0x1010:1 "save" so the drives keep them over a power
cycle (only when the check back passed). Its own master of the bus (configs/canopen.toml; ``--set
canopen.KEY=VALUE``): refused while a lowlevel or a preflight is alive under the robot id.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from core import topics
from core.params import load_robot
from deploy import zenoh_session
from deploy.acl import COMMAND_ROLES
from deploy.commands.common import add_stand_tool_arguments
from deploy.stack_guard import ensure_robot_id_free

#: Processes this must not run next to (a second master on the bus).
CONFLICTS = ("lowlevel", "preflight")
#: s to wait for the mesh's liveliness replies (as ``archer preflight``).
GUARD_TIMEOUT_S = 2.0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("drives", help="check / apply / store the drives' PDO mapping and parameters")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--check", action="store_true", help="only read and report what differs")
    mode.add_argument("--store", action="store_true", help="apply, check back, then store (0x1010) in the drives")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    add_stand_tool_arguments(p, set_help="override canopen.*")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lowlevel.canopen_config import load_canopen_config
    from lowlevel.drive_setup import DriveSetupError, apply_drives, check_drives, drive_network, store_drives

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    robot = load_robot(args.limits)
    cfg = load_canopen_config(overrides=tuple(args.overrides))
    robot_id = topics.validate_robot_id(args.robot)
    applied = stored = False
    error = ""
    with zenoh_session.open_session(args.zenoh_config, role=COMMAND_ROLES["drives"]) as session:
        ensure_robot_id_free(session, robot_id, CONFLICTS, what="archer drives", timeout_s=GUARD_TIMEOUT_S)
        with drive_network(cfg) as remotes:
            try:
                if not args.check:
                    apply_drives(robot, cfg, remotes)
                    applied = True
                mismatches = check_drives(robot, cfg, remotes)
                if args.store and not mismatches:
                    store_drives(remotes)
                    stored = True
            except DriveSetupError as exc:
                error = str(exc)
                mismatches = check_drives(robot, cfg, remotes)
    passed = not mismatches and not error
    if args.json:
        out = {"passed": passed, "applied": applied, "stored": stored, "nodes": sorted(d.node for d in cfg.drives)}
        out |= {"mismatches": [m.as_dict() for m in mismatches], "error": error}
        print(json.dumps(out, ensure_ascii=False), flush=True)
    else:
        for m in mismatches:
            print(f"WRONG  {m}")
        if error:
            print(f"ERROR  {error}")
        what = "stored" if stored else "applied" if applied else "checked"
        print(f"drives {'OK' if passed else 'NOT OK'} ({what}, nodes {sorted(d.node for d in cfg.drives)})")
    if args.store and not stored:
        print("archer drives: not stored (fix what differs first)", file=sys.stderr)
    return 0 if passed else 1
