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

The protocol's pure functions are in :mod:`hil.socketcand_protocol`, the bit counting and
statistics in :mod:`hil.bus_stats`.
"""

from __future__ import annotations

import logging
import queue
import selectors
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from hil.bus_stats import DEFAULT_BITRATE, BusStats, BusStatsSnapshot
from hil.errors import HilError, ProtocolError
from hil.socketcand_protocol import Command, Echo, LineSplitter, Mode, Open, Send, format_frame, parse_line

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 29536
DEFAULT_CHANNEL = "can0"
#: SocketCAN error class for bus-off (linux/can/error.h CAN_ERR_BUSOFF).
CAN_ERR_BUSOFF = 0x040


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
