"""The recorder's channels: one per wire key, the derived ones, and the structs and trackers that derive them.

- :func:`wire_channels`: one channel per published topic key of :data:`core.topics.TOPICS`
  (topic = the Zenoh key, ``message_encoding`` "json", the JSON Schema of the topic's struct);
- :func:`derived_channels` (:data:`DERIVED`): ``derived/pose`` (``foxglove.PoseInFrame`` from
  ``state``, frame "world", :func:`pose_in_frame`), ``derived/supervisor``
  (:class:`SupervisorEvent` from ``lowlevel/status`` by :class:`SupervisorTracker`) and
  ``derived/alive`` (:class:`LivelinessEvent`).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from core.messages import LowlevelStatus, State, WireStruct, json_schema
from core.topics import TOPICS, Topic, alive_keyexpr, robot_prefix

#: Frame of the derived poses.
WORLD_FRAME = "world"
#: Suffixes (after ``archer/<robot>/``) of the derived channels.
DERIVED = {"pose": "derived/pose", "supervisor": "derived/supervisor", "alive": "derived/alive"}
#: Key suffix of the recorder's own status (proposed for the core.topics table).
STATUS_SUFFIX = "recorder/status"

_NS = 1_000_000_000


# --------------------------------------------------------------------------- structs


class SupervisorEvent(WireStruct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """A supervisor transition or a new fault, derived from ``lowlevel/status``.

    ``t`` robot time s of the status that showed it; ``kind`` "transition" |
    "fault"; ``state`` the supervisor state after it; ``previous`` the state
    before ("" for the first status seen); ``reason`` the transition's reason;
    ``code`` / ``message`` the fault's (faults only); ``fault_t`` robot time s the
    lowlevel stamped the fault with.
    """

    t: float
    kind: Literal["transition", "fault"]
    state: str
    previous: str = ""
    reason: str = ""
    code: str = ""
    message: str = ""
    fault_t: float = 0.0


class LivelinessEvent(WireStruct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """A process's liveliness token appeared (``alive`` true) or went away, on ``key``."""

    key: str
    process: str
    alive: bool


def status_key(robot_id: str) -> str:
    """``archer/<robot_id>/recorder/status``."""
    return f"{robot_prefix(robot_id)}/{STATUS_SUFFIX}"


#: Foxglove's ``foxglove.PoseInFrame`` as a JSON Schema (its published definition).
POSE_IN_FRAME_SCHEMA: Mapping[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
            "description": "Timestamp of pose",
        },
        "frame_id": {"type": "string", "description": "Frame of reference for pose position and orientation"},
        "pose": {
            "title": "foxglove.Pose",
            "description": "Pose in 3D space",
            "type": "object",
            "properties": {
                "position": {
                    "title": "foxglove.Vector3",
                    "description": "Point denoting position in 3D space",
                    "type": "object",
                    "properties": {c: {"type": "number"} for c in "xyz"},
                },
                "orientation": {
                    "title": "foxglove.Quaternion",
                    "description": "Quaternion denoting orientation in 3D space",
                    "type": "object",
                    "properties": {c: {"type": "number"} for c in "xyzw"},
                },
            },
        },
    },
}


def pose_in_frame(state: State) -> dict[str, Any]:
    """``state``'s torso pose as a ``foxglove.PoseInFrame`` (timestamp = robot time ``t``, frame "world")."""
    t = max(state.t, 0.0)
    sec = math.floor(t)
    w, x, y, z = state.quat_wxyz
    px, py, pz = state.position
    return {
        "timestamp": {"sec": sec, "nsec": min(round((t - sec) * _NS), _NS - 1)},
        "frame_id": WORLD_FRAME,
        "pose": {"position": {"x": px, "y": py, "z": pz}, "orientation": {"x": x, "y": y, "z": z, "w": w}},
    }


