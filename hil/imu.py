"""A simulated VN-100 on a pseudo-terminal or a serial-over-TCP server.

:class:`ImuSimulator` writes VN-100 binary packets (:func:`lowlevel.drivers.vn100.encode_vn100`) at
``rate_hz`` through a transport; the low-level process opens :attr:`ImuSimulator.path` with pyserial
exactly as it opens the real sensor (:class:`lowlevel.drivers.vn100.Vn100Reader`):

- :class:`PtyTransport` (``transport = "pty"``): a pty (``os.openpty``) with the slave in raw mode;
  the simulator writes the master side and :attr:`path` is the slave's name. What the issue asks
  for, to prove the serial driver on a tty; but the kernel hands pty bytes to the reader from a
  kworker (``flush_to_ldisc``, nice 0), which a loaded machine running the stack at nice −10 can
  starve for 64–140 ms (docs/decisions.md, HIL).
- :class:`TcpTransport` (``transport = "tcp"``): a server on 127.0.0.1:``port`` sending the same byte
  stream to one client, as a lab's ser2net would serve the UART; :attr:`path` is
  ``socket://127.0.0.1:PORT`` (pyserial's URL handler). On loopback the bytes reach the reader's
  socket inside the writer's ``send`` — no kernel worker to wait for.

The attitude and body rate come from a ``source()`` callable returning ``(quat_wxyz,
angular_rate_body [rad/s])`` — the twin.

Writes are non-blocking: if the reader does not keep up and the buffer is full (or, on TCP, no
client is connected), the packet is dropped and counted (a real UART would overrun the same way).
Fault hooks, the same on both transports: :meth:`ImuSimulator.dropout` (no packets for a duration)
and :meth:`ImuSimulator.inject_garbage` (random bytes between packets).
"""

from __future__ import annotations

import errno
import logging
import os
import random
import socket
import threading
import time
import tty
from collections.abc import Callable
from typing import Protocol

import numpy as np

from hil.errors import HilError
from lowlevel.drivers.vn100 import SOCKET_SCHEME, encode_vn100

_LOG = logging.getLogger("archer.hil.imu")

ImuSource = Callable[[], tuple[np.ndarray, np.ndarray]]
#: Most packets :meth:`ImuSimulator.write_due` writes at once; further behind, the schedule restarts.
MAX_BURST = 4
#: The TCP transport's default port (configs/hil.toml ``hil.imu.port``), next to the socketcand bus's 29536.
DEFAULT_TCP_PORT = 29537
#: The TCP transport's address: loopback only.
TCP_HOST = "127.0.0.1"


class ImuTransport(Protocol):
    """Where VN-100 bytes go: :attr:`path` is what the reader opens with pyserial."""

    path: str

    def write(self, data: bytes) -> bool:
        """Write ``data`` whole without blocking; False if it was not (nothing or part of it went out)."""
        ...

    def close(self) -> None:
        """Release the transport's file descriptors."""
        ...


class PtyTransport:
    """A pty: the slave in raw mode (:attr:`path`, what the reader opens), the master non-blocking."""

    def __init__(self) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)

    def write(self, data: bytes) -> bool:
        """One ``write`` on the master; False if the pty buffer is full."""
        try:
            written = os.write(self._master, data)
        except BlockingIOError:
            return False
        except OSError as exc:
            raise HilError(f"IMU pty write failed: {exc}") from exc
        return written == len(data)

    def close(self) -> None:
        """Close both pty ends."""
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass


