"""One stack per robot id: a process refuses to start when its robot id is already taken on the mesh.

Two lowlevels of one robot id would both publish ``archer/<id>/state`` and answer its
``cmd/*``; two services would both publish ``plan``. So ``archer lowlevel``, ``archer service``
and ``archer up`` (before starting any child) ask the mesh which processes hold a liveliness
token under the robot id (``alive/<process>``, :func:`core.topics.alive_key`) with
``session.liveliness().get`` and a timeout, *before* declaring their own, and stop with
:class:`RobotIdInUseError` naming them and how to run a second robot (``--robot ID``).

What conflicts: for ``archer lowlevel`` / ``archer service``, another process of the same name
(a lowlevel next to a separately started service is the normal two-terminal setup); for
``archer up``, any process its profile would start (``archer hil`` alone, then ``archer up
--profile hardware`` without a ``hil`` process, is the documented HIL setup). Always: a
``replay`` under that id (it publishes ``state`` and ``plan`` too; :mod:`deploy.replay` refuses
the other way round). Never: :data:`WATCHERS` (a dashboard, a recorder, ``archer status`` only
listen).

Restarts: a killed process's token leaves the mesh within ~5 ms of its link closing, a cleanly
stopped one's at once, so a token seen is asked for again after :data:`RECHECK_S` and only one
still there refuses. A *hung* process keeps its token until its lease expires
(``transport.link.tx.lease``: 3 s in ``configs/zenoh/local.json5``, 10 s by Zenoh's default); the
message says so. The check and the declaration are not atomic: two processes started within the
check's timeout of each other both pass (Zenoh has no lock to take); this guards against the
second stack started by mistake, not against a race of launchers.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from typing import Any

from core import topics
from deploy.errors import DeployError

#: Processes whose tokens never make a robot id busy: they only watch.
WATCHERS = frozenset({"dashboard", "recorder", "status"})
#: Processes that conflict with every active one: a replay publishes what drives a robot.
ALWAYS = frozenset({"replay"})
#: s to wait for the liveliness replies of one query (a peer answers in well under 10 ms here).
QUERY_TIMEOUT_S = 0.5
#: s before asking again about the tokens the first query found (a just-killed process's is gone by then).
RECHECK_S = 0.25


class RobotIdInUseError(DeployError):
    """The robot id already has live processes of the kind being started (names them and the fix)."""


def live_processes(session: Any, robot_id: str, *, timeout_s: float = QUERY_TIMEOUT_S) -> set[str]:
    """The process names holding an ``alive/<process>`` token under ``robot_id`` now."""
    replies = session.liveliness().get(topics.alive_keyexpr(robot_id), timeout=timeout_s)
    found = set()
    for reply in replies:
        if reply.ok is not None:
            found.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
    return found


def ensure_robot_id_free(
    session: Any,
    robot_id: str,
    starting: Iterable[str],
    *,
    what: str | None = None,
    timeout_s: float = QUERY_TIMEOUT_S,
    recheck_s: float = RECHECK_S,
) -> None:
    """Raise :class:`RobotIdInUseError` when a process of ``starting`` (or a replay) is alive under ``robot_id``.

    ``starting`` the process names about to start (their tokens' names); ``what`` the command
    named in the message (default ``archer <first of starting>``). Call it before declaring the
    own token: the session must not hold one of these names itself.
    """
    names = sorted(set(starting))
    conflicting = (set(names) | ALWAYS) - WATCHERS
    found = live_processes(session, robot_id, timeout_s=timeout_s) & conflicting
    if found and recheck_s > 0.0:
        time.sleep(recheck_s)
        found = live_processes(session, robot_id, timeout_s=timeout_s) & conflicting
    if not found:
        return
    command = what or (f"archer {names[0]}" if names else "this process")
    listed = ", ".join(sorted(found))
    raise RobotIdInUseError(
        f"{command}: robot id {robot_id!r} already has live processes on the mesh: {listed} "
        f"(tokens {topics.alive_keyexpr(robot_id)}). Two of them would drive the same robot. Stop that stack "
        f"first (`archer status --robot {robot_id}` shows it), or run a second robot under another id: "
        "`--robot ID` (e.g. --robot robot2). A process that was just killed leaves within a second; "
        "a hung one keeps its token until its Zenoh lease expires (transport.link.tx.lease)."
    )
