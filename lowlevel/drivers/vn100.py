"""VectorNav VN-100 binary output: packet codec, streaming parser, serial reader.

Packet layout (VN-100 ICD, binary output): sync byte 0xFA, group byte (bit 0 = common group),
one little-endian u16 field mask per selected group, the payload (the selected fields in
bit order, little endian), and a CRC-16 (CCITT, polynomial 0x1021, initial 0, sent big
endian) over everything after the sync byte up to the payload. Running the CRC over the
group byte … CRC yields 0.

This module decodes the common group (group byte 0x01). The packet :func:`encode_vn100`
writes — and that the robot's VN-100 is configured for — selects TimeStartup (bit 0, u64 ns),
Quaternion (bit 4, 4 × f32 x, y, z, w — scalar LAST) and AngularRate (bit 5, 3 × f32 body
rad/s): 42 bytes. Decoded samples carry the quaternion as ``quat_wxyz`` (scalar first, the
project convention).

:class:`Vn100Reader` opens either a serial device (the robot's UART, the HIL's pty) or a
serial-over-TCP server given as ``socket://host:port`` (what a lab's ser2net serves, and the
HIL's ``tcp`` transport), both through pyserial (``serial.serial_for_url``): the same parser
and reader run on either.
"""

from __future__ import annotations

import binascii
import select
import struct
import threading
import time
import urllib.parse
from dataclasses import dataclass, field

import numpy as np
import serial

from lowlevel.drivers.errors import DriverError, Vn100Error

SYNC_BYTE = 0xFA
COMMON_GROUP = 0x01
#: Default baud rate of the robot's VN-100 link.
BAUDRATE = 921600

#: Common group field bit → payload size in bytes (VN-100 ICD, binary group 1).
COMMON_FIELD_SIZES = {
    0: 8,  # TimeStartup, u64 ns
    1: 8,  # TimeGps
    2: 8,  # TimeSyncIn
    3: 12,  # YawPitchRoll, 3 × f32 deg
    4: 16,  # Quaternion, 4 × f32 (x, y, z, w)
    5: 12,  # AngularRate, 3 × f32 rad/s body
    6: 24,  # Position, 3 × f64
    7: 12,  # Velocity, 3 × f32
    8: 12,  # Accel, 3 × f32 m/s²
    9: 24,  # Imu (uncompensated accel + gyro), 6 × f32
    10: 20,  # MagPres, 5 × f32
    11: 28,  # DeltaTheta + DeltaVel, 7 × f32
    12: 2,  # InsStatus, u16
    13: 4,  # SyncInCnt, u32
    14: 8,  # TimeGpsPps
}
FIELD_TIME_STARTUP = 0
FIELD_QUATERNION = 4
FIELD_ANGULAR_RATE = 5
#: The field mask :func:`encode_vn100` writes: TimeStartup | Quaternion | AngularRate.
DEFAULT_FIELDS = (1 << FIELD_TIME_STARTUP) | (1 << FIELD_QUATERNION) | (1 << FIELD_ANGULAR_RATE)

#: Scheme of a serial-over-TCP port (pyserial's ``socket://`` URL handler, e.g. a ser2net server).
SOCKET_SCHEME = "socket"
#: Bytes asked of a socket port per ``recv`` (100 packets of 42 bytes after a stall: a few reads).
SOCKET_READ_CHUNK = 4096
#: Most ``recv`` calls per poll (the rest waits for the next poll).
SOCKET_MAX_READS = 16

_HEADER = struct.Struct("<BBH")
_CRC = struct.Struct(">H")
_U64 = struct.Struct("<Q")
_QUAT = struct.Struct("<4f")
_VEC3 = struct.Struct("<3f")


def crc16_ccitt(data: bytes) -> int:
    """VectorNav's CRC-16 (CCITT polynomial 0x1021, initial value 0, i.e. XMODEM) of ``data``.

    ``binascii.crc_hqx`` computes exactly that in C: ~0.3 µs a packet instead of ~28 µs for the
    byte loop of VectorNav's reference code (800 packets/s on both sides of the HIL).
    """
    return binascii.crc_hqx(data, 0)


def payload_size(fields: int) -> int:
    """Payload bytes of a common-group packet selecting ``fields``."""
    if fields == 0 or fields >> 15:
        raise Vn100Error(f"common group field mask 0x{fields:04X} selects nothing or unknown bits")
    return sum(size for bit, size in COMMON_FIELD_SIZES.items() if fields >> bit & 1)


def packet_size(fields: int) -> int:
    """Total bytes of a common-group packet: sync, group, mask, payload, CRC."""
    return _HEADER.size + payload_size(fields) + _CRC.size


@dataclass(frozen=True)
class Vn100Sample:
    """One decoded packet: attitude (torso/IMU in world, w x y z), body rate (rad/s), time (s)."""

    quat_wxyz: np.ndarray
    angular_rate_body: np.ndarray
    time_startup: float | None = None


