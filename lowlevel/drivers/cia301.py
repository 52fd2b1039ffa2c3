"""CANopen (CiA 301) frames as pure functions: build and parse, no I/O.

COB-IDs (11-bit, predefined connection set): NMT 0x000, SYNC 0x080, EMCY 0x080 + node,
TPDO1..4 0x180/0x280/0x380/0x480 + node, RPDO1..4 0x200/0x300/0x400/0x500 + node,
SDO server → client 0x580 + node, client → server 0x600 + node, heartbeat 0x700 + node.
All multi-byte fields are little endian. Parsers raise :class:`FrameError` on a frame whose
length or command byte does not fit its protocol.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

import can

from lowlevel.drivers.errors import FrameError

NMT_COB_ID = 0x000
SYNC_COB_ID = 0x080
EMCY_BASE = 0x080
SDO_TX_BASE = 0x580
SDO_RX_BASE = 0x600
HEARTBEAT_BASE = 0x700
TPDO_BASES = (0x180, 0x280, 0x380, 0x480)
RPDO_BASES = (0x200, 0x300, 0x400, 0x500)

#: COB-ID bit 31: the PDO / EMCY / SYNC object is not valid (disabled).
COB_ID_INVALID = 0x8000_0000
#: COB-ID bit 30 of a PDO: no RTR allowed.
COB_ID_NO_RTR = 0x4000_0000
#: COB-ID bit 29: 29-bit identifier.
COB_ID_EXTENDED = 0x2000_0000

_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_SDO = struct.Struct("<BHB4s")
_EMCY = struct.Struct("<HB5s")


class NmtCommand(IntEnum):
    """NMT command specifiers (byte 0 of a 0x000 frame)."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(IntEnum):
    """NMT states as carried in heartbeat byte 0 (0x00 is the boot-up message)."""

    BOOTUP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


#: 0x1010 "store parameters": the ASCII "save" written little-endian (CiA 301 §7.5.2.13).
SAVE_SIGNATURE = 0x65766173


class SdoAbortCode(IntEnum):
    """SDO abort codes (CiA 301 table 22) this project produces or understands."""

    TOGGLE_BIT = 0x0503_0000
    TIMEOUT = 0x0504_0000
    UNKNOWN_COMMAND = 0x0504_0001
    UNSUPPORTED_ACCESS = 0x0601_0000
    WRITE_ONLY = 0x0601_0001
    READ_ONLY = 0x0601_0002
    NO_OBJECT = 0x0602_0000
    NOT_MAPPABLE = 0x0604_0041
    PDO_LENGTH_EXCEEDED = 0x0604_0042
    LENGTH_MISMATCH = 0x0607_0010
    LENGTH_TOO_HIGH = 0x0607_0012
    LENGTH_TOO_LOW = 0x0607_0013
    NO_SUBINDEX = 0x0609_0011
    VALUE_RANGE = 0x0609_0030
    VALUE_TOO_HIGH = 0x0609_0031
    VALUE_TOO_LOW = 0x0609_0032
    GENERAL = 0x0800_0000
    DEVICE_STATE = 0x0800_0022


def _frame(cob_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)


def _check_node(node: int, *, allow_broadcast: bool = False) -> None:
    low = 0 if allow_broadcast else 1
    if not low <= node <= 127:
        raise FrameError(f"node id {node} outside {low}..127")


# --- NMT ------------------------------------------------------------------------------------


def nmt_frame(command: NmtCommand | int, node: int = 0) -> can.Message:
    """NMT command frame (COB 0x000, 2 bytes: command specifier, node id; node 0 = all)."""
    _check_node(node, allow_broadcast=True)
    return _frame(NMT_COB_ID, bytes((int(command), node)))


def parse_nmt(msg: can.Message) -> tuple[NmtCommand, int]:
    """(command, node) of an NMT frame; node 0 addresses every node."""
    if msg.arbitration_id != NMT_COB_ID or msg.dlc != 2:
        raise FrameError(f"NMT frame must be COB 0x000 with 2 bytes, got 0x{msg.arbitration_id:03X} dlc {msg.dlc}")
    try:
        command = NmtCommand(msg.data[0])
    except ValueError as exc:
        raise FrameError(f"unknown NMT command 0x{msg.data[0]:02X}") from exc
    node = msg.data[1]
    if node > 127:
        raise FrameError(f"NMT node id {node} outside 0..127")
    return command, node


