"""A python-can bus that speaks the socketcand protocol (raw mode) over TCP: the lowlevel's client.

``interface = "socketcand"`` in ``configs/canopen.toml`` opens a :class:`SocketcandBus` (the HIL
bus of ``archer hil``, or a socketcand daemon in front of a real ``can0``). It is a
:class:`can.BusABC`, so the ``canopen`` package commissions through it as through any python-can
bus; what it adds over python-can's own ``socketcand`` client, which the cyclic hot path paid
for on every frame (measured on 2 cores, docs/decisions.md, HIL):

- :meth:`SocketcandBus.send_batch`: several frames in one TCP write, in order — the four RPDOs
  of a cycle, the master heartbeat with its SYNC — instead of one ``sendall`` each (~32 µs per
  call on loopback, and a wake-up of the simulated bus for every segment);
- no per-frame work beyond the protocol: python-can's client formats a debug message and sets
  ``TCP_QUICKACK`` on every send and receive (with ``TCP_NODELAY`` on both ends there is no
  delayed-ACK stall to avoid);
- a closed connection is reported: :meth:`send` raises (the backend faults ``can_error``) and
  receiving returns nothing instead of spinning on an empty read.

Protocol (socketcand rawmode): server ``< hi >``; client ``< open CHANNEL >`` → ``< ok >``;
``< rawmode >`` → ``< ok >``; then ``< send ID DLC B0 … >`` out and ``< frame ID SEC.USEC HEX >``
/ ``< error CLASS SEC.USEC >`` in. Error frames come back as python-can's client makes them
(``is_error_frame``, extended id = the SocketCAN error class, one data byte).

:func:`open_can_bus` opens the configured bus (this client for ``socketcand``, python-can's
``can.Bus`` otherwise) and :func:`send_frames` sends a cycle's frames in one write where it can.
"""

from __future__ import annotations

import select
import socket
import time
from collections import deque
from collections.abc import Iterable
from typing import Any

import can

#: Longest element accepted from the server before the buffer is discarded as garbage.
MAX_ELEMENT = 200


def format_send(msg: can.Message) -> bytes:
    """The ``< send … >`` element of ``msg``."""
    can_id = f"{msg.arbitration_id & 0x1FFF_FFFF:08X}" if msg.is_extended_id else f"{msg.arbitration_id & 0x7FF:03X}"
    dlc = msg.dlc
    data = " ".join(f"{b:02X}" for b in msg.data[:dlc])
    return f"< send {can_id} {dlc:X} {data} >".encode("ascii")


def parse_element(element: bytes) -> can.Message | None:
    """The frame of a ``< frame … >`` / ``< error … >`` element; None for any other element."""
    parts = element[1:-1].split()
    if len(parts) < 3:
        return None
    kind = parts[0]
    try:
        if kind == b"frame":
            ident = parts[1]
            data = bytes.fromhex(parts[3].decode("ascii")) if len(parts) > 3 else b""
            return can.Message(
                timestamp=float(parts[2]),
                arbitration_id=int(ident, 16),
                is_extended_id=len(ident) != 3,
                data=data,
                dlc=len(data),
                is_rx=True,
            )
        if kind == b"error":
            return can.Message(
                timestamp=float(parts[2]),
                arbitration_id=int(parts[1], 16) & 0x1FFF_FFFF,
                is_error_frame=True,
                is_extended_id=True,
                data=b"\x00",
                dlc=1,
                is_rx=True,
            )
    except ValueError:
        return None
    return None


def _connect(host: str, port: int, timeout: float) -> socket.socket:
    """Connect, retrying a refused connection until ``timeout`` s (the server may still be starting,
    as python-can's client does for 10 s)."""
    deadline = time.monotonic() + timeout
    while True:
        remaining = deadline - time.monotonic()
        try:
            return socket.create_connection((host, port), timeout=max(remaining, 0.05))
        except OSError as exc:
            if time.monotonic() + 0.05 >= deadline:
                raise can.CanInitializationError(f"socketcand: cannot connect to {host}:{port}: {exc}") from exc
        time.sleep(0.05)


