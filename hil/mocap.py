"""Mocap and ground truth of the HIL plant on Zenoh (``mocap`` at 120 Hz, ``truth`` at 200 Hz).

:class:`MocapPublisher` puts a :class:`core.messages.Mocap` for every fresh sample of the twin's
mocap model: ``position`` the marker (world m), ``latency`` s between the sample and its
publication (the sensor model's delay line), ``t`` the plant's simulated time. A receiver
dates the sample ``latency`` s before it arrived (the lowlevel's canopen backend does), so no
clock is shared. :class:`TruthPublisher` puts :class:`core.messages.Truth` (``t`` the plant's
simulated time). Both use congestion control DROP (latest wins); encoding errors are counted.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
import zenoh

from core import messages, topics
from core.errors import WireError
from core.publishers import declare_publisher
from sim.twin import TruthSample

FloatArray = npt.NDArray[np.float64]


def mocap_message(position: FloatArray, latency: float, t: float, seq: int) -> messages.Mocap:
    """The wire message of one marker sample."""
    return messages.Mocap(t=float(t), seq=seq, position=messages.as_vec3(position), latency=max(0.0, float(latency)))


def truth_message(sample: TruthSample, seq: int) -> messages.Truth:
    """The wire ``Truth`` of a twin state (see :meth:`sim.twin.TruthSample.to_message`)."""
    return sample.to_message(seq)


class MocapPublisher:
    """``archer/<robot>/mocap`` publisher; call :meth:`publish` (any thread)."""

    def __init__(self, session: zenoh.Session, robot_id: str = topics.DEFAULT_ROBOT_ID) -> None:
        self._pub: Any = declare_publisher(session, robot_id, "mocap")
        self.seq = 0
        self.errors = 0

    def publish(self, position: FloatArray, latency: float, t: float) -> None:
        self.seq += 1
        try:
            self._pub.put(messages.encode(mocap_message(position, latency, t, self.seq)))
        except WireError:
            self.errors += 1

    def close(self) -> None:
        self._pub.undeclare()


class TruthPublisher:
    """``archer/<robot>/truth`` publisher; call :meth:`publish` (any thread)."""

    def __init__(self, session: zenoh.Session, robot_id: str = topics.DEFAULT_ROBOT_ID) -> None:
        self._pub: Any = declare_publisher(session, robot_id, "truth")
        self.seq = 0
        self.errors = 0

    def publish(self, sample: TruthSample) -> None:
        self.seq += 1
        try:
            self._pub.put(messages.encode(truth_message(sample, self.seq)))
        except WireError:
            self.errors += 1

    def close(self) -> None:
        self._pub.undeclare()
