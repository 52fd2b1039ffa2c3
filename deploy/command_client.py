"""Calling ``cmd/<verb>`` from a tool: one authentic reply, or an error that says why not.

The query targets every complete queryable (``ALL_COMPLETE``) and keeps the first
readable reply. With the authenticated default only the role that serves a verb can
declare its queryable or reply on it (:mod:`deploy.acl`): a rogue queryable is dropped
at this process's ingress and is sent no query. Zenoh 1.10's ``Reply.replier_id`` names
the session that answered; it is returned with the reply for the caller's log. A query
nobody answers is :class:`CommandError`, never a silent success.
"""

from __future__ import annotations

import time

import zenoh

from core import topics
from core.errors import WireError
from core.messages import CommandReply, CommandRequest, decode, encode
from deploy import acl
from deploy.errors import DeployError


class CommandError(DeployError):
    """No authentic reply to a command (nobody answered, an error reply, an unreadable one)."""


def wait_alive(session: zenoh.Session, robot_id: str, process: str, *, timeout_s: float) -> bool:
    """Poll ``alive/<process>`` until its token is seen (a fresh session's links take ~0.5 s), False after
    ``timeout_s``."""
    key = topics.alive_key(robot_id, process)
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        if any(r.ok is not None for r in session.liveliness().get(key, timeout=max(0.05, min(0.25, left)))):
            return True
        if left <= 0.0:
            return False


def call(
    session: zenoh.Session, robot_id: str, verb: str, request: CommandRequest, *, timeout_s: float
) -> CommandReply:
    """Query ``archer/<robot_id>/cmd/<verb>`` with ``request``; the reply, or :class:`CommandError`."""
    key = topics.cmd_key(robot_id, verb)
    problems: list[str] = []
    for reply in session.get(key, payload=encode(request), timeout=timeout_s, target=zenoh.QueryTarget.ALL_COMPLETE):
        if reply.ok is None:
            problems.append(f"error reply: {reply.err.payload.to_string() if reply.err is not None else '?'}")
            continue
        try:
            return decode(reply.ok.payload.to_bytes(), CommandReply, key=key)
        except WireError as exc:
            problems.append(f"unreadable reply: {exc}")
    if problems:
        raise CommandError(f"{verb}: no valid reply on {key}: {'; '.join(problems)}")
    owners = [role.alive[0] for role in acl.ROLES.values() if verb in role.serves and role.alive]
    raise CommandError(
        f"{verb}: no authentic reply on {key} within {timeout_s:g} s: nobody answered"
        f" (is the {' or '.join(owners) or 'owner'} running?)"
    )
