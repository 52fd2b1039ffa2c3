"""A bounded, thread-safe buffer of the CAN frames the master sends and receives, for recording.

The ``canopen`` backend appends every frame it sends or receives (:meth:`CanTap.tx`,
:meth:`CanTap.rx`; during commissioning through :meth:`CanTap.attach`, which taps the
``canopen`` network's notifier and ``send_message``); the lowlevel node drains it ~20 times a
second (:meth:`CanTap.drain`) into :class:`core.messages.CanFrames` on ``lowlevel/can``.

Cost on the real-time path: one preallocated ``bytearray`` of ``capacity`` records of
:data:`core.messages.CAN_RECORD` (24 bytes: ``t`` f64, ``id`` u32, ``flags`` u8, ``dlc`` u8,
2 zero bytes, 8 data bytes), filled with ``struct.pack_into`` under an uncontended lock; no
allocation per frame. When it is full (nobody drained it for ``capacity`` frames, e.g. a
stalled publisher) new frames are counted in ``dropped`` and discarded: the buffer never grows.

Times: each record's ``t`` is the tap's ``clock`` (the backend's monotonic clock) read when the
frame is appended, minus :attr:`CanTap.origin` as it is when drained: the backend sets the
origin to its robot-time zero when commissioning ends, so cyclic frames carry robot time and the
commissioning frames before it negative times. (With ``lockstep`` the backend's robot time is
SYNCs × period while the frames keep the monotonic clock since that zero.)
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from core.messages import (
    CAN_FLAG_ERROR,
    CAN_FLAG_EXTENDED,
    CAN_FLAG_REMOTE,
    CAN_FLAG_RX,
    CAN_FLAG_TRUNCATED,
    CAN_FRAMES_MAX,
    CAN_ID_MAX,
    CAN_RECORD,
    CAN_RECORD_SIZE,
)
from lowlevel.errors import LowlevelError

#: Records the tap holds between two drains: ~2.7 s of the 500 Hz cyclic traffic (~6000
#: frames/s), which also covers the commissioning burst before the first drain; 384 KiB.
DEFAULT_CAPACITY = 16384

_PACK_INTO = CAN_RECORD.pack_into
_SIZE = CAN_RECORD_SIZE
#: A record seen as its time and the rest (for shifting the times of a drained batch).
_TIME_AND_REST = np.dtype([("t", "<f8"), ("rest", f"V{CAN_RECORD_SIZE - 8}")])


class FrameLike(Protocol):
    """What the tap reads of a frame (a ``can.Message``)."""

    arbitration_id: int
    data: bytearray
    dlc: int
    is_error_frame: bool
    is_remote_frame: bool
    is_extended_id: bool


@dataclass(frozen=True, slots=True)
class TapBatch:
    """What :meth:`CanTap.drain` took: ``records`` (``count`` packed records), frames ``dropped``
    since the previous drain, ``total`` frames seen since the tap was made (recorded or dropped)."""

    records: bytes
    count: int
    dropped: int
    total: int


class CanTap:
    """A bounded frame buffer; see the module docstring.

    ``capacity`` records (1 .. :data:`core.messages.CAN_FRAMES_MAX`); ``clock`` s (monotonic);
    ``channel`` the CAN channel the frames are on (carried into :class:`~core.messages.CanFrames`).
    """

    def __init__(
        self, capacity: int = DEFAULT_CAPACITY, *, clock: Callable[[], float] = time.monotonic, channel: str = "can0"
    ) -> None:
        if not isinstance(capacity, int) or not 1 <= capacity <= CAN_FRAMES_MAX:
            raise LowlevelError(f"can tap: capacity must be an integer in [1, {CAN_FRAMES_MAX}], got {capacity!r}")
        if not isinstance(channel, str) or not channel:
            raise LowlevelError(f"can tap: channel must be a non-empty string, got {channel!r}")
        self.capacity = capacity
        self.channel = channel
        #: Clock value (s) of robot time 0; records are drained as ``clock - origin``.
        self.origin = 0.0
        self._clock = clock
        self._buf = bytearray(capacity * _SIZE)
        self._limit = capacity * _SIZE
        self._end = 0
        self._dropped = 0
        self._dropped_total = 0
        self._total = 0
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ appending (any thread)

    def append(
        self,
        arbitration_id: int,
        data: bytes | bytearray = b"",
        *,
        rx: bool,
        dlc: int | None = None,
        error: bool = False,
        remote: bool = False,
        extended: bool = False,
    ) -> None:
        """One frame from its fields (``dlc`` defaults to ``len(data)``). Raises
        :class:`LowlevelError` for an id outside 29 bits or a dlc outside 0..255 (a caller bug)."""
        if not 0 <= arbitration_id <= CAN_ID_MAX:
            raise LowlevelError(f"can tap: arbitration id 0x{arbitration_id:X} outside 29 bits")
        length = len(data) if dlc is None else dlc
        if not 0 <= length <= 255:
            raise LowlevelError(f"can tap: dlc {length} outside 0..255")
        flags = CAN_FLAG_RX if rx else 0
        if error:
            flags |= CAN_FLAG_ERROR
        if remote:
            flags |= CAN_FLAG_REMOTE
        if extended:
            flags |= CAN_FLAG_EXTENDED
        self._add(arbitration_id, flags, length, data)

    def tx(self, msg: FrameLike) -> None:
        """A frame the master sent."""
        self._frame(msg, 0)

    def rx(self, msg: FrameLike) -> None:
        """A frame the master received."""
        self._frame(msg, CAN_FLAG_RX)

    def __call__(self, msg: FrameLike) -> None:
        """A ``can.Notifier`` listener: a received frame."""
        self._frame(msg, CAN_FLAG_RX)

    def _frame(self, msg: FrameLike, flags: int) -> None:
        # the hot path (~6000 frames/s): no allocation for classic frames
        if msg.is_error_frame:
            flags |= CAN_FLAG_ERROR
        if msg.is_remote_frame:
            flags |= CAN_FLAG_REMOTE
        if msg.is_extended_id:
            flags |= CAN_FLAG_EXTENDED
        self._add(msg.arbitration_id & CAN_ID_MAX, flags, msg.dlc & 0xFF, msg.data)

    def _add(self, can_id: int, flags: int, dlc: int, data: bytes | bytearray) -> None:
        if len(data) > 8:
            flags |= CAN_FLAG_TRUNCATED
            data = data[:8]
        with self._lock:
            self._total += 1
            end = self._end
            if end >= self._limit:
                self._dropped += 1
                return
            _PACK_INTO(self._buf, end, self._clock(), can_id, flags, dlc, data)
            self._end = end + _SIZE

    # ------------------------------------------------------------------ attaching to canopen

    def attach(self, network: Any) -> None:
        """Tap a ``canopen.Network`` before it connects: its notifier's frames (received) and
        ``send_message`` (sent: NMT, SDO requests). Raises :class:`LowlevelError` if already connected."""
        if getattr(network, "notifier", None) is not None:
            raise LowlevelError("can tap: attach the tap before the canopen network connects")
        network.listeners.append(self)
        send_message = network.send_message

        def tapped_send_message(can_id: int, data: Any, remote: bool = False) -> None:
            send_message(can_id, data, remote)
            payload = bytes(data)
            flags = (CAN_FLAG_REMOTE if remote else 0) | (CAN_FLAG_EXTENDED if can_id > 0x7FF else 0)
            self._add(can_id & CAN_ID_MAX, flags, len(payload), payload)

        network.send_message = tapped_send_message

    # ------------------------------------------------------------------ draining (the node)

    def drain(self) -> TapBatch:
        """Take every record so far (times relative to :attr:`origin`) and the drop count since the last drain."""
        with self._lock:
            raw = bytes(memoryview(self._buf)[: self._end])
            self._end = 0
            dropped, self._dropped = self._dropped, 0
            self._dropped_total += dropped
            total = self._total
            origin = self.origin
        if origin != 0.0 and raw:
            raw = _shift_times(raw, origin)
        return TapBatch(raw, len(raw) // _SIZE, dropped, total)

    @property
    def pending(self) -> int:
        """Records waiting for :meth:`drain`."""
        return self._end // _SIZE

    @property
    def total(self) -> int:
        """Frames appended since the tap was made, recorded or dropped."""
        return self._total

    @property
    def dropped_total(self) -> int:
        """Frames dropped since the tap was made (drained counts plus those pending)."""
        return self._dropped_total + self._dropped


def _shift_times(raw: bytes, origin: float) -> bytes:
    """``raw`` records with ``origin`` subtracted from each ``t`` (numpy, one pass)."""
    records = np.frombuffer(raw, dtype=_TIME_AND_REST).copy()
    records["t"] -= origin
    return records.tobytes()
