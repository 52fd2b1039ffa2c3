"""``archer estop``: stop the robot from a shell, as the operator role.

Two paths, both always taken: a ``put`` on ``estop`` (every lowlevel subscribed gets it;
no queryable can intercept it) and a ``cmd/estop`` query whose reply is the ack. Only the
lowlevel's role may answer ``cmd/estop`` (:mod:`deploy.acl`), so a reply is the lowlevel's.

Exit codes: 0 when the lowlevel acknowledged, 1 when no reply came within ``--timeout``
(the put was still sent: check ``archer status``), 2 on a configuration error.
"""

from __future__ import annotations

import argparse
import sys

from core import topics
from deploy import zenoh_session
from deploy.acl import COMMAND_ROLES

#: Exit code when no acknowledgement arrived.
EXIT_NO_ACK = 1
#: Default wait for the lowlevel's reply, s.
DEFAULT_TIMEOUT_S = 2.0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("estop", help="E-STOP the robot (put + cmd/estop as the operator role); prints the ack")
    p.add_argument("--robot", default=topics.DEFAULT_ROBOT_ID, metavar="ID", help="robot id (key prefix archer/<id>/)")
    p.add_argument("--reason", default="archer estop", help="recorded with the transition")
    p.add_argument(
        "--timeout", type=float, default=DEFAULT_TIMEOUT_S, metavar="S", help="wait for the ack (default 2 s)"
    )
    zenoh_session.add_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from core.messages import CommandReply, CommandRequest, encode
    from deploy.command_client import CommandError, call, wait_alive

    if not 0.0 < args.timeout <= 60.0:
        raise SystemExit(f"archer estop: --timeout must be within (0, 60] s, got {args.timeout}")
    robot_id = topics.validate_robot_id(args.robot)
    request = CommandRequest(operator="archer estop", reason=args.reason)
    with zenoh_session.open_session(args.zenoh_config, role=COMMAND_ROLES["estop"]) as session:
        session.put(topics.estop_key(robot_id), encode(request))
        wait_alive(session, robot_id, "lowlevel", timeout_s=args.timeout)
        session.put(topics.estop_key(robot_id), encode(request))  # again: the first may have found no link yet
        try:
            reply: CommandReply = call(session, robot_id, "estop", request, timeout_s=args.timeout)
        except CommandError as exc:
            print(f"archer estop: {exc} (the estop put was sent)", file=sys.stderr)
            return EXIT_NO_ACK
    print(f"estop: {'ok' if reply.ok else 'refused: ' + reply.error} (state {reply.state})")
    return 0 if reply.ok else EXIT_NO_ACK