def encode_vn100(quat_wxyz: np.ndarray, gyro: np.ndarray, time_startup: float = 0.0) -> bytes:
    """A common-group packet with TimeStartup (s → u64 ns), Quaternion (wxyz → xyzw), AngularRate.

    ``gyro`` is the body angular rate in rad/s. 42 bytes.
    """
    q = np.asarray(quat_wxyz, dtype=float).reshape(4)
    w = np.asarray(gyro, dtype=float).reshape(3)
    if time_startup < 0.0:
        raise Vn100Error(f"time_startup {time_startup} s must be >= 0")
    body = (
        _HEADER.pack(SYNC_BYTE, COMMON_GROUP, DEFAULT_FIELDS)
        + _U64.pack(round(time_startup * 1e9))
        + _QUAT.pack(q[1], q[2], q[3], q[0])
        + _VEC3.pack(*w)
    )
    return body + _CRC.pack(crc16_ccitt(body[1:]))


def decode_vn100(packet: bytes) -> Vn100Sample:
    """Decode one complete common-group packet (CRC checked); raises :class:`Vn100Error`."""
    if len(packet) < _HEADER.size + _CRC.size:
        raise Vn100Error(f"packet of {len(packet)} bytes is too short")
    sync, group, fields = _HEADER.unpack_from(packet)
    if sync != SYNC_BYTE or group != COMMON_GROUP:
        raise Vn100Error(f"expected sync 0xFA and group 0x01, got 0x{sync:02X} 0x{group:02X}")
    if len(packet) != packet_size(fields):
        raise Vn100Error(f"packet of {len(packet)} bytes, field mask 0x{fields:04X} needs {packet_size(fields)}")
    if crc16_ccitt(packet[1:]) != 0:
        raise Vn100Error("CRC mismatch")
    if not (fields >> FIELD_QUATERNION & 1 and fields >> FIELD_ANGULAR_RATE & 1):
        raise Vn100Error(f"field mask 0x{fields:04X} lacks the quaternion or the angular rate")
    offset = _HEADER.size
    time_startup = None
    quat = rate = None
    for bit in range(15):
        if not fields >> bit & 1:
            continue
        if bit == FIELD_TIME_STARTUP:
            time_startup = _U64.unpack_from(packet, offset)[0] * 1e-9
        elif bit == FIELD_QUATERNION:
            x, y, z, w = _QUAT.unpack_from(packet, offset)
            quat = np.array([w, x, y, z])
        elif bit == FIELD_ANGULAR_RATE:
            rate = np.array(_VEC3.unpack_from(packet, offset), dtype=float)
        offset += COMMON_FIELD_SIZES[bit]
    assert quat is not None and rate is not None
    return Vn100Sample(quat_wxyz=quat, angular_rate_body=rate, time_startup=time_startup)


@dataclass
class ParserStats:
    """Counters of a :class:`Vn100Parser`."""

    packets: int = 0
    crc_errors: int = 0
    garbage_bytes: int = 0
    unsupported: int = 0


@dataclass
class Vn100Parser:
    """Streaming parser: feed arbitrary byte chunks, get decoded samples.

    Bytes before a sync byte are skipped (counted as garbage). A candidate packet whose group
    byte or field mask is not decodable, or whose CRC fails, costs only its sync byte: the
    parser resynchronises on the next 0xFA, so a valid packet following garbage is never lost.
    """

    max_buffer: int = 4096
    stats: ParserStats = field(default_factory=ParserStats)
    _buffer: bytearray = field(default_factory=bytearray)

    def feed(self, data: bytes) -> list[Vn100Sample]:
        """Append ``data`` and return every complete, valid sample found."""
        self._buffer.extend(data)
        samples: list[Vn100Sample] = []
        buf = self._buffer
        while True:
            start = buf.find(SYNC_BYTE)
            if start < 0:
                self.stats.garbage_bytes += len(buf)
                buf.clear()
                break
            if start:
                self.stats.garbage_bytes += start
                del buf[:start]
            if len(buf) < _HEADER.size:
                break
            _, group, fields = _HEADER.unpack_from(buf)
            if group != COMMON_GROUP or fields == 0 or fields >> 15:
                self.stats.unsupported += 1
                del buf[:1]
                continue
            size = packet_size(fields)
            if len(buf) < size:
                break
            candidate = bytes(buf[:size])
            if crc16_ccitt(candidate[1:]) != 0:
                self.stats.crc_errors += 1
                del buf[:1]
                continue
            try:
                samples.append(decode_vn100(candidate))
            except Vn100Error:
                self.stats.unsupported += 1
                del buf[:1]
                continue
            self.stats.packets += 1
            del buf[:size]
        if len(buf) > self.max_buffer:
            self.stats.garbage_bytes += len(buf)
            buf.clear()
        return samples


class Vn100ConnectionError(DriverError, ConnectionError):
    """A ``socket://`` VN-100 port could not be connected (refused, unreachable, timed out)."""


def is_socket_url(path: str) -> bool:
    """Whether ``path`` names a serial-over-TCP port (``socket://…``) rather than a device."""
    return path.startswith(f"{SOCKET_SCHEME}://")