class SocketcandBus(can.BusABC):
    """A socketcand raw-mode client; see the module docstring.

    :param channel: the CAN channel the server serves (``< open CHANNEL >``).
    :param host, port: the server.
    :param tcp_tune: ``TCP_NODELAY`` (a SYNC must not wait for Nagle).
    :param connect_timeout: s to connect (a refused connection is retried) and finish the handshake.
    """

    def __init__(
        self,
        channel: str,
        host: str,
        port: int,
        *,
        tcp_tune: bool = True,
        connect_timeout: float = 10.0,
        **kwargs: Any,
    ) -> None:
        self._queue: deque[can.Message] = deque()
        self._buffer = bytearray()
        self._channel = channel
        self._eof = False
        sock = _connect(host, port, connect_timeout)
        if tcp_tune:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = sock
        try:
            self._expect(b"< hi >", connect_timeout)
            sock.sendall(f"< open {channel} >".encode("ascii"))
            self._expect(b"< ok >", connect_timeout)
            sock.sendall(b"< rawmode >")
            self._expect(b"< ok >", connect_timeout)
        except (OSError, can.CanError) as exc:
            sock.close()
            raise can.CanInitializationError(f"socketcand handshake with {host}:{port} failed: {exc}") from exc
        sock.settimeout(None)
        self.channel_info = f"socketcand {channel} on {host}:{port}"
        super().__init__(channel=channel, **kwargs)

    # ------------------------------------------------------------------ handshake

    def _expect(self, element: bytes, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while True:
            got = self._next_element()
            if got is not None:
                if got != element:
                    raise can.CanInitializationError(f"expected {element!r}, got {got!r}")
                return
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                raise can.CanInitializationError(f"no {element!r} within {timeout:g} s")
            self._sock.settimeout(remaining)
            data = self._sock.recv(4096)
            if not data:
                raise can.CanInitializationError("the server closed the connection")
            self._buffer += data

    def _next_element(self) -> bytes | None:
        """Pop the next complete ``< … >`` element off the buffer (garbage before it is dropped)."""
        buf = self._buffer
        start = buf.find(b"<")
        if start < 0:
            buf.clear()
            return None
        end = buf.find(b">", start)
        if end < 0:
            if start:
                del buf[:start]
            if len(buf) > MAX_ELEMENT:
                buf.clear()
            return None
        element = bytes(buf[start : end + 1])
        del buf[: end + 1]
        return element

    # ------------------------------------------------------------------ python-can

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Put one frame on the bus (raises ``OSError`` when the connection is gone)."""
        self._sock.sendall(format_send(msg))

    def send_batch(self, msgs: Iterable[can.Message]) -> None:
        """Put several frames on the bus, in order, with one TCP write."""
        self._sock.sendall(b"".join(format_send(m) for m in msgs))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._queue:
            return self._queue.popleft(), False
        if self._eof:
            if timeout:
                time.sleep(timeout)
            return None, False
        ready, _, _ = select.select([self._sock], [], [], timeout)
        if not ready:
            return None, False
        try:
            data = self._sock.recv(65536)
        except OSError:
            data = b""
        if not data:
            self._eof = True
            return None, False
        self._buffer += data
        while True:
            element = self._next_element()
            if element is None:
                break
            msg = parse_element(element)
            if msg is not None:
                msg.channel = self._channel
                self._queue.append(msg)
        return (self._queue.popleft() if self._queue else None), False

    @property
    def connection_lost(self) -> bool:
        """True once the server closed the connection."""
        return self._eof

    def fileno(self) -> int:
        return self._sock.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()


def open_can_bus(kwargs: dict[str, Any]) -> can.BusABC:
    """The CAN bus of ``kwargs`` (``CanopenConfig.bus.bus_kwargs()``): python-can's ``can.Bus``, except
    ``interface = "socketcand"``, which gets :class:`~lowlevel.drivers.socketcand.SocketcandBus`
    (several frames per TCP write, no per-frame debug formatting; python-can's own client
    cost the cyclic path ~5 ``sendall`` + 5 ``setsockopt`` calls per cycle)."""
    if kwargs.get("interface") == "socketcand":
        return SocketcandBus(
            kwargs["channel"], kwargs["host"], int(kwargs["port"]), tcp_tune=bool(kwargs.get("tcp_tune", True))
        )
    return can.Bus(**kwargs)


def send_frames(bus: can.BusABC, frames: list[can.Message]) -> None:
    """Send ``frames`` in order: one write when the bus can batch (:class:`SocketcandBus`)."""
    if isinstance(bus, SocketcandBus):
        bus.send_batch(frames)
    else:
        for frame in frames:
            bus.send(frame)
