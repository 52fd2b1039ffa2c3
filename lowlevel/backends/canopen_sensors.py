"""The canopen backend's sensors beside the CAN bus: the VN-100 link and the mocap watchdog.

:class:`Vn100Link` opens the VN-100 (a serial device, or a ``socket://`` server such as the HIL's)
and waits for its first packet within ``imu.wait`` s, then is polled once per cycle: no packet
for ``imu.timeout`` s (or a port error) is the fault ``imu_lost``, once until the latch is reset.

:class:`MocapWatch` takes the newest sample of a :class:`~lowlevel.mocap_source.MocapSource`
each cycle and stamps it in robot time (arrival − latency); no sample for ``mocap.fault_timeout``
s since the last one, or since the drives were enabled, is the fault ``mocap_lost``. Before arming,
a mocap not yet up is a warning, once; with ``mocap.wait`` > 0 the backend waits for a first sample
as it opens (:meth:`MocapWatch.wait_first`).

Faults go to the backend through a ``fault(code, message)`` callback; both raise
:class:`~lowlevel.errors.LowlevelError` only while opening.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from lowlevel.canopen_config import ImuConfig
from lowlevel.drivers.vn100 import Vn100ConnectionError, Vn100Reader, is_socket_url
from lowlevel.errors import LowlevelError
from lowlevel.mocap_source import FloatArray, MocapSource

_LOG = logging.getLogger("archer.lowlevel.canopen")
#: s between connection attempts to a ``socket://`` VN-100 server that refused (within ``imu.wait``).
IMU_CONNECT_RETRY_S = 0.05

FaultSink = Callable[[str, str], None]


class Vn100Link:
    """The VN-100 of the canopen backend: the newest attitude and rate, and the ``imu_lost`` detector."""

    def __init__(self, config: ImuConfig, fault: FaultSink) -> None:
        self.config = config
        self._fault = fault
        self.reader: Vn100Reader | None = None
        self.quat_wxyz = np.array([1.0, 0.0, 0.0, 0.0])
        self.gyro_body = np.zeros(3)
        #: Robot time s of the last packet (None until the first cycle after opening).
        self.t: float | None = None
        #: The ``imu_lost`` latch (cleared by a packet or by the operator's reset).
        self.lost = False

    def open(self, *, keep_alive: Callable[[], None], wait_step: Callable[[], None]) -> None:
        """Open the port and wait for its first packet, all within ``imu.wait`` s; :class:`LowlevelError`
        otherwise. ``keep_alive`` runs while the port is awaited (the master heartbeat), ``wait_step``
        while the first packet is (lockstep: a SYNC, so the plant's IMU advances)."""
        cfg = self.config
        deadline = time.monotonic() + cfg.wait
        if is_socket_url(cfg.path):
            self.reader = self._connect(deadline, keep_alive)
        else:
            while not Path(cfg.path).exists():
                if time.monotonic() > deadline:
                    raise LowlevelError(f"canopen: IMU port {cfg.path} does not exist (waited {cfg.wait:g} s)")
                keep_alive()
                time.sleep(0.002)
            try:
                self.reader = Vn100Reader(cfg.path, cfg.baudrate, timeout=0.0)
            except OSError as exc:
                raise LowlevelError(f"canopen: cannot open the IMU port {cfg.path}: {exc}") from exc
        while not self._poll_first():
            if time.monotonic() > deadline:
                raise LowlevelError(f"canopen: no VN-100 packet on {cfg.path} within {cfg.wait:g} s")
            wait_step()
            time.sleep(0.002)
        self.t = None

    def _connect(self, deadline: float, keep_alive: Callable[[], None]) -> Vn100Reader:
        """Connect to the ``socket://`` VN-100 server, retrying every :data:`IMU_CONNECT_RETRY_S` until
        ``deadline`` (``time.monotonic()`` s): ``archer up`` starts the HIL first, but it may not
        listen yet. A refusal past the deadline is a :class:`LowlevelError` saying to start ``archer hil``."""
        cfg = self.config
        next_try = 0.0
        while True:
            now = time.monotonic()
            if now >= next_try:
                try:
                    return Vn100Reader(cfg.path, cfg.baudrate, timeout=0.0)
                except Vn100ConnectionError as exc:
                    if now > deadline:
                        raise LowlevelError(f"canopen: {exc} (retried for {cfg.wait:g} s)") from exc
                next_try = now + IMU_CONNECT_RETRY_S
            keep_alive()
            time.sleep(0.002)

    def _poll_first(self) -> bool:
        """Whether the first VN-100 packet has arrived; a port closed meanwhile is a :class:`LowlevelError`
        (over TCP: the HIL serves one lowlevel at a time and closes a second one's connection)."""
        assert self.reader is not None
        try:
            return bool(self.reader.poll())
        except OSError as exc:
            path = self.config.path
            hint = " (the HIL serves one lowlevel at a time: is another one connected?)" if is_socket_url(path) else ""
            raise LowlevelError(f"canopen: the IMU port {path} closed before the first packet: {exc}{hint}") from exc

    def poll(self, t: float) -> int:
        """Read the packets that arrived by robot time ``t`` s; the number of them."""
        assert self.reader is not None
        try:
            samples = self.reader.poll()
        except OSError as exc:  # the port went away (USB unplugged, the HIL's pty closed): no packets
            samples = []
            if not self.lost:
                self.lost = True
                self._fault("imu_lost", f"VN-100 port error: {exc}")
        if samples:
            sample = samples[-1]
            self.quat_wxyz = sample.quat_wxyz
            self.gyro_body = sample.angular_rate_body
            self.t = t
            self.lost = False
        elif self.t is None:
            self.t = t
        elif t - self.t > self.config.timeout and not self.lost:
            self.lost = True
            self._fault("imu_lost", f"no VN-100 packet for {1e3 * (t - self.t):.0f} ms")
        return len(samples)

    def close(self) -> None:
        if self.reader is not None:
            self.reader.close()


class MocapWatch:
    """The newest mocap sample of a cycle, in robot time, and the ``mocap_lost`` detector."""

    def __init__(self, source: MocapSource | None, fault_timeout: float, fault: FaultSink) -> None:
        self.source = source
        self.fault_timeout = fault_timeout
        self._fault = fault
        #: This cycle's sample: (marker position world m, robot time s it was taken), or None.
        self.reading: tuple[FloatArray, float] | None = None
        self.t_last: float | None = None
        #: Robot time s the drives were last enabled.
        self.armed_t: float | None = None
        #: The ``mocap_lost`` latch (cleared by a sample or by the operator's reset).
        self.lost = False
        self._warned = False

    @property
    def samples(self) -> int:
        """The samples the source accepted since it opened (0 without a source)."""
        return 0 if self.source is None else self.source.received

    def wait_first(self, wait: float, *, keep_alive: Callable[[], None], wait_step: Callable[[], None]) -> None:
        """Wait up to ``wait`` s (0: return at once) for the source's first sample, running ``keep_alive``
        (the master heartbeat) and ``wait_step`` meanwhile; :class:`LowlevelError` without one. The sample
        seen is discarded (it predates robot time 0); the cycle takes the next."""
        if self.source is None or wait <= 0.0:
            return
        deadline = time.monotonic() + wait
        while self.source.received == 0:
            if time.monotonic() > deadline:
                raise LowlevelError(
                    f"canopen: no mocap sample within canopen.mocap.wait = {wait:g} s (is `archer mocap` running "
                    "and does it see the body? its status: archer/<robot>/mocap/status)"
                )
            keep_alive()
            wait_step()
            time.sleep(0.002)
        self.source.take()

    def poll(self, t: float, *, t0: float, lockstep: bool, enabled: bool) -> None:
        """Take the newest sample at robot time ``t`` s (``t0``: robot time 0 on the monotonic clock).

        The gap is counted from the last sample or, when the drives were enabled later, from
        that enable: a mocap that stops faults, and so does one that never arrived after arming
        (the loop must not run on a position it never had). Before arming, a mocap that has not
        come up yet (on the stand it may start late) is only a warning, once.
        """
        self.reading = None
        if self.source is None:
            return
        sample = self.source.take()
        if sample is not None:
            position, latency, arrival = sample
            arrived = t if lockstep else min(t, arrival - t0)
            self.reading = (position, arrived - latency)
            self.t_last = t
            self.lost = False
            return
        timeout = self.fault_timeout
        if timeout <= 0.0 or self.lost:
            return
        armed_t = self.armed_t if enabled else None
        last = self.t_last
        if armed_t is not None and (last is None or armed_t > last):
            if t - armed_t > timeout:
                self.lost = True
                gap_ms = 1e3 * (t - armed_t)
                self._fault("mocap_lost", f"no mocap sample since the drives were enabled {gap_ms:.0f} ms ago")
        elif last is not None:
            if t - last > timeout:
                self.lost = True
                self._fault("mocap_lost", f"no mocap sample for {1e3 * (t - last):.0f} ms")
        elif t > timeout and not self._warned:
            self._warned = True
            _LOG.warning(
                "no mocap sample yet after %.0f ms (disarmed: not a fault; arming without one faults mocap_lost "
                "after %.0f ms)",
                1e3 * t,
                1e3 * timeout,
            )

    def close(self) -> None:
        if self.source is not None:
            self.source.close()
