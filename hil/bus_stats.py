"""Bus statistics: the bits a classical CAN frame occupies on the wire (exact bit stuffing) and
the frame/bit counters that give the bus load as a fraction of the bitrate. Pure; the server
(:mod:`hil.socketcand`) updates a :class:`BusStats` under its bus lock.
"""

from __future__ import annotations

import collections
import functools
import re
from dataclasses import dataclass

import can

#: Bit rate (bit/s) the bus load is a fraction of, unless told otherwise.
DEFAULT_BITRATE = 1_000_000


def _bits(value: int, width: int) -> list[int]:
    return [(value >> (width - 1 - i)) & 1 for i in range(width)]


def _crc15(bits: list[int]) -> int:
    crc = 0
    for bit in bits:
        feedback = bit ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if feedback:
            crc ^= 0x4599
    return crc


def _stuff_bits(bits: list[int]) -> int:
    count, run, previous = 0, 1, bits[0]
    for bit in bits[1:]:
        if bit == previous:
            run += 1
        else:
            run, previous = 1, bit
        if run == 5:
            count += 1
            run, previous = 1, 1 - bit
    return count


def frame_bits(msg: can.Message) -> int:
    """Bits ``msg`` occupies on a classical CAN bus, with its exact stuff bits.

    SOF, arbitration, control, data and CRC-15 are stuffed; CRC delimiter, ACK (2), EOF (7)
    and the 3-bit interframe space are not. An 8-byte 11-bit frame takes 111..135 bits.
    Error frames count as 14 dominant + 8 delimiter + 3 IFS bits.
    """
    if msg.is_error_frame:
        return 25
    return _data_frame_bits(msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.dlc, bytes(msg.data))


def _crc15_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 7
        for _ in range(8):
            crc = ((crc << 1) ^ 0x4599) if crc & 0x4000 else crc << 1
        table.append(crc & 0x7FFF)
    return tuple(table)


_CRC15_TABLE = _crc15_table()
#: Runs of ≥ 4 equal bits: the only ones that can hold a stuff bit (4 with a carried stuff bit).
_LONG_RUNS = re.compile(r"0{4,}|1{4,}")


@functools.lru_cache(maxsize=4096)
def _data_frame_bits(arbitration_id: int, extended: bool, remote: bool, dlc: int, data: bytes) -> int:
    """:func:`frame_bits` of a data or remote frame: the stuffed part as one integer, its CRC-15
    a byte at a time from a table and the stuff bits counted per run of equal bits (a run of
    ``L`` bits right after a stuff bit of its value, ``c`` = 1, holds ``(L + c) // 5`` stuff bits
    and passes one on when that divides exactly; runs shorter than 4 hold none). ~5 µs a frame
    instead of ~20 µs bit by bit (:func:`_reference_frame_bits`, the definition); memoized, as
    SYNCs and heartbeats repeat (TPDO and RPDO payloads mostly do not)."""
    rtr = int(remote)
    if extended:
        ident = arbitration_id & 0x1FFF_FFFF
        value = ((((ident >> 18) << 2 | 0b11) << 18 | (ident & 0x3FFFF)) << 3) | rtr << 2
        nbits = 35
    else:
        value = ((arbitration_id & 0x7FF) << 3) | rtr << 2
        nbits = 15
    value = value << 4 | (dlc & 0xF)
    nbits += 4
    if not rtr:
        payload = data[:dlc]
        value = value << (8 * len(payload)) | int.from_bytes(payload, "big")
        nbits += 8 * len(payload)
    crc = 0
    lead = nbits % 8
    for i in range(lead):
        feedback = ((value >> (nbits - 1 - i)) & 1) ^ ((crc >> 14) & 1)
        crc = ((crc << 1) & 0x7FFF) ^ (0x4599 if feedback else 0)
    for byte in (value & ((1 << (nbits - lead)) - 1)).to_bytes((nbits - lead) // 8, "big"):
        crc = ((crc << 8) & 0x7FFF) ^ _CRC15_TABLE[((crc >> 7) ^ byte) & 0xFF]
    count = carry = end = 0
    for run in _LONG_RUNS.finditer(f"{value:0{nbits}b}{crc:015b}"):
        length = run.end() - run.start() + (carry if run.start() == end else 0)
        count += length // 5
        carry = 1 if length % 5 == 0 else 0
        end = run.end()
    return nbits + 15 + count + 1 + 2 + 7 + 3


def _reference_frame_bits(arbitration_id: int, extended: bool, remote: bool, dlc: int, data: bytes) -> int:
    """:func:`frame_bits` bit by bit, as the standard defines it (tests compare the fast one)."""
    rtr = int(remote)
    if extended:
        ident = arbitration_id & 0x1FFF_FFFF
        head = [0, *_bits(ident >> 18, 11), 1, 1, *_bits(ident & 0x3FFFF, 18), rtr, 0, 0]
    else:
        head = [0, *_bits(arbitration_id & 0x7FF, 11), rtr, 0, 0]
    bits = head + _bits(dlc, 4)
    if not rtr:
        for byte in data[:dlc]:
            bits += _bits(byte, 8)
    bits += _bits(_crc15(bits), 15)
    return len(bits) + _stuff_bits(bits) + 1 + 2 + 7 + 3


@dataclass(frozen=True)
class BusStatsSnapshot:
    """Totals since start and the load over the last ``window`` seconds (fraction of the bitrate)."""

    frames: int
    error_frames: int
    bits: int
    elapsed: float
    load_fraction: float
    window_load_fraction: float
    garbage_elements: int
    clients: int


class BusStats:
    """Frame and bit counters; not thread-safe (the server updates it under its bus lock)."""

    def __init__(self, bitrate: int = DEFAULT_BITRATE, window: float = 1.0):
        self.bitrate = bitrate
        self.window = window
        self.frames = 0
        self.error_frames = 0
        self.bits = 0
        self._t0: float | None = None
        self._recent: collections.deque[tuple[float, int]] = collections.deque()
        self._recent_bits = 0

    def record(self, msg: can.Message, now: float) -> None:
        """Count ``msg`` seen at monotonic time ``now`` (s)."""
        bits = frame_bits(msg)
        if self._t0 is None:
            self._t0 = now
        self.frames += 1
        self.error_frames += int(msg.is_error_frame)
        self.bits += bits
        self._recent.append((now, bits))
        self._recent_bits += bits
        self._expire(now)

    def _expire(self, now: float) -> None:
        while self._recent and self._recent[0][0] < now - self.window:
            self._recent_bits -= self._recent.popleft()[1]

    def snapshot(self, now: float, *, garbage: int = 0, clients: int = 0) -> BusStatsSnapshot:
        """Counters at monotonic time ``now``."""
        self._expire(now)
        elapsed = 0.0 if self._t0 is None else now - self._t0
        load = self.bits / (self.bitrate * elapsed) if elapsed > 0 else 0.0
        window = min(self.window, elapsed) if elapsed > 0 else self.window
        return BusStatsSnapshot(
            frames=self.frames,
            error_frames=self.error_frames,
            bits=self.bits,
            elapsed=elapsed,
            load_fraction=load,
            window_load_fraction=self._recent_bits / (self.bitrate * window),
            garbage_elements=garbage,
            clients=clients,
        )
