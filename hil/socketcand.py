"""A socketcand-protocol CAN bus server on 127.0.0.1, with in-process taps.

Any python-can ``socketcand`` client joins with
``can.Bus(interface="socketcand", host="127.0.0.1", port=PORT, channel="can0")``. The server
is the bus: a frame sent by one endpoint (TCP client or in-process :class:`TapBus`) is
delivered, in one global order, to every *other* endpoint — like SocketCAN without
``recv_own_msgs``.

Protocol (socketcand, rawmode subset), one ``< … >`` element per command:

- server → client on connect ``< hi >``; client ``< open CHANNEL >`` → ``< ok >``; client
  ``< rawmode >`` → ``< ok >``; ``< echo >`` → ``< echo >``;
- client → server ``< send ID DLC B0 B1 … >`` (hex; 1–3 id digits = 11-bit, 4–8 = 29-bit);
- server → client ``< frame ID SEC.USEC HEXDATA >`` (3 id digits for 11-bit, 8 for 29-bit)
  and ``< error CLASS SEC.USEC >`` for error frames.

Malformed elements are ignored and counted; a client that disconnects or cannot keep up
(send timeout) is dropped without affecting the others. Frames for a client are queued and
written once per I/O round (:meth:`SocketcandServer.poll`): the TPDOs the drives send in answer
to a SYNC leave in one TCP segment. The server runs its own I/O thread, or (``start(io_thread=False)``)
the caller's loop calls :meth:`~SocketcandServer.poll` — the HIL plant does, in its one real-time
thread. Statistics count frames and bits on
the wire (exact bit stuffing, 1 Mbit/s by default) to give the bus load.

Pure functions: :func:`parse_line`, :func:`format_frame`, :func:`frame_bits`, :class:`LineSplitter`.
"""

from __future__ import annotations

import collections
import functools
import logging
import queue
import re
import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from hil.errors import HilError, ProtocolError

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 29536
DEFAULT_CHANNEL = "can0"
DEFAULT_BITRATE = 1_000_000
#: Longest protocol element accepted (a full ``< send 1FFFFFFF 8 ff … >`` is 44 characters).
MAX_ELEMENT = 200
#: SocketCAN error class for bus-off (linux/can/error.h CAN_ERR_BUSOFF).
CAN_ERR_BUSOFF = 0x040


# --- protocol: pure functions -----------------------------------------------------------------


@dataclass(frozen=True)
class Open:
    """``< open CHANNEL >``."""

    channel: str


@dataclass(frozen=True)
class Mode:
    """``< rawmode >``, ``< bcmmode >``, ``< controlmode >``, ``< isotpmode >``."""

    name: str


@dataclass(frozen=True)
class Echo:
    """``< echo >`` (keep-alive)."""


@dataclass(frozen=True)
class Send:
    """``< send ID DLC DATA… >``: a frame to put on the bus."""

    message: can.Message


Command = Open | Mode | Echo | Send

_MODES = ("rawmode", "bcmmode", "controlmode", "isotpmode")


def _hex(token: str, what: str) -> int:
    try:
        return int(token, 16)
    except ValueError as exc:
        raise ProtocolError(f"{what} {token!r} is not hexadecimal") from exc


def parse_line(line: bytes) -> Command:
    """Parse one ``< … >`` element into a command; raises :class:`ProtocolError` if malformed."""
    try:
        text = line.decode("ascii").strip()
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"non-ASCII element {line[:40]!r}") from exc
    if not (text.startswith("<") and text.endswith(">")):
        raise ProtocolError(f"element {text[:40]!r} is not enclosed in < >")
    tokens = text[1:-1].split()
    if not tokens:
        raise ProtocolError("empty element")
    verb, args = tokens[0], tokens[1:]
    if verb == "open":
        if len(args) != 1:
            raise ProtocolError(f"open takes one channel name, got {args}")
        return Open(args[0])
    if verb in _MODES:
        if args:
            raise ProtocolError(f"{verb} takes no argument, got {args}")
        return Mode(verb)
    if verb == "echo":
        return Echo()
    if verb == "send":
        return Send(_parse_send(args))
    raise ProtocolError(f"unknown command {verb!r}")


