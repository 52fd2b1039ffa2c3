"""``archer preflight``: check the robot on its stand as a whole before arming (docs/deployment.md, Preflight).

Its own CANopen master (configs/canopen.toml; ``--set canopen.KEY=VALUE``) on the bus, the VN-100
and the ``mocap`` topic, so it refuses to run while a lowlevel (or another preflight, or a replay)
is alive under the robot id (:func:`deploy.stack_guard.ensure_robot_id_free`) and holds
``alive/preflight`` while it runs. The bounds: configs/preflight.toml (``--config``, ``--set
preflight.KEY=VALUE``). The result (:class:`core.messages.Preflight`) is published once on
``archer/<robot>/preflight`` (the recorder keeps it; ``archer log report`` shows it), written as the
marker a ``--require-preflight`` lowlevel checks (:mod:`lowlevel.preflight.marker`) and printed:
one line per check, or with ``--json`` one object ``{"passed", "checks": [{"name", "passed",
"value", "expected", "hint", "skipped"}], ...}``. Exit status 0 passed, 1 failed.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time

import msgspec

from core import messages, topics
from core.params import load_robot
from deploy import zenoh_session
from deploy.acl import COMMAND_ROLES
from deploy.commands.common import add_stand_tool_arguments
from deploy.stack_guard import ensure_robot_id_free

#: Processes a preflight must not run next to (it would be a second master on the bus).
CONFLICTS = ("lowlevel", "preflight")
#: s to wait for the mesh's liveliness replies: longer than the stack guard's default, as a second master on the
#: bus resets the drives under a running lowlevel (a loaded computer answered the default 0.5 s too late).
GUARD_TIMEOUT_S = 2.0
#: s the publication gets to reach the recorder before the session closes.
PUBLISH_LINGER_S = 0.2


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("preflight", help="check the robot on its stand (bus, IMU, mocap, wheels, foot, E-STOP, supply)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--config", default=None, metavar="FILE", help="preflight bounds (default: configs/preflight.toml)")
    p.add_argument("--profile", default="", help="the stack profile it runs for (recorded in the result)")
    add_stand_tool_arguments(
        p, set_help="override preflight.* (configs/preflight.toml) or canopen.* (configs/canopen.toml)"
    )
    p.set_defaults(func=run)


def result_json(result: messages.Preflight) -> str:
    """The ``--json`` object: ``passed``, ``checks`` (each name, passed, value, expected, hint, skipped), profile."""
    return json.dumps(
        {
            "passed": result.passed,
            "checks": [msgspec.to_builtins(c) for c in result.checks],
            "profile": result.profile,
            "duration_s": round(result.duration, 3),
        },
        ensure_ascii=False,
    )


def result_text(result: messages.Preflight) -> str:
    lines = []
    for c in result.checks:
        mark = "skip" if c.skipped and c.passed else ("PASS" if c.passed else "FAIL")
        line = f"{mark:4}  {c.name:14} {c.value}"
        if c.expected:
            line += f"  (expected {c.expected})"
        if (c.hint and not c.passed) or c.skipped:
            line += f"\n      → {c.hint}"
        lines.append(line)
    lines.append(f"preflight {'PASSED' if result.passed else 'FAILED'} in {result.duration:.1f} s")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from lowlevel.canopen_config import load_canopen_config
    from lowlevel.preflight.config import load_preflight_config
    from lowlevel.preflight.marker import bus_name, make_marker, marker_path, write_marker
    from lowlevel.preflight.runner import run_preflight

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    canopen_overrides = tuple(o for o in args.overrides if o.startswith("canopen."))
    preflight_overrides = tuple(o for o in args.overrides if not o.startswith("canopen."))
    robot = load_robot(args.limits)
    cfg = load_canopen_config(overrides=canopen_overrides)
    pf = load_preflight_config(args.config, overrides=preflight_overrides)
    pf.check_against(robot)
    robot_id = topics.validate_robot_id(args.robot)
    with zenoh_session.open_session(args.zenoh_config, role=COMMAND_ROLES["preflight"]) as session:
        ensure_robot_id_free(session, robot_id, CONFLICTS, what="archer preflight", timeout_s=GUARD_TIMEOUT_S)
        token = session.liveliness().declare_token(topics.alive_key(robot_id, "preflight"))
        try:
            outcome = run_preflight(robot, cfg, pf, session=session, robot_id=robot_id, profile=args.profile)
            result = outcome.result
            session.put(topics.TOPICS["preflight"].key(robot_id), messages.encode(result))
            write_marker(
                make_marker(robot_id, bus_name(cfg.bus.bus_kwargs()), result, outcome.serials), marker_path(robot_id)
            )
            time.sleep(PUBLISH_LINGER_S)
        finally:
            token.undeclare()
    print(result_json(result) if args.json else result_text(result), file=sys.stdout, flush=True)
    return 0 if result.passed else 1