class TcpTransport:
    """A serial-over-TCP server on 127.0.0.1:``port`` (0 = ephemeral, for tests in one process).

    One client at a time: a connection is accepted on the next :meth:`write`; a second client
    while the first is still connected is closed at once (it reads end-of-stream; counted in
    :attr:`clients_refused`), so a stray second lowlevel cannot take the IMU from a running one.
    A client that has gone (a restarted lowlevel) is noticed on the next write or the next
    connection attempt, and the new one is accepted. Without a client the bytes are dropped,
    so nothing stale queues for the next one. ``TCP_NODELAY`` on the client socket: a packet
    goes out in the ``send`` that writes it (Nagle would hold it for the reader's delayed ACK).

    Raises:
        HilError: the port is taken (another ``archer hil``?) or cannot be bound.
    """

    def __init__(self, port: int = DEFAULT_TCP_PORT) -> None:
        if not 0 <= port <= 65535:
            raise HilError(f"IMU TCP port {port} outside 0..65535")
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a restart binds past TIME_WAIT
        try:
            listener.bind((TCP_HOST, port))
            listener.listen(4)
        except OSError as exc:
            listener.close()
            if exc.errno == errno.EADDRINUSE:
                raise HilError(
                    f"IMU TCP port {TCP_HOST}:{port} is already in use (another `archer hil`?): "
                    "stop it, or choose another hil.imu.port and the same canopen.imu.path"
                ) from exc
            raise HilError(f"cannot serve the IMU on {TCP_HOST}:{port}: {exc}") from exc
        listener.setblocking(False)
        self._listener = listener
        self.port: int = listener.getsockname()[1]
        self.path = f"{SOCKET_SCHEME}://{TCP_HOST}:{self.port}"
        self._client: socket.socket | None = None
        self.clients_accepted = 0
        self.clients_refused = 0
        self.disconnects = 0

    @property
    def connected(self) -> bool:
        """Whether a client is connected (as far as the last write or accept knows)."""
        return self._client is not None

    def write(self, data: bytes) -> bool:
        """Accept a waiting client, then one non-blocking ``send`` to the client; False if there is
        none, its buffer is full (a partial packet goes out: the parser resynchronises) or it has gone."""
        self._accept_waiting()
        client = self._client
        if client is None:
            return False
        try:
            sent = client.send(data)
        except BlockingIOError:
            return False
        except OSError as exc:  # EPIPE / ECONNRESET: the reader went away
            self._drop_client(f"send failed: {exc}")
            return False
        return sent == len(data)

    def _accept_waiting(self) -> None:
        """Take the connections waiting on the listener: the first becomes the client, unless one is
        still connected, in which case it is refused (closed)."""
        while True:
            try:
                conn, peer = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                _LOG.warning("IMU TCP accept failed: %s", exc)
                return
            if self._client is not None and not self._client_alive():
                self._drop_client("closed by the client")
            if self._client is None:
                conn.setblocking(False)
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._client = conn
                self.clients_accepted += 1
                _LOG.info("IMU TCP client %s:%d connected", *peer[:2])
            else:
                conn.close()
                self.clients_refused += 1
                _LOG.warning("IMU TCP client %s:%d refused: one client at a time, another is connected", *peer[:2])

    def _client_alive(self) -> bool:
        """Whether the current client has not closed its end (reads and discards what it sent)."""
        assert self._client is not None
        try:
            while self._client.recv(4096, socket.MSG_DONTWAIT):
                pass
        except BlockingIOError:
            return True
        except OSError:
            return False
        return False  # end of stream

    def _drop_client(self, why: str) -> None:
        assert self._client is not None
        self._client.close()
        self._client = None
        self.disconnects += 1
        _LOG.info("IMU TCP client gone (%s)", why)

    def close(self) -> None:
        """Close the client and the listener."""
        if self._client is not None:
            self._client.close()
            self._client = None
        self._listener.close()


def open_transport(kind: str, port: int = DEFAULT_TCP_PORT) -> PtyTransport | TcpTransport:
    """The transport ``kind`` ("pty" or "tcp", on ``port``); :class:`HilError` for another kind."""
    if kind == "pty":
        return PtyTransport()
    if kind == "tcp":
        return TcpTransport(port)
    raise HilError(f"IMU transport {kind!r} unknown: 'pty' or 'tcp'")