def _parse_send(args: list[str]) -> can.Message:
    if len(args) < 2:
        raise ProtocolError(f"send needs an id and a dlc, got {args}")
    id_token, dlc_token, data_tokens = args[0], args[1], args[2:]
    if not 1 <= len(id_token) <= 8:
        raise ProtocolError(f"can id {id_token!r} must have 1..8 hex digits")
    can_id = _hex(id_token, "can id")
    extended = len(id_token) > 3
    if (not extended and can_id > 0x7FF) or can_id > 0x1FFF_FFFF:
        raise ProtocolError(f"can id {id_token} out of range for a {'29' if extended else '11'}-bit id")
    dlc = _hex(dlc_token, "dlc")
    if dlc > 8:
        raise ProtocolError(f"dlc {dlc} > 8")
    if len(data_tokens) != dlc:
        raise ProtocolError(f"dlc {dlc} but {len(data_tokens)} data bytes")
    data = bytearray()
    for token in data_tokens:
        if not 1 <= len(token) <= 2:
            raise ProtocolError(f"data byte {token!r} must have 1..2 hex digits")
        data.append(_hex(token, "data byte"))
    return can.Message(arbitration_id=can_id, is_extended_id=extended, dlc=dlc, data=data)


def _stamp(timestamp: float) -> str:
    seconds = int(timestamp)
    micros = round((timestamp - seconds) * 1e6)
    if micros >= 1_000_000:
        seconds, micros = seconds + 1, micros - 1_000_000
    return f"{seconds}.{micros:06d}"


def format_frame(msg: can.Message) -> bytes:
    """The server → client element for ``msg`` (``< frame … >`` or ``< error … >``).

    An empty payload keeps the two spaces python-can's parser needs (``< frame 123 t  >``).
    """
    stamp = _stamp(msg.timestamp)
    if msg.is_error_frame:
        return f"< error {msg.arbitration_id & 0x1FFF_FFFF:03X} {stamp} >".encode("ascii")
    can_id = f"{msg.arbitration_id & 0x1FFF_FFFF:08X}" if msg.is_extended_id else f"{msg.arbitration_id & 0x7FF:03X}"
    data = bytes(msg.data[: msg.dlc]).hex().upper()
    return f"< frame {can_id} {stamp} {data} >".encode("ascii")


def format_send(msg: can.Message) -> bytes:
    """The client → server element for ``msg`` (what python-can's socketcand client sends)."""
    can_id = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    data = " ".join(f"{b:x}" for b in msg.data[: msg.dlc])
    return f"< send {can_id} {msg.dlc:X} {data} >".encode("ascii")


class LineSplitter:
    """Splits a TCP byte stream into ``< … >`` elements.

    Bytes outside elements, an element interrupted by a new ``<``, and elements longer than
    ``max_element`` are discarded; :attr:`discarded` counts the discarded chunks.
    """

    def __init__(self, max_element: int = MAX_ELEMENT):
        self.max_element = max_element
        self.discarded = 0
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        """Append ``data``; return the complete elements it finishes, in order."""
        buf = self._buffer
        buf.extend(data)
        elements: list[bytes] = []
        while buf:
            start = buf.find(b"<")
            if start < 0:
                if buf.strip():
                    self.discarded += 1
                buf.clear()
                break
            if start and buf[:start].strip():
                self.discarded += 1
            del buf[:start]
            end = buf.find(b">")
            restart = buf.find(b"<", 1)
            if 0 <= restart and (end < 0 or restart < end):
                self.discarded += 1
                del buf[:restart]
                continue
            if end < 0:
                if len(buf) > self.max_element:
                    self.discarded += 1
                    buf.clear()
                break
            elements.append(bytes(buf[: end + 1]))
            del buf[: end + 1]
        return elements


# --- bus statistics: pure bit counting -------------------------------------------------------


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


# --- executors ------------------------------------------------------------------------------