# --- SYNC, heartbeat, EMCY --------------------------------------------------------------------


def sync_frame(counter: int | None = None, cob_id: int = SYNC_COB_ID) -> can.Message:
    """SYNC frame: no data, or one counter byte 1..240 (when 0x1019 is set)."""
    if counter is None:
        return _frame(cob_id, b"")
    if not 1 <= counter <= 240:
        raise FrameError(f"SYNC counter {counter} outside 1..240")
    return _frame(cob_id, bytes((counter,)))


def heartbeat_frame(node: int, state: NmtState | int) -> can.Message:
    """Heartbeat (or boot-up with state 0x00): COB 0x700 + node, 1 byte NMT state."""
    _check_node(node)
    return _frame(HEARTBEAT_BASE + node, bytes((int(state),)))


def parse_heartbeat(msg: can.Message) -> tuple[int, NmtState]:
    """(node, state) of a heartbeat / boot-up frame."""
    node = msg.arbitration_id - HEARTBEAT_BASE
    if not 1 <= node <= 127 or msg.dlc != 1:
        raise FrameError(f"heartbeat must be COB 0x701..0x77F with 1 byte, got 0x{msg.arbitration_id:03X}")
    try:
        state = NmtState(msg.data[0] & 0x7F)
    except ValueError as exc:
        raise FrameError(f"unknown NMT state 0x{msg.data[0]:02X} in heartbeat of node {node}") from exc
    return node, state


@dataclass(frozen=True)
class Emcy:
    """An emergency message: error code (0x603F / CiA 301 table 21), error register 0x1001."""

    node: int
    code: int
    register: int
    vendor: bytes


def emcy_frame(node: int, code: int, register: int, vendor: bytes = bytes(5), cob_id: int | None = None) -> can.Message:
    """EMCY frame: COB 0x080 + node (or ``cob_id``), u16 code, u8 error register, 5 vendor bytes."""
    _check_node(node)
    if len(vendor) != 5:
        raise FrameError(f"EMCY vendor field must be 5 bytes, got {len(vendor)}")
    return _frame(EMCY_BASE + node if cob_id is None else cob_id, _EMCY.pack(code, register, vendor))


def parse_emcy(msg: can.Message) -> Emcy:
    """Decode an EMCY frame (COB 0x081..0x0FF, 8 bytes)."""
    node = msg.arbitration_id - EMCY_BASE
    if not 1 <= node <= 127 or msg.dlc != 8:
        raise FrameError(f"EMCY must be COB 0x081..0x0FF with 8 bytes, got 0x{msg.arbitration_id:03X} dlc {msg.dlc}")
    code, register, vendor = _EMCY.unpack(bytes(msg.data))
    return Emcy(node, code, register, vendor)


# --- SDO --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class InitiateDownload:
    """Client wants to write ``index:sub``; expedited carries the data, else ``size`` (or None)."""

    index: int
    sub: int
    expedited: bool
    size: int | None
    data: bytes


@dataclass(frozen=True)
class DownloadSegment:
    """One segment (≤ 7 bytes) of a segmented write."""

    toggle: int
    last: bool
    data: bytes


@dataclass(frozen=True)
class InitiateUpload:
    """Client wants to read ``index:sub``."""

    index: int
    sub: int


@dataclass(frozen=True)
class UploadSegment:
    """Client asks for the next segment of a segmented read."""

    toggle: int


@dataclass(frozen=True)
class AbortTransfer:
    """Client aborts the transfer of ``index:sub`` with ``code``."""

    index: int
    sub: int
    code: int


SdoRequest = InitiateDownload | DownloadSegment | InitiateUpload | UploadSegment | AbortTransfer


class SdoRequestError(FrameError):
    """An SDO request that must be answered with the abort ``code`` for ``index:sub``."""

    def __init__(self, message: str, code: SdoAbortCode, index: int = 0, sub: int = 0):
        super().__init__(message)
        self.code = code
        self.index = index
        self.sub = sub


