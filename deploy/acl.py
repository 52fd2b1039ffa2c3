"""The Zenoh access-control policy of archer: one role table, one policy, on one host and on two.

Every archer process gets the same ``access_control`` table (default deny). A rule is
evaluated by the process that holds it, per link, against the peer at the other end
(the *subject*): ``ingress`` is what that peer may send here, ``egress`` what may be
sent to it. With the same table in every process, each honest peer enforces, for
every other peer, what that peer's role may originate:

- ``put``/``delete`` on the keys the role publishes (:data:`ROLES`);
- ``declare_queryable``/``reply`` on the ``cmd/<verb>`` it serves (only the robot, i.e.
  the lowlevel, serves ``arm``, ``disarm``, ``estop``, ``reset``, ``respawn``): a queryable declared by
  anybody else is dropped at every honest peer's ingress, so no query is routed to it,
  and an honest peer never sends it a query (egress) nor accepts its reply;
- ``query`` on the verbs it may call; E-STOP (``cmd/estop`` and the ``estop`` put the
  lowlevel subscribes) is open to every role;
- ``liveliness_token`` on its own ``alive/<process>`` names.

Reading is open to every authenticated role (``declare_subscriber``, liveliness
subscribers and queries on ``archer/**``, and ``put`` egress to it): a peer without
credentials cannot open a session at all (TLS client certificate and user/password),
so nothing is readable without them.

Subjects are matched on the certificate's common name (``archer-<role>``): Zenoh 1.10
knows a peer's user name only on the listening side of a link (measured: a connector's
ACL by user name matches nothing), while both ends of a mutual-TLS link know the
other's certificate. The robot of a two-machine deployment, which only listens, also
requires the user name (:func:`access_control` with ``usernames=True``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

#: Common name of a role's certificate.
CN_PREFIX = "archer-"
#: Every key of every robot: what an authenticated role may read.
ALL_KEYS = "archer/**"


@dataclass(frozen=True)
class Role:
    """What one role may originate on the mesh (key suffixes after ``archer/<robot>/``).

    ``publishes`` keys it may ``put``; ``serves`` command verbs it answers;
    ``queries`` verbs it may call; ``alive`` process names of its liveliness tokens.
    """

    publishes: tuple[str, ...] = ()
    serves: tuple[str, ...] = ()
    queries: tuple[str, ...] = ()
    alive: tuple[str, ...] = ()


#: The lowlevel's role.
ROBOT_ROLE = "robot"
#: The verbs the lowlevel answers (the robot role only).
LOOP_VERBS = ("arm", "disarm", "estop", "reset", "respawn")
#: Key of the E-STOP put (a path no queryable can intercept), and the verb every role may call.
ESTOP_KEY = "estop"
_ESTOP = Role(publishes=(ESTOP_KEY,), queries=("estop",))

#: The roles. ``robot`` is the lowlevel (on the robot computer in a two-machine deployment).
ROLES: Mapping[str, Role] = MappingProxyType(
    {
        "robot": Role(  # the lowlevel, and `archer preflight` (a master of the same bus, never beside it)
            publishes=("state", "truth", "lowlevel/status", "lowlevel/can", "preflight", ESTOP_KEY),
            serves=LOOP_VERBS,
            queries=("estop",),
            alive=("lowlevel", "preflight"),
        ),
        "service": Role(
            publishes=("plan", "mpc/stats", ESTOP_KEY), serves=("set_params",), queries=("estop",), alive=("service",)
        ),
        "operator": Role(
            publishes=("setpoint", "operator/notes", ESTOP_KEY),
            queries=(*LOOP_VERBS, "set_params", "inject_fault", "replay"),
            alive=("dashboard",),
        ),
        "monitor": Role(publishes=("recorder/status", ESTOP_KEY), queries=("estop",), alive=("recorder", "status")),
        "mocap": Role(publishes=("mocap", "mocap/status", ESTOP_KEY), queries=("estop",), alive=("mocap",)),
        "hil": Role(
            publishes=("truth", "mocap", ESTOP_KEY), serves=("inject_fault",), queries=("estop",), alive=("hil",)
        ),
        "replay": Role(
            publishes=("state", "truth", "plan", "mpc/stats", "lowlevel/status", "mocap", "replay/status", ESTOP_KEY),
            serves=("replay",),
            queries=("estop",),
            alive=("replay",),
        ),
    }
)

#: Role of each ``archer`` subcommand that opens a session without ``--zenoh-config``.
COMMAND_ROLES: Mapping[str, str] = MappingProxyType(
    {
        "lowlevel": "robot",
        "preflight": "robot",
        "calibrate": "robot",
        "drives": "robot",
        "service": "service",
        "dashboard": "operator",
        "estop": "operator",
        "record": "monitor",
        "status": "monitor",
        "up": "monitor",
        "hil": "hil",
        "mocap": "mocap",
        "replay": "replay",
    }
)

_READ = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_ANNOUNCE = ["declare_subscriber", "declare_queryable", "declare_liveliness_subscriber", "liveliness_token"]


def common_name(role: str) -> str:
    """``archer-<role>``: the common name of ``role``'s certificate."""
    return f"{CN_PREFIX}{role}"


def access_control(roles: Iterable[str] = tuple(ROLES), *, usernames: bool = False) -> dict[str, Any]:
    """The ``access_control`` table for a mesh of ``roles`` (module docstring); ``usernames``: a subject
    must also authenticate with its role's user name (only for a process that never dials out)."""
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    for name in roles:
        role = ROLES[name]
        own: list[str] = []

        def rule(
            suffix: str, flow: str, messages: Sequence[str], keys: Sequence[str], name: str = name, own: list[str] = own
        ) -> None:
            if keys:
                rule_id = f"{name}-{suffix}"
                rules.append(
                    {
                        "id": rule_id,
                        "permission": "allow",
                        "flows": [flow],
                        "messages": list(messages),
                        "key_exprs": list(keys),
                    }
                )
                own.append(rule_id)

        rule("read", "ingress", _READ, [ALL_KEYS])
        rule("publish", "ingress", ["put", "delete"], [_key(k) for k in role.publishes])
        rule("serve", "ingress", ["declare_queryable", "reply"], [_key(f"cmd/{v}") for v in role.serves])
        rule("query", "ingress", ["query"], [_key(f"cmd/{v}") for v in role.queries])
        rule("alive", "ingress", ["liveliness_token"], [_key(f"alive/{p}") for p in role.alive])
        rule("receive", "egress", ["put", "delete", *_ANNOUNCE, "liveliness_query"], [ALL_KEYS])
        rule("asked", "egress", ["query"], [_key(f"cmd/{v}") for v in role.serves])
        rule("answered", "egress", ["reply"], [_key(f"cmd/{v}") for v in role.queries])
        subject: dict[str, Any] = {"id": name, "cert_common_names": [common_name(name)]}
        if usernames:
            subject["usernames"] = [name]
        subjects.append(subject)
        policies.append({"id": name, "subjects": [name], "rules": own})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _key(suffix: str) -> str:
    return f"archer/*/{suffix}"