class ImuSimulator:
    """VN-100 packets on a transport (default a new :class:`PtyTransport`); see the module docstring.

    :param rate_hz: packet rate of the thread started by :meth:`start` (VN-100: up to 800 Hz).
    :param seed: seed of the garbage generator.
    :param transport: where the bytes go (closed with the simulator).
    """

    def __init__(
        self, source: ImuSource, rate_hz: float = 800.0, *, seed: int = 0, transport: ImuTransport | None = None
    ):
        if rate_hz <= 0:
            raise HilError(f"IMU rate {rate_hz} Hz must be > 0")
        self.source = source
        self.period = 1.0 / rate_hz
        self.transport: ImuTransport = transport if transport is not None else PtyTransport()
        self.path = self.transport.path
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._dropout_until = 0.0
        self._pending_garbage = 0
        self._t0 = time.monotonic()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._next_t = self._t0
        self.packets_written = 0
        self.packets_dropped = 0
        self.garbage_written = 0

    def write_packet(self, quat_wxyz: np.ndarray, gyro: np.ndarray, t: float | None = None) -> bool:
        """Write one packet now (with any pending garbage first); False if dropped."""
        return self.write_packets(quat_wxyz, gyro, (time.monotonic() - self._t0 if t is None else t,)) == 1

    def write_packets(self, quat_wxyz: np.ndarray, gyro: np.ndarray, times: tuple[float, ...]) -> int:
        """Write one packet per sensor time in ``times`` (s), in one write (after any pending
        garbage); how many were written (0: dropped, a dropout, a full buffer or no TCP client)."""
        now = time.monotonic()
        with self._lock:
            if now < self._dropout_until:
                self.packets_dropped += len(times)
                return 0
            garbage = bytes(self._rng.randrange(256) for _ in range(self._pending_garbage))
            self._pending_garbage = 0
        data = b"".join(encode_vn100(quat_wxyz, gyro, t) for t in times)
        if garbage and self.transport.write(garbage):
            self.garbage_written += len(garbage)
        if self.transport.write(data):
            self.packets_written += len(times)
            return len(times)
        self.packets_dropped += len(times)
        return 0

    def dropout(self, duration: float) -> None:
        """Write no packet for ``duration`` s."""
        with self._lock:
            self._dropout_until = time.monotonic() + duration

    def inject_garbage(self, n_bytes: int) -> None:
        """Write ``n_bytes`` random bytes before the next packet."""
        with self._lock:
            self._pending_garbage += n_bytes

    def start(self) -> ImuSimulator:
        """Write packets from ``source()`` at the configured rate in a daemon thread."""
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="hil-imu", daemon=True)
            self._thread.start()
        return self

    def write_due(self, now: float) -> int:
        """Write the packets from ``source()`` due by ``now`` (``time.monotonic()`` s) on the ``rate_hz``
        schedule, in one write, each stamped with its due time; a schedule more than
        :data:`MAX_BURST` periods behind restarts at ``now``. How many were due. The HIL plant
        calls it from its real-time loop (about once per SYNC: 1–2 packets at 800 Hz, one write
        and one kernel hand-over instead of two); :meth:`start` runs it in a thread."""
        if now < self._next_t:
            return 0
        times: list[float] = []
        while self._next_t <= now and len(times) < MAX_BURST:
            times.append(self._next_t - self._t0)
            self._next_t += self.period
        if now - self._next_t > self.period:
            self._next_t = now
        quat, gyro = self.source()
        self.write_packets(quat, gyro, tuple(times))
        return len(times)

    def _run(self) -> None:
        self._next_t = time.monotonic()
        while not self._stop.is_set():
            self.write_due(time.monotonic())
            delay = self._next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)

    def close(self) -> None:
        """Stop the thread and close the transport."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        self.transport.close()

    def __enter__(self) -> ImuSimulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