class TapBus(can.BusABC):
    """An in-process endpoint of a :class:`SocketcandServer`: a python-can bus without TCP.

    ``send`` puts a frame on the server's bus (every other endpoint receives it); ``recv``
    returns frames sent by the other endpoints. The server stamps ``timestamp`` and
    ``channel`` of each frame; received messages are shared between taps — do not modify them.

    With ``listener`` the tap has no inbox: the server calls ``listener(msg)`` in the thread that
    put the frame on the bus (a TCP client's: the server's I/O thread), after every other endpoint
    got it and outside the server's lock, so the listener may send. The drives use that to answer
    a SYNC without a thread hand-over.
    """

    def __init__(
        self, server: SocketcandServer, name: str, listener: Callable[[can.Message], None] | None = None, **kwargs: Any
    ):
        self._server = server
        self.name = name
        self.listener = listener
        self._inbox: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        self.channel_info = f"tap {name} on {server.channel}"
        super().__init__(channel=server.channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._server.dispatch(msg, source=self)

    def _deliver(self, msg: can.Message) -> None:
        self._inbox.put(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            return self._inbox.get(timeout=timeout), False
        except queue.Empty:
            return None, False

    def shutdown(self) -> None:
        self._server.remove_tap(self)
        super().shutdown()


class _Client:
    """One TCP connection: its handshake state, the frames queued for it and a write lock.

    Frames are queued (:meth:`queue`, under the server's bus lock, in bus order) and written by
    :meth:`flush` (under :attr:`lock`: take everything queued, one ``sendall``) — a SYNC's four
    TPDOs leave in one TCP segment instead of four.
    """

    def __init__(self, sock: socket.socket, address: tuple[str, int]):
        self.sock = sock
        self.address = address
        self.splitter = LineSplitter()
        self.opened = False
        self.raw_since: float | None = None
        self.dead = False
        self.lock = threading.Lock()
        self.pending: list[bytes] = []

    def write(self, data: bytes, bus_lock: threading.Lock | None = None) -> bool:
        """Send what is queued, then ``data``; False (and the client marked dead) if the socket fails
        or times out. ``bus_lock``: the lock the queue is filled under."""
        if self.dead:
            return False
        with self.lock:
            if bus_lock is not None:
                with bus_lock:
                    queued, self.pending = self.pending, []
            else:
                queued, self.pending = self.pending, []
            try:
                self.sock.sendall(b"".join(queued) + data if queued else data)
            except OSError:
                self.kill()
                return False
        return True

    def kill(self) -> None:
        """Mark dead and shut the socket down, which wakes the I/O thread to reap it."""
        self.dead = True
        self.pending = []
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass


class SocketcandServer:
    """A CAN bus served over the socketcand protocol (see the module docstring).

    :param port: TCP port on ``host`` (0 = ephemeral; read :attr:`port` after :meth:`start`).
    :param channel: the one CAN channel name clients may open.
    :param log_path: if set, every frame is written with ``can.Logger`` (format from the
        suffix: ``.log`` candump, ``.blf``, ``.asc``, ``.csv``, ``.trc``).
    :param bitrate: bit/s used for the bus-load statistics.
    :param join_grace: s after a client's ``rawmode`` ``< ok >`` before frames are delivered
        to it, so the client's handshake read does not receive a frame with the ``< ok >``.
    :param send_timeout: s a client may block the bus before it is dropped.
    """

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        channel: str = DEFAULT_CHANNEL,
        *,
        log_path: str | Path | None = None,
        bitrate: int = DEFAULT_BITRATE,
        join_grace: float = 0.05,
        send_timeout: float = 0.5,
    ):
        self.host = host
        self.channel = channel
        self.bitrate = bitrate
        self.join_grace = join_grace
        self.send_timeout = send_timeout
        self._requested_port = port
        self._log_path = Path(log_path) if log_path is not None else None
        self._logger: Any = None
        self._stats = BusStats(bitrate)
        self._bus_lock = threading.Lock()
        self._clients: list[_Client] = []
        self._taps: list[TapBus] = []
        self._listener: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._selector: selectors.BaseSelector | None = None
        self._io_ident: int | None = None
        self._running = False
        self.garbage_elements = 0
        self.clients_accepted = 0
        self.clients_dropped = 0

    # lifecycle

    @property
    def port(self) -> int:
        """The bound TCP port (valid after :meth:`start`)."""
        if self._listener is None:
            raise HilError("socketcand server not started")
        return int(self._listener.getsockname()[1])

    def start(self, *, io_thread: bool = True) -> SocketcandServer:
        """Bind, listen and start the I/O thread; ``io_thread=False``: the caller runs :meth:`poll`
        (the HIL plant does, in its one real-time thread)."""
        if self._running:
            return self
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            listener.bind((self.host, self._requested_port))
        except OSError as exc:
            listener.close()
            raise HilError(f"socketcand server cannot bind {self.host}:{self._requested_port}: {exc}") from exc
        listener.listen(16)
        listener.setblocking(False)
        self._listener = listener
        self._wake_r, self._wake_w = socket.socketpair()
        if self._log_path is not None:
            self._logger = can.Logger(str(self._log_path))
        selector = selectors.DefaultSelector()
        selector.register(listener, selectors.EVENT_READ, None)
        selector.register(self._wake_r, selectors.EVENT_READ, None)
        self._selector = selector
        self._running = True
        if io_thread:
            self._thread = threading.Thread(target=self._run, name=f"socketcand-{self.port}", daemon=True)
            self._thread.start()
        log.info("socketcand server on %s:%d channel %s", self.host, self.port, self.channel)
        return self

    def close(self) -> None:
        """Stop the I/O thread, drop every client, flush and close the log."""
        if not self._running:
            return
        self._running = False
        assert self._wake_w is not None
        self._wake_w.send(b"x")
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._selector is not None:
            self._selector.close()
            self._selector = None
        with self._bus_lock:
            for client in self._clients:
                client.kill()
                client.sock.close()
            self._clients.clear()
            if self._logger is not None:
                self._logger.stop()
                self._logger = None
        for sock in (self._listener, self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()

    def __enter__(self) -> SocketcandServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # in-process endpoints

    def open_tap(self, name: str = "tap", listener: Callable[[can.Message], None] | None = None) -> TapBus:
        """A new in-process endpoint on this bus (``listener``: called with each frame, see :class:`TapBus`)."""
        tap = TapBus(self, name, listener)
        with self._bus_lock:
            self._taps.append(tap)
        return tap

    def remove_tap(self, tap: TapBus) -> None:
        with self._bus_lock:
            if tap in self._taps:
                self._taps.remove(tap)

    def dispatch(self, msg: can.Message, source: object = None) -> None:
        """Put ``msg`` on the bus: stamp, count, log, deliver to every endpoint but ``source``.

        TCP clients get the frame queued; the I/O thread (the one running :meth:`poll`) writes its
        queues once per poll (every frame the drives answer to one read leaves in one segment),
        any other thread at once (:meth:`flush`), keeping the one bus order either way.
        """
        listeners: list[Callable[[can.Message], None]] = []
        with self._bus_lock:
            now = time.monotonic()
            msg.timestamp = time.time()
            msg.channel = self.channel
            self._stats.record(msg, now)
            if self._logger is not None:
                self._logger.on_message_received(msg)
            line = format_frame(msg)
            for client in self._clients:
                if client is not source and client.raw_since is not None and now >= client.raw_since:
                    client.pending.append(line)
            for tap in self._taps:
                if tap is not source:
                    if tap.listener is not None:
                        listeners.append(tap.listener)
                    else:
                        tap._deliver(msg)
        for listener in listeners:
            listener(msg)
        if threading.get_ident() != self._io_ident:
            self.flush()

    def flush(self) -> None:
        """Write every client's queued frames (one ``sendall`` each)."""
        with self._bus_lock:
            clients = [c for c in self._clients if c.pending]
        for client in clients:
            client.write(b"", self._bus_lock)

    def send_error(self, error_class: int = CAN_ERR_BUSOFF) -> None:
        """Broadcast an error frame of SocketCAN ``error_class`` (e.g. 0x040 bus-off)."""
        self.dispatch(
            can.Message(arbitration_id=error_class, is_error_frame=True, is_extended_id=True, data=bytes(8)),
        )

    def ready_clients(self) -> int:
        """TCP clients in raw mode past their join grace (they receive frames)."""
        now = time.monotonic()
        with self._bus_lock:
            return sum(1 for c in self._clients if c.raw_since is not None and now >= c.raw_since and not c.dead)

    def wait_for_clients(self, count: int, timeout: float = 5.0) -> bool:
        """Block until at least ``count`` clients receive frames; False on ``timeout`` (s)."""
        deadline = time.monotonic() + timeout
        while self.ready_clients() < count:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.005)
        return True

    def stats(self) -> BusStatsSnapshot:
        """Bus counters and load now."""
        with self._bus_lock:
            return self._stats.snapshot(time.monotonic(), garbage=self.garbage_elements, clients=len(self._clients))

    # I/O

    def poll(self, timeout: float | None) -> int:
        """One I/O round: wait up to ``timeout`` s (None: forever) for sockets, handle everything that
        is ready (accepts, every element read), then write the clients' queued frames.

        The thread that calls it is the server's I/O thread (only one may); :meth:`start` runs it in
        a loop unless ``io_thread=False``. Returns how many sockets were ready (0 on timeout).
        """
        selector = self._selector
        if selector is None or not self._running:
            return 0
        self._io_ident = threading.get_ident()
        try:
            events = selector.select(timeout)
        except (OSError, ValueError):  # closed under us
            return 0
        for key, _ in events:
            if key.fileobj is self._listener:
                self._accept(selector)
            elif key.fileobj is self._wake_r:
                try:
                    self._wake_r.recv(64)
                except OSError:
                    pass
            else:
                self._read(selector, key.data)
        self.flush()
        return len(events)

    def _run(self) -> None:
        while self._running:
            self.poll(0.5)

    def _accept(self, selector: selectors.BaseSelector) -> None:
        assert self._listener is not None
        try:
            sock, address = self._listener.accept()
        except BlockingIOError:
            return
        sock.setblocking(True)
        sock.settimeout(self.send_timeout)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        client = _Client(sock, address)
        self.clients_accepted += 1
        if client.write(b"< hi >", self._bus_lock):
            with self._bus_lock:
                self._clients.append(client)
            selector.register(sock, selectors.EVENT_READ, client)
        else:
            sock.close()

    def _read(self, selector: selectors.BaseSelector, client: _Client) -> None:
        try:
            data = client.sock.recv(4096)
        except (BlockingIOError, TimeoutError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop(selector, client)
            return
        before = client.splitter.discarded
        elements = client.splitter.feed(data)
        self.garbage_elements += client.splitter.discarded - before
        for element in elements:
            try:
                self._handle(client, parse_line(element))
            except ProtocolError as exc:
                self.garbage_elements += 1
                log.debug("client %s: ignored %r (%s)", client.address, element, exc)

    def _handle(self, client: _Client, command: Command) -> None:
        if isinstance(command, Open):
            if client.opened or command.channel != self.channel:
                client.write(b"< error could not open bus >", self._bus_lock)
                raise ProtocolError(f"cannot open {command.channel!r} (serving {self.channel!r})")
            client.opened = True
            client.write(b"< ok >", self._bus_lock)
        elif isinstance(command, Mode):
            if not client.opened or command.name != "rawmode":
                raise ProtocolError(f"{command.name} unsupported or channel not open")
            if client.raw_since is None:
                client.write(b"< ok >", self._bus_lock)
                client.raw_since = time.monotonic() + self.join_grace
        elif isinstance(command, Echo):
            client.write(b"< echo >", self._bus_lock)
        elif isinstance(command, Send):
            if not client.opened:
                raise ProtocolError("send before open")
            self.dispatch(command.message, source=client)

    def _drop(self, selector: selectors.BaseSelector, client: _Client) -> None:
        selector.unregister(client.sock)
        with self._bus_lock:
            if client in self._clients:
                self._clients.remove(client)
        client.dead = True
        client.sock.close()
        self.clients_dropped += 1
        log.info("socketcand client %s disconnected", client.address)
