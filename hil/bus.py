"""Runs simulated drives on a socketcand server's in-process tap, with bus-level faults.

The drives' tap is a *listener* (:class:`hil.socketcand.TapBus`): each frame on the bus is handed,
in the thread that carried it (the server's I/O thread for a TCP client), to the drives whose
:meth:`~hil.drive.Drive.rx_cob_ids` contain its COB-ID, and their answers go straight back on the
bus — a SYNC's TPDOs leave without a thread hand-over. :meth:`DriveBus.tick_due` calls every
drive's :meth:`~hil.drive.Drive.tick` at ``tick_hz`` (1 kHz default) with the elapsed time and
releases delayed frames; the frames drives return go back on the bus. A :class:`DriveBus` thread
runs it (``start()``), or the owner's loop does (``start(thread=False)``: the real-time HIL plant,
which also runs the server's I/O, so frames already received are handled before a tick). With
``tick_on_clock`` a monitored heartbeat is stamped with its arrival time (the clock when the
frame reached the drives), not the last tick's: a late tick does not age it. The twin couples through
:meth:`DriveBus.set_feedback` and :meth:`DriveBus.torque_commands` (both take the bus lock, like
every drive access).

Faults (:class:`BusFaults`) apply to frames in both directions between the drives and the
wire: drop, delay (released by the bus thread when due) and payload corruption (one random
bit flipped: a fault CAN's CRC would catch, modeled to exercise the master's validation),
each with its probability; :meth:`DriveBus.bus_off` silences the drives for a duration, with
a SocketCAN bus-off error frame to the clients and the drives' connection-lost reaction.

Lockstep plants (``hil.plant``) pass ``sync_hook``: called in the bus thread, under the lock,
with the bus time when a SYNC (COB 0x080, after the frame faults) reaches the drives and
*before* they handle it; the frames it returns go on the bus. The plant advances its physics
there, so the TPDOs the SYNC triggers sample the state at the end of the simulated period,
and with ``tick_on_clock=False`` it also ticks the drives (on simulated time): nothing in the
drives then depends on how the threads are scheduled.
"""

from __future__ import annotations

import heapq
import itertools
import random
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import can

from hil.drive import Drive
from hil.errors import HilError
from hil.socketcand import CAN_ERR_BUSOFF, SocketcandServer, TapBus
from lowlevel.drivers import cia301


@dataclass(frozen=True)
class BusFaults:
    """Per-frame fault probabilities (0..1) and the delay (s) of a delayed frame."""

    drop_probability: float = 0.0
    delay_probability: float = 0.0
    delay: float = 0.005
    corrupt_probability: float = 0.0

    def __post_init__(self) -> None:
        for name in ("drop_probability", "delay_probability", "corrupt_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1]")
        if self.delay < 0.0:
            raise ValueError("delay must be >= 0 s")


@dataclass
class BusCounters:
    """What the bus thread did: frames in/out, faults applied, ticks and late ticks."""

    frames_in: int = 0
    frames_out: int = 0
    dropped: int = 0
    delayed: int = 0
    corrupted: int = 0
    ticks: int = 0
    late_ticks: int = 0


