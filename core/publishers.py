"""Declaring the publisher of a wire topic: congestion control and priority from the topic table.

Zenoh's transmission pipeline keeps one queue per priority on each link. A BLOCK put that finds
its queue full waits in it (up to ``queue.congestion_control.block.wait_before_close``, 5 s by
default) holding that queue's lock, and a DROP put of the same priority on the same link waits
behind that lock as long: the drop decision is made only once the lock is taken, unless the queue
was already marked congested by an earlier dropped message (zenoh ``io/zenoh-transport``,
``pipeline.rs``, ``TransmissionPipelineProducer::push_network_message``). So a peer that stops
reading could stall the 200 Hz ``state`` stream to every other peer for 5 s behind one
``lowlevel/status`` put (seen once in CI: a 4.999 s ``state`` gap).

Every ``"drop"`` topic of :data:`core.topics.TOPICS` is therefore published at ``DATA_HIGH`` and
every ``"block"`` topic at ``DATA`` (Zenoh's default): the two kinds never share a queue, and the
latest-wins streams (state, truth, mocap, stats) also go out before the never-dropped ones.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import zenoh

from core import topics

#: Zenoh congestion control of each kind of topic.
CONGESTION: Mapping[topics.Congestion, zenoh.CongestionControl] = MappingProxyType(
    {"drop": zenoh.CongestionControl.DROP, "block": zenoh.CongestionControl.BLOCK}
)
#: Zenoh priority of each kind of topic: one pipeline queue for the latest-wins streams, another for the rest.
PRIORITY: Mapping[topics.Congestion, zenoh.Priority] = MappingProxyType(
    {kind: getattr(zenoh.Priority, name) for kind, name in topics.PRIORITY_NAMES.items()}
)


def declare_publisher(session: zenoh.Session, robot_id: str, name: str) -> zenoh.Publisher:
    """The publisher of topic ``name`` (a key of :data:`core.topics.TOPICS`) of ``robot_id``, with the
    topic's congestion control and its kind's priority; ``KeyError`` naming the topics when unknown."""
    if name not in topics.TOPICS:
        raise KeyError(f"topic {name!r}: unknown; topics: {', '.join(topics.TOPICS)}")
    topic = topics.TOPICS[name]
    return session.declare_publisher(
        topic.key(robot_id), congestion_control=CONGESTION[topic.congestion], priority=PRIORITY[topic.congestion]
    )