class SupervisorTracker:
    """Turns a stream of :class:`LowlevelStatus` into :class:`SupervisorEvent` (also used by ``archer log info``).

    A transition for every entry of the status's ``transitions`` not seen before (identified by
    its time and states), and when ``state`` differs from the last one known (a status without
    ``transitions``, and the first status); a fault for every entry of ``faults`` not seen before
    (identified by its time and code). The last ``memory`` of each are remembered.
    """

    def __init__(self, memory: int = 4096) -> None:
        self._state = ""
        self._seen: set[tuple[float, str]] = set()
        self._order: deque[tuple[float, str]] = deque()
        self._seen_transitions: set[tuple[float, str, str]] = set()
        self._transition_order: deque[tuple[float, str, str]] = deque()
        self._memory = memory

    def update(self, status: LowlevelStatus) -> list[SupervisorEvent]:
        """The events ``status`` reveals, transitions first (oldest first)."""
        events: list[SupervisorEvent] = []
        for tr in status.transitions:
            change = (tr.t, tr.from_state, tr.to_state)
            if change in self._seen_transitions:
                continue
            self._seen_transitions.add(change)
            self._transition_order.append(change)
            if len(self._transition_order) > self._memory:
                self._seen_transitions.discard(self._transition_order.popleft())
            events.append(
                SupervisorEvent(t=tr.t, kind="transition", state=tr.to_state, previous=tr.from_state, reason=tr.reason)
            )
            self._state = tr.to_state
        if status.state != self._state:
            events.append(
                SupervisorEvent(
                    t=status.t, kind="transition", state=status.state, previous=self._state, reason=status.reason
                )
            )
            self._state = status.state
        for fault in status.faults:
            ident = (fault.t, fault.code)
            if ident in self._seen:
                continue
            self._seen.add(ident)
            self._order.append(ident)
            if len(self._order) > self._memory:
                self._seen.discard(self._order.popleft())
            events.append(
                SupervisorEvent(
                    t=status.t,
                    kind="fault",
                    state=status.state,
                    reason=status.reason,
                    code=fault.code,
                    message=fault.message,
                    fault_t=fault.t,
                )
            )
        return events


# --------------------------------------------------------------------------- channels


@dataclass(frozen=True)
class ChannelSpec:
    """One MCAP channel: its ``topic``, schema name and JSON Schema, channel metadata, wire topic if any."""

    topic: str
    schema_name: str
    schema: Mapping[str, Any]
    metadata: Mapping[str, str]
    wire: Topic | None = None


def wire_channels(robot_id: str) -> list[ChannelSpec]:
    """A channel per topic of :data:`core.topics.TOPICS` for ``robot_id`` (topic = the Zenoh key).

    The recorder's own status is not recorded (its counters would count themselves).
    """
    out = []
    for topic in TOPICS.values():
        if topic.name == "recorder_status":
            continue
        meta = {
            "source": "zenoh",
            "topic_name": topic.name,
            "congestion": topic.congestion,
            "rate_hz": "" if topic.rate_hz is None else repr(topic.rate_hz),
        }
        schema_name = f"archer.{topic.message_type.__name__}"
        out.append(ChannelSpec(topic.key(robot_id), schema_name, json_schema(topic.message_type), meta, topic))
    return out


def derived_channels(robot_id: str) -> dict[str, ChannelSpec]:
    """The derived channels (:data:`DERIVED`) for ``robot_id``, by short name."""
    prefix = robot_prefix(robot_id)
    state_key = TOPICS["state"].key(robot_id)
    status_topic_key = TOPICS["lowlevel_status"].key(robot_id)
    return {
        "pose": ChannelSpec(
            f"{prefix}/{DERIVED['pose']}",
            "foxglove.PoseInFrame",
            POSE_IN_FRAME_SCHEMA,
            {"source": "derived", "from": state_key},
        ),
        "supervisor": ChannelSpec(
            f"{prefix}/{DERIVED['supervisor']}",
            "archer.SupervisorEvent",
            json_schema(SupervisorEvent),
            {"source": "derived", "from": status_topic_key},
        ),
        "alive": ChannelSpec(
            f"{prefix}/{DERIVED['alive']}",
            "archer.LivelinessEvent",
            json_schema(LivelinessEvent),
            {"source": "derived", "from": alive_keyexpr(robot_id)},
        ),
    }