def parse_socket_url(url: str) -> tuple[str, int]:
    """``(host, port)`` of ``socket://host:port``; :class:`Vn100Error` for anything else.

    Only the bare form is accepted (no path, no pyserial ``?logging=`` options): the HIL's
    ``tcp`` transport and a ser2net server both take exactly that.
    """
    form = "expected socket://HOST:PORT (e.g. socket://127.0.0.1:29537)"
    parts = urllib.parse.urlsplit(url)
    if parts.scheme != SOCKET_SCHEME or parts.path or parts.query or parts.fragment or parts.username:
        raise Vn100Error(f"VN-100 port {url!r}: {form}")
    try:
        port = parts.port
    except ValueError:
        raise Vn100Error(f"VN-100 port {url!r}: port outside 1..65535; {form}") from None
    if not parts.hostname or port is None or not 1 <= port <= 65535:
        raise Vn100Error(f"VN-100 port {url!r}: {form}")
    return parts.hostname, port


def open_vn100_port(path: str, baudrate: int = BAUDRATE, timeout: float = 0.01) -> serial.SerialBase:
    """The pyserial port of ``path``: a device (``timeout`` s per blocking read) or ``socket://host:port``.

    A socket port is opened non-blocking (timeout 0; :class:`Vn100Reader` waits with ``select``
    itself) and the baud rate is ignored, as on any serial-over-TCP link.

    Raises:
        Vn100Error: ``path`` looks like a URL but is not ``socket://host:port``.
        Vn100ConnectionError: nothing accepted the TCP connection (start the server: ``archer hil``).
        serial.SerialException: the device could not be opened (an ``OSError``).
    """
    if "://" not in path:
        return serial.Serial(path, baudrate, timeout=timeout)
    host, port = parse_socket_url(path)
    try:
        return serial.serial_for_url(f"{SOCKET_SCHEME}://{host}:{port}", baudrate=baudrate, timeout=0.0)
    except serial.SerialException as exc:
        cause = exc.__context__
        if isinstance(cause, ConnectionRefusedError):
            raise Vn100ConnectionError(
                f"VN-100 port {path}: connection refused, nothing listens on {host}:{port} "
                '(start `archer hil` with hil.imu.transport = "tcp" on that port, configs/hil.toml)'
            ) from exc
        raise Vn100ConnectionError(f"VN-100 port {path}: cannot connect: {cause or exc}") from exc


class Vn100Reader:
    """Reads a VN-100 on a serial port (pyserial; a pty works) or a ``socket://host:port``
    serial-over-TCP server (:func:`open_vn100_port`) and keeps the latest sample.

    :meth:`poll` is non-blocking (reads what the port has); :meth:`start` runs a reader thread
    that blocks on the port with ``timeout`` s. :meth:`latest` returns the last sample and the
    ``time.monotonic()`` at which it was read. A socket whose server closed it raises
    ``serial.SerialException`` (an ``OSError``) from :meth:`poll` / :meth:`read`, like a vanished device.
    """

    def __init__(self, path: str, baudrate: int = BAUDRATE, timeout: float = 0.01):
        self.path = path
        self.timeout = timeout
        self._socket = is_socket_url(path)
        self._port = open_vn100_port(path, baudrate, timeout)
        self._port.reset_input_buffer()  # what queued before the open is stale (the HIL's pty: up to ~1.5 s)
        self.parser = Vn100Parser()
        self._lock = threading.Lock()
        self._latest: tuple[Vn100Sample, float] | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def poll(self) -> list[Vn100Sample]:
        """Decode whatever bytes are waiting on the port (never blocks)."""
        if self._socket:
            return self._consume(self._read_socket())
        waiting = self._port.in_waiting
        return self._consume(self._port.read(waiting) if waiting else b"")

    def read(self) -> list[Vn100Sample]:
        """Block up to the port timeout for at least one byte, then decode what is waiting."""
        if self._socket:
            readable, _, _ = select.select([self._port.fileno()], [], [], self.timeout)
            return self._consume(self._read_socket() if readable else b"")
        data = self._port.read(max(1, self._port.in_waiting))
        return self._consume(data)

    def _read_socket(self) -> bytes:
        """What the socket port holds now (non-blocking; pyserial's ``in_waiting`` only says 0 or 1)."""
        chunks = [self._port.read(SOCKET_READ_CHUNK)]
        while len(chunks[-1]) == SOCKET_READ_CHUNK and len(chunks) < SOCKET_MAX_READS:
            chunks.append(self._port.read(SOCKET_READ_CHUNK))
        return b"".join(chunks)

    def _consume(self, data: bytes) -> list[Vn100Sample]:
        samples = self.parser.feed(data) if data else []
        if samples:
            with self._lock:
                self._latest = (samples[-1], time.monotonic())
        return samples

    def latest(self) -> tuple[Vn100Sample, float] | None:
        """(sample, monotonic receive time) of the newest packet, or None before the first."""
        with self._lock:
            return self._latest

    def start(self) -> None:
        """Read the port in a daemon thread until :meth:`close`."""
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name="vn100-reader", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.read()
            except (serial.SerialException, OSError):
                if self._stop.is_set():
                    return
                raise

    def close(self) -> None:
        """Stop the thread (if any) and close the port."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        self._port.close()

    def __enter__(self) -> Vn100Reader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