def corrupt(msg: can.Message, rng: random.Random) -> can.Message:
    """A copy of ``msg`` with one random payload bit flipped (unchanged if it has no data)."""
    data = bytearray(msg.data[: msg.dlc])
    if data:
        bit = rng.randrange(len(data) * 8)
        data[bit // 8] ^= 1 << (bit % 8)
    return can.Message(
        arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id, data=data, timestamp=msg.timestamp
    )


class DriveBus:
    """Drives on a :class:`~hil.socketcand.SocketcandServer`, served by one thread.

    :param tick_hz: drive tick rate (Hz); ticks carry the measured elapsed time, so a stalled
        thread catches up in one longer tick (counted in ``counters.late_ticks``).
    :param clock: monotonic time source (s).
    :param seed: seed of the fault random generator.
    :param sync_hook: ``hook(now) -> frames`` run before the drives handle each SYNC (lockstep).
    :param tick_on_clock: tick the drives at ``tick_hz`` of ``clock`` time; False (lockstep) leaves
        every tick to ``sync_hook`` (the drives then run on the plant's simulated time).
    """

    def __init__(
        self,
        server: SocketcandServer,
        drives: Sequence[Drive],
        *,
        tick_hz: float = 1000.0,
        clock: Callable[[], float] = time.monotonic,
        seed: int = 0,
        sync_hook: Callable[[float], list[can.Message]] | None = None,
        tick_on_clock: bool = True,
    ):
        if tick_hz <= 0:
            raise HilError(f"tick_hz {tick_hz} must be > 0")
        ids = [d.node_id for d in drives]
        if len(set(ids)) != len(ids):
            raise HilError(f"duplicate drive node ids {ids}")
        self.server = server
        self.drives = {d.node_id: d for d in drives}
        self.period = 1.0 / tick_hz
        self.clock = clock
        self.lock = threading.RLock()
        self.counters = BusCounters()
        self._faults = BusFaults()
        self._rng = random.Random(seed)
        self._bus_off_until = 0.0
        self._delayed: list[tuple[float, int, bool, can.Message]] = []
        self._seq = itertools.count()
        self._tap: TapBus | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._sync_hook = sync_hook
        self._tick_on_clock = tick_on_clock
        self._last_tick = 0.0
        self._next_tick = 0.0

    # lifecycle

    def start(self, *, thread: bool = True) -> DriveBus:
        """Open the tap, power the drives on (boot-ups go on the bus) and start the thread;
        ``thread=False``: the caller runs :meth:`tick_due` (the HIL plant's one real-time thread)."""
        if self._thread is not None or self._tap is not None:
            return self
        self._tap = self.server.open_tap("drives", listener=self._on_frame)
        with self.lock:
            now = self.clock()
            t_drive = now if self._tick_on_clock else 0.0
            out = []
            for drive in self.drives.values():
                drive.tick(0.0, t_drive)
                out += drive.power_on()
            self._send(out, now)
            self._last_tick = self._next_tick = now
        self._stop.clear()
        if thread:
            self._thread = threading.Thread(target=self._run, name="hil-drive-bus", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and close the tap."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self.lock:
            tap, self._tap = self._tap, None
        if tap is not None:
            tap.shutdown()

    def __enter__(self) -> DriveBus:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # twin coupling and fault hooks (thread-safe)

    def drive(self, node_id: int) -> Drive:
        """The drive with ``node_id`` (hold :attr:`lock` while using it from another thread)."""
        try:
            return self.drives[node_id]
        except KeyError as exc:
            raise HilError(f"no drive with node id {node_id} (have {sorted(self.drives)})") from exc

    def set_feedback(self, node_id: int, position: float, velocity: float) -> None:
        """Encoder feedback of one drive (rad, rad/s for wheels; m, m/s of foot travel)."""
        with self.lock:
            self.drive(node_id).set_feedback(position, velocity)

    def torque_commands(self) -> dict[int, float]:
        """Motor torque (N·m) each drive produces now, by node id."""
        with self.lock:
            return {n: d.torque_command() for n, d in self.drives.items()}

    def set_faults(self, faults: BusFaults) -> None:
        """Replace the per-frame fault probabilities."""
        with self.lock:
            self._faults = faults

    def bus_off(self, duration: float) -> None:
        """No frame reaches or leaves the drives for ``duration`` s; error frame + drive reactions."""
        with self.lock:
            now = self.clock()
            self._bus_off_until = now + duration
            self.server.send_error(CAN_ERR_BUSOFF)
            for drive in self.drives.values():
                drive.connection_lost("bus-off")

    @property
    def bus_off_active(self) -> bool:
        """True while a :meth:`bus_off` lasts."""
        with self.lock:
            return self.clock() < self._bus_off_until

    def inject_fault(self, node_id: int, code: int, *, persistent: bool = False) -> None:
        """Fault ``code`` in one drive; its EMCY goes on the bus."""
        with self.lock:
            self._send(self.drive(node_id).inject_fault(code, persistent=persistent), self.clock())

    def stop_heartbeat(self, node_id: int) -> None:
        """Silence one drive's heartbeat producer."""
        with self.lock:
            self.drive(node_id).stop_heartbeat()

    # thread

    def _on_frame(self, msg: can.Message) -> None:
        with self.lock:
            if self._tap is not None:
                self._receive(msg)

    def _run(self) -> None:
        while not self._stop.is_set():
            delay = self._next_tick - self.clock()
            if delay > 0.0:
                self._stop.wait(delay)
            self.tick_due(self.clock())

    def tick_due(self, now: float) -> bool:
        """Tick the drives if a tick is due at ``now`` (clock s): every drive's :meth:`~hil.drive.Drive.tick`
        with the time elapsed since the last one (``tick_on_clock``), delayed frames released. False
        if none was due. A tick more than a period late restarts the schedule (``late_ticks``)."""
        if now < self._next_tick:
            return False
        with self.lock:
            if self._tap is None:
                return False
            if self._tick_on_clock:
                out: list[can.Message] = []
                for drive in self.drives.values():
                    out += drive.tick(now - self._last_tick, now)
                self._send(out, now)
            self._release_delayed(now)
        self.counters.ticks += 1
        self._last_tick = now
        self._next_tick += self.period
        if now - self._next_tick > self.period:
            self.counters.late_ticks += 1
            self._next_tick = now + self.period
        return True

    def _receive(self, msg: can.Message) -> None:
        now = self.clock()
        self.counters.frames_in += 1
        if now < self._bus_off_until:
            self.counters.dropped += 1
            return
        faulted = self._apply_faults(msg, now, inbound=True)
        if faulted is not None:
            self._deliver(faulted, now)

    def _deliver(self, msg: can.Message, now: float) -> None:
        out: list[can.Message] = []
        if self._sync_hook is not None and msg.arbitration_id == cia301.SYNC_COB_ID and not msg.is_error_frame:
            out += self._sync_hook(now)
        arrival = now if self._tick_on_clock else None  # drive time is this clock's time only then
        for drive in self.drives.values():
            if msg.arbitration_id in drive.rx_cob_ids():
                out += drive.handle(msg, arrival)
        self._send(out, now)

    def _send(self, frames: Iterable[can.Message], now: float) -> None:
        assert self._tap is not None
        for msg in frames:
            if now < self._bus_off_until:
                self.counters.dropped += 1
                continue
            faulted = self._apply_faults(msg, now, inbound=False)
            if faulted is not None:
                self._tap.send(faulted)
                self.counters.frames_out += 1

    def _apply_faults(self, msg: can.Message, now: float, *, inbound: bool) -> can.Message | None:
        faults = self._faults
        if faults.drop_probability and self._rng.random() < faults.drop_probability:
            self.counters.dropped += 1
            return None
        if faults.corrupt_probability and self._rng.random() < faults.corrupt_probability:
            self.counters.corrupted += 1
            msg = corrupt(msg, self._rng)
        if faults.delay_probability and self._rng.random() < faults.delay_probability:
            self.counters.delayed += 1
            heapq.heappush(self._delayed, (now + faults.delay, next(self._seq), inbound, msg))
            return None
        return msg

    def _release_delayed(self, now: float) -> None:
        assert self._tap is not None
        while self._delayed and self._delayed[0][0] <= now:
            _, _, inbound, msg = heapq.heappop(self._delayed)
            if inbound:
                self._deliver(msg, now)
            else:
                self._tap.send(msg)
                self.counters.frames_out += 1
