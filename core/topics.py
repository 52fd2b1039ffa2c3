"""Zenoh key expressions of the wire contract (no Zenoh import: plain strings).

Every key lives under ``archer/<robot_id>/``. :data:`TOPICS` is the table of
published topics (name, key suffix, message type, congestion control, nominal
rate); commands are queryables at ``cmd/<verb>`` (payload
:class:`~core.messages.CommandRequest`, reply :class:`~core.messages.CommandReply`);
liveliness tokens are at ``alive/<process>``.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Literal

from core.errors import ConfigError
from core.messages import (
    CanFrames,
    CommandReply,
    CommandRequest,
    LowlevelStatus,
    Message,
    Mocap,
    MocapStatus,
    MpcStats,
    OperatorNote,
    Plan,
    Preflight,
    RecorderStatus,
    ReplayStatus,
    Setpoint,
    State,
    Truth,
)

#: First segment of every key.
KEY_ROOT = "archer"
#: Robot id used when none is configured.
DEFAULT_ROBOT_ID = "archer"
#: Zenoh loopback endpoint every local process listens on / connects to (``configs/zenoh/local.json5``).
DEFAULT_ZENOH_ENDPOINT = "tcp/127.0.0.1:7447"
#: Environment variable naming a Zenoh config file that replaces the default.
ZENOH_CONFIG_ENV = "ARCHER_ZENOH_CONFIG"
#: Where the dashboard serves.
DEFAULT_DASHBOARD_URL = "http://127.0.0.1:8080"
#: The HIL bus's socketcand server.
DEFAULT_SOCKETCAND_HOST = "127.0.0.1"
DEFAULT_SOCKETCAND_PORT = 29536

Congestion = Literal["drop", "block"]
#: Zenoh priority of each kind of topic (:mod:`core.publishers` says why they differ).
PRIORITY_NAMES: Mapping[Congestion, str] = MappingProxyType({"drop": "DATA_HIGH", "block": "DATA"})

#: Command verbs (queryables at ``archer/<robot_id>/cmd/<verb>``).
COMMAND_VERBS = ("arm", "disarm", "estop", "reset", "respawn", "set_params", "inject_fault", "replay")
#: Payload type of a command query and of its reply.
COMMAND_REQUEST_TYPE = CommandRequest
COMMAND_REPLY_TYPE = CommandReply

_NAME = re.compile(r"^[a-z0-9_-]+$")
#: Longest robot id / process name accepted.
NAME_MAX_LENGTH = 64


@dataclass(frozen=True)
class Topic:
    """A published topic.

    ``name`` identifier used in code; ``suffix`` the key after
    ``archer/<robot_id>/``; ``message_type`` the payload struct; ``congestion``
    Zenoh congestion control ("drop": latest wins, "block": never dropped);
    ``rate_hz`` nominal publication rate (None: on change / every update).
    """

    name: str
    suffix: str
    message_type: type[Message]
    congestion: Congestion
    rate_hz: float | None

    def key(self, robot_id: str = DEFAULT_ROBOT_ID) -> str:
        """The full key expression for ``robot_id``."""
        return f"{robot_prefix(robot_id)}/{self.suffix}"


#: The published topics by name (docs/wire.md, generated from this table: ``archer docs wire``).
TOPICS: Mapping[str, Topic] = MappingProxyType(
    {
        t.name: t
        for t in (
            Topic("state", "state", State, "drop", 200.0),
            Topic("plan", "plan", Plan, "block", None),
            Topic("setpoint", "setpoint", Setpoint, "block", None),
            Topic("mpc_stats", "mpc/stats", MpcStats, "drop", None),
            Topic("lowlevel_status", "lowlevel/status", LowlevelStatus, "block", 20.0),
            Topic("truth", "truth", Truth, "drop", 200.0),
            Topic("mocap", "mocap", Mocap, "drop", 120.0),
            Topic("recorder_status", "recorder/status", RecorderStatus, "block", None),
            Topic("replay_status", "replay/status", ReplayStatus, "drop", None),
            Topic("lowlevel_can", "lowlevel/can", CanFrames, "drop", 20.0),
            Topic("mocap_status", "mocap/status", MocapStatus, "block", 5.0),
            Topic("preflight", "preflight", Preflight, "block", None),
            Topic("operator_notes", "operator/notes", OperatorNote, "block", None),
        )
    }
)


#: Who publishes each topic of :data:`TOPICS` and who subscribes to it (``name → (from, to)``), for
#: docs/wire.md; a topic missing here is listed with "—".
DIRECTIONS: Mapping[str, tuple[str, str]] = MappingProxyType(
    {
        "state": ("lowlevel (decimated from the loop)", "service, dashboard, recorder"),
        "plan": ("service (every MPC update)", "lowlevel, dashboard, recorder"),
        "setpoint": ("dashboard / authorized client", "service (only)"),
        "mpc_stats": ("service (every update)", "dashboard, recorder, `archer status`"),
        "lowlevel_status": ("lowlevel (20 Hz and on change)", "dashboard, recorder, `archer status`, `archer up`"),
        "truth": ("twin / hil plant", "dashboard, recorder"),
        "mocap": ("mocap bridge / hil plant", "lowlevel"),
        "recorder_status": ("recorder (~1 Hz and on change)", "dashboard, `archer status`"),
        "replay_status": ("`archer replay` (~10 Hz and on change)", "dashboard"),
        "lowlevel_can": ("lowlevel's CANopen master (batched)", "recorder"),
        "mocap_status": (
            "mocap bridge (`archer mocap`)",
            "dashboard, recorder, `archer status`, `archer mocap --check`",
        ),
        "preflight": ("`archer preflight` (once per run)", "recorder, `archer log report`"),
        "operator_notes": ("dashboard (Operator tab: Add note / Mark)", "recorder (`archer log report` lists them)"),
    }
)


def validate_robot_id(robot_id: str) -> str:
    """Return ``robot_id`` if it is 1–64 characters of ``[a-z0-9_-]``, else raise :class:`ConfigError`."""
    return _check_name("robot_id", robot_id)


def _check_name(what: str, value: str) -> str:
    if not isinstance(value, str) or not _NAME.match(value) or len(value) > NAME_MAX_LENGTH:
        raise ConfigError(f"{what} {value!r}: must be 1-{NAME_MAX_LENGTH} characters of [a-z0-9_-]")
    return value


def robot_prefix(robot_id: str = DEFAULT_ROBOT_ID) -> str:
    """``archer/<robot_id>``."""
    return f"{KEY_ROOT}/{validate_robot_id(robot_id)}"


def robot_keyexpr(robot_id: str = DEFAULT_ROBOT_ID) -> str:
    """``archer/<robot_id>/**``: everything about one robot (what the recorder subscribes to)."""
    return f"{robot_prefix(robot_id)}/**"


def key(robot_id: str, name: str) -> str:
    """Key expression of topic ``name`` (a key of :data:`TOPICS`) for ``robot_id``."""
    topic = TOPICS.get(name)
    if topic is None:
        raise ValueError(f"topic {name!r}: unknown; have {sorted(TOPICS)}")
    return topic.key(robot_id)


def cmd_key(robot_id: str, verb: str) -> str:
    """``archer/<robot_id>/cmd/<verb>`` for a verb of :data:`COMMAND_VERBS`."""
    if verb not in COMMAND_VERBS:
        raise ValueError(f"command verb {verb!r}: unknown; have {list(COMMAND_VERBS)}")
    return f"{robot_prefix(robot_id)}/cmd/{verb}"


def cmd_keyexpr(robot_id: str = DEFAULT_ROBOT_ID) -> str:
    """``archer/<robot_id>/cmd/*``: all command queryables."""
    return f"{robot_prefix(robot_id)}/cmd/*"


def estop_key(robot_id: str) -> str:
    """``archer/<robot_id>/estop``: the E-STOP put (a ``CommandRequest``) the lowlevel subscribes, besides
    ``cmd/estop``: a path no queryable can intercept (every subscriber gets it)."""
    return f"{robot_prefix(robot_id)}/estop"


def alive_key(robot_id: str, process: str) -> str:
    """``archer/<robot_id>/alive/<process>``: a process's liveliness token (process: ``[a-z0-9_-]``)."""
    return f"{robot_prefix(robot_id)}/alive/{_check_name('process', process)}"


def alive_keyexpr(robot_id: str = DEFAULT_ROBOT_ID) -> str:
    """``archer/<robot_id>/alive/*``: every process's liveliness token."""
    return f"{robot_prefix(robot_id)}/alive/*"


def topic_for_key(key_expr: str) -> tuple[str, Topic] | None:
    """``(robot_id, topic)`` for a concrete published key, None if it is not one of :data:`TOPICS`."""
    parts = key_expr.split("/", 2)
    if len(parts) != 3 or parts[0] != KEY_ROOT or not _NAME.match(parts[1]):
        return None
    for topic in TOPICS.values():
        if topic.suffix == parts[2]:
            return parts[1], topic
    return None
