"""A simulated VN-100 on a pseudo-terminal.

:class:`ImuSimulator` opens a pty (``os.openpty``), puts the slave in raw mode and writes
VN-100 binary packets (:func:`lowlevel.drivers.vn100.encode_vn100`) to the master side at
``rate_hz``; the low-level process opens :attr:`ImuSimulator.path` (the slave's name) with
pyserial exactly as it opens the real sensor. The attitude and body rate come from a
``source()`` callable returning ``(quat_wxyz, angular_rate_body [rad/s])`` — the twin, later.

Writes are non-blocking: if the reader does not keep up and the pty buffer is full, the packet
is dropped and counted (a real UART would overrun the same way). Fault hooks: :meth:`dropout`
(no packets for a duration) and :meth:`inject_garbage` (random bytes between packets).
"""

from __future__ import annotations

import os
import random
import threading
import time
import tty
from collections.abc import Callable

import numpy as np

from hil.errors import HilError
from lowlevel.drivers.vn100 import encode_vn100

ImuSource = Callable[[], tuple[np.ndarray, np.ndarray]]
#: Most packets :meth:`ImuSimulator.write_due` writes at once; further behind, the schedule restarts.
MAX_BURST = 4


class ImuSimulator:
    """VN-100 packets on a pty; see the module docstring.

    :param rate_hz: packet rate of the thread started by :meth:`start` (VN-100: up to 800 Hz).
    :param seed: seed of the garbage generator.
    """

    def __init__(self, source: ImuSource, rate_hz: float = 800.0, *, seed: int = 0):
        if rate_hz <= 0:
            raise HilError(f"IMU rate {rate_hz} Hz must be > 0")
        self.source = source
        self.period = 1.0 / rate_hz
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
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
        garbage); how many were written (0: dropped, a dropout or a full pty)."""
        now = time.monotonic()
        with self._lock:
            if now < self._dropout_until:
                self.packets_dropped += len(times)
                return 0
            garbage = bytes(self._rng.randrange(256) for _ in range(self._pending_garbage))
            self._pending_garbage = 0
        data = b"".join(encode_vn100(quat_wxyz, gyro, t) for t in times)
        if garbage and self._write(garbage):
            self.garbage_written += len(garbage)
        if self._write(data):
            self.packets_written += len(times)
            return len(times)
        self.packets_dropped += len(times)
        return 0

    def _write(self, data: bytes) -> bool:
        try:
            written = os.write(self._master, data)
        except BlockingIOError:
            return False
        except OSError as exc:
            raise HilError(f"IMU pty write failed: {exc}") from exc
        return written == len(data)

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
        calls it from its real-time loop (about once per SYNC: 1–2 packets at 800 Hz, one pty
        write and one kernel hand-over instead of two); :meth:`start` runs it in a thread."""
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
        """Stop the thread and close both pty ends."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> ImuSimulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
