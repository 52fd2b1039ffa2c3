"""The ``lowlevel/can`` batch: CAN frames packed as base64 records (:mod:`core.messages` re-exports it)."""

from __future__ import annotations

import base64
import binascii
import math
import struct
from typing import Annotated, Any, NamedTuple

import msgspec

from core.wire_base import (
    Message,
    NonEmptyStr,
    NonNegInt,
    _fail,
    _int_range,
)

# --------------------------------------------------------------------------- CAN frames

#: One record of :attr:`CanFrames.records`, little-endian, 24 bytes: ``t`` f64 (offset 0),
#: ``id`` u32 (8), ``flags`` u8 (12), ``dlc`` u8 (13), two zero bytes (14), ``data`` 8 bytes (16).
CAN_RECORD = struct.Struct("<dIBB2x8s")
#: Bytes per record.
CAN_RECORD_SIZE = CAN_RECORD.size
#: ``flags`` bit: the master received the frame (clear: the master sent it).
CAN_FLAG_RX = 0x01
#: ``flags`` bit: an error frame (``id`` holds the SocketCAN error class bits).
CAN_FLAG_ERROR = 0x02
#: ``flags`` bit: a remote transmission request (no data; ``dlc`` the length requested).
CAN_FLAG_REMOTE = 0x04
#: ``flags`` bit: a 29-bit (extended) identifier.
CAN_FLAG_EXTENDED = 0x08
#: ``flags`` bit: the frame carried more than 8 data bytes (CAN FD); only the first 8 are kept.
CAN_FLAG_TRUNCATED = 0x10
#: Every defined ``flags`` bit.
CAN_FLAGS_MASK = 0x1F
#: Largest number of records in one :class:`CanFrames`.
CAN_FRAMES_MAX = 65536
#: Largest 29-bit CAN identifier (error frames may set the class bits up to 0x1FFFFFFF too).
CAN_ID_MAX = 0x1FFF_FFFF
_BASE64 = r"^[A-Za-z0-9+/]*={0,2}$"


class CanFrame(NamedTuple):
    """One decoded record of :class:`CanFrames` (``data`` the frame's bytes, at most 8)."""

    t: float
    arbitration_id: int
    rx: bool
    error: bool
    remote: bool
    extended: bool
    dlc: int
    data: bytes


class CanFrames(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """A batch of the CAN frames the lowlevel's CANopen master sent and received (topic ``lowlevel/can``).

    ``t`` robot time s the batch was taken; ``seq`` the batch number (1, 2, ...: a gap is a
    batch lost on the wire); ``channel`` the CAN channel ("can0"); ``count`` frames in
    ``records``; ``records`` those frames, oldest first, as the base64 (RFC 4648, padded) of
    ``count`` packed records of 24 bytes (:data:`CAN_RECORD`, little-endian):

    ======  ========  ====================================================================
    offset  type      field
    ======  ========  ====================================================================
    0       f64       ``t`` robot time s the frame was sent / received (commissioning
                      happens before robot time 0: negative)
    8       u32       ``id`` arbitration id (11 or 29 bits; error frames: the error class)
    12      u8        ``flags``: bit 0 received (clear: sent by the master), 1 error frame,
                      2 remote request, 3 extended id, 4 more than 8 data bytes (truncated)
    13      u8        ``dlc`` data length
    14      2 bytes   zero
    16      8 bytes   ``data``, zero-padded (the first ``min(dlc, 8)`` bytes are the frame's)
    ======  ========  ====================================================================

    ``dropped`` frames lost since the previous batch because the master's buffer was full;
    ``total`` frames the master has seen (recorded or dropped) up to this batch, so a
    recording missing batches shows ``sum(count) + sum(dropped) < total`` of the last one.
    Decode the records with :meth:`frames`.
    """

    channel: NonEmptyStr = "can0"
    count: Annotated[int, msgspec.Meta(ge=0, le=CAN_FRAMES_MAX)]
    records: Annotated[str, msgspec.Meta(pattern=_BASE64, max_length=4 * ((CAN_FRAMES_MAX * CAN_RECORD_SIZE + 2) // 3))]
    dropped: NonNegInt = 0
    total: NonNegInt = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.channel:
            raise _fail("$.channel", "must not be empty")
        _int_range("$.count", self.count, 0, CAN_FRAMES_MAX)
        _int_range("$.dropped", self.dropped, 0)
        _int_range("$.total", self.total, 0)
        expected = 4 * ((self.count * CAN_RECORD_SIZE + 2) // 3)
        if len(self.records) != expected:
            raise _fail(
                "$.records",
                f"must be the base64 of {self.count} records of {CAN_RECORD_SIZE} bytes "
                f"({expected} characters), got {len(self.records)} characters",
            )
        if self.total < self.count + self.dropped:
            raise _fail("$.total", f"must be >= count + dropped ({self.count + self.dropped}), got {self.total}")

    @classmethod
    def pack(cls, raw: bytes | bytearray | memoryview, **fields: Any) -> CanFrames:
        """A batch of the packed records ``raw`` (a multiple of :data:`CAN_RECORD_SIZE` bytes); ``fields`` the rest."""
        if len(raw) % CAN_RECORD_SIZE:
            raise _fail("$.records", f"{len(raw)} bytes is not a whole number of {CAN_RECORD_SIZE}-byte records")
        return cls(count=len(raw) // CAN_RECORD_SIZE, records=base64.b64encode(raw).decode("ascii"), **fields)

    def raw(self) -> bytes:
        """The packed records (``count`` × :data:`CAN_RECORD_SIZE` bytes); :class:`WireError` if they are not."""
        try:
            raw = base64.b64decode(self.records, validate=True)
        except (binascii.Error, ValueError) as exc:
            raise _fail("$.records", f"not valid base64: {exc}") from None
        if len(raw) != self.count * CAN_RECORD_SIZE:
            raise _fail(
                "$.records",
                f"must hold {self.count} records of {CAN_RECORD_SIZE} bytes ({self.count * CAN_RECORD_SIZE} bytes), "
                f"got {len(raw)} bytes (padded base64?)",
            )
        return raw

    def frames(self) -> list[CanFrame]:
        """The decoded records, oldest first. Raises :class:`WireError` on an undefined flag or a bad value."""
        out = []
        for i, (t, can_id, flags, dlc, data) in enumerate(CAN_RECORD.iter_unpack(self.raw())):
            if flags & ~CAN_FLAGS_MASK:
                raise _fail(f"$.records[{i}].flags", f"undefined bits 0x{flags & ~CAN_FLAGS_MASK:02X}")
            if not math.isfinite(t):
                raise _fail(f"$.records[{i}].t", f"must be finite, got {t!r}")
            if can_id > CAN_ID_MAX:
                raise _fail(f"$.records[{i}].id", f"must be <= 0x{CAN_ID_MAX:X}, got 0x{can_id:X}")
            remote = bool(flags & CAN_FLAG_REMOTE)
            out.append(
                CanFrame(
                    t=t,
                    arbitration_id=can_id,
                    rx=bool(flags & CAN_FLAG_RX),
                    error=bool(flags & CAN_FLAG_ERROR),
                    remote=remote,
                    extended=bool(flags & CAN_FLAG_EXTENDED),
                    dlc=dlc,
                    data=b"" if remote else data[: min(dlc, 8)],
                )
            )
        return out