def parse_sdo_request(data: bytes) -> SdoRequest:
    """Decode the 8 data bytes of an SDO client → server frame (COB 0x600 + node).

    Block transfers (ccs 5, 6) and unknown command specifiers raise :class:`SdoRequestError`
    with 0x05040001 (the server answers with that abort).
    """
    if len(data) != 8:
        index, sub = (_U16.unpack_from(data, 1)[0], data[3]) if len(data) >= 4 else (0, 0)
        raise SdoRequestError(f"SDO request must be 8 bytes, got {len(data)}", SdoAbortCode.UNKNOWN_COMMAND, index, sub)
    command = data[0]
    ccs = command >> 5
    if ccs == 0:
        unused = (command >> 1) & 0x07
        return DownloadSegment(toggle=(command >> 4) & 1, last=bool(command & 1), data=bytes(data[1 : 8 - unused]))
    if ccs == 3:
        return UploadSegment(toggle=(command >> 4) & 1)
    _, index, sub, payload = _SDO.unpack(bytes(data))
    if ccs == 1:
        expedited = bool(command & 0x02)
        size_indicated = bool(command & 0x01)
        if expedited:
            size = 4 - ((command >> 2) & 0x03) if size_indicated else None
            return InitiateDownload(index, sub, True, size, payload[: size if size is not None else 4])
        size = _U32.unpack(payload)[0] if size_indicated else None
        return InitiateDownload(index, sub, False, size, b"")
    if ccs == 2:
        return InitiateUpload(index, sub)
    if ccs == 4:
        return AbortTransfer(index, sub, _U32.unpack(payload)[0])
    raise SdoRequestError(f"unsupported SDO command specifier {ccs}", SdoAbortCode.UNKNOWN_COMMAND, index, sub)


def sdo_abort_frame(node: int, index: int, sub: int, code: int) -> can.Message:
    """Abort (server → client, COB 0x580 + node): 0x80, index, sub, u32 abort code."""
    return _frame(SDO_TX_BASE + node, _SDO.pack(0x80, index, sub, _U32.pack(code)))


def sdo_download_response(node: int, index: int, sub: int) -> can.Message:
    """Initiate download response (scs 3): 0x60, index, sub, 0."""
    return _frame(SDO_TX_BASE + node, _SDO.pack(0x60, index, sub, bytes(4)))


def sdo_download_segment_response(node: int, toggle: int) -> can.Message:
    """Download segment response (scs 1) echoing the toggle bit."""
    return _frame(SDO_TX_BASE + node, bytes((0x20 | (toggle << 4),)) + bytes(7))


def sdo_upload_expedited(node: int, index: int, sub: int, data: bytes) -> can.Message:
    """Expedited upload response carrying 1..4 bytes (size indicated)."""
    if not 1 <= len(data) <= 4:
        raise FrameError(f"expedited upload carries 1..4 bytes, got {len(data)}")
    command = 0x43 | ((4 - len(data)) << 2)
    return _frame(SDO_TX_BASE + node, _SDO.pack(command, index, sub, data.ljust(4, b"\x00")))


def sdo_upload_segmented(node: int, index: int, sub: int, size: int) -> can.Message:
    """Initiate upload response for a segmented transfer of ``size`` bytes (0x41, size)."""
    return _frame(SDO_TX_BASE + node, _SDO.pack(0x41, index, sub, _U32.pack(size)))


def sdo_upload_segment(node: int, toggle: int, chunk: bytes, last: bool) -> can.Message:
    """Upload segment response (scs 0) with ≤ 7 bytes."""
    if len(chunk) > 7:
        raise FrameError(f"an SDO segment carries at most 7 bytes, got {len(chunk)}")
    command = (toggle << 4) | ((7 - len(chunk)) << 1) | int(last)
    return _frame(SDO_TX_BASE + node, bytes((command,)) + chunk.ljust(7, b"\x00"))


# --- PDO mapping ------------------------------------------------------------------------------


@dataclass(frozen=True)
class MapEntry:
    """One PDO mapping entry (0x16xx / 0x1Axx sub ≥ 1): u32 = index << 16 | sub << 8 | bits."""

    index: int
    sub: int
    bits: int

    @classmethod
    def decode(cls, value: int) -> MapEntry:
        return cls((value >> 16) & 0xFFFF, (value >> 8) & 0xFF, value & 0xFF)

    def encode(self) -> int:
        return (self.index << 16) | (self.sub << 8) | self.bits
