"""The CAN tap (``lowlevel/can_tap.py``) and the ``canopen`` backend filling it over the real bus.

- pure: records packed and unpacked through :class:`core.messages.CanFrames` unchanged
  (every flag, times relative to the origin), overflow counted not grown, concurrent
  appenders and a drainer lose and tear nothing, bad values are clear errors;
- a ``canopen.Network`` on python-can's in-process ``virtual`` bus: :meth:`CanTap.attach`
  records what the network sends (NMT, SDO) and what its notifier receives;
- the ``canopen`` backend against the simulated bus (``hil.remote.PlantProcess``, real
  socketcand TCP): commissioning frames before robot time 0 (NMT, SDO both ways,
  boot-ups), then per cycle SYNC 0x080 and RPDO1 0x201..0x204 sent, TPDO1 0x181..0x184 and
  TPDO3 0x381..0x383 received, the master heartbeat 0x77F sent; every cyclic frame the tap
  says was sent or received was seen on the bus by another client.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import canopen
import numpy as np
import pytest

from core import messages as m
from core.errors import WireError
from core.params import Robot
from hil.config import load_hil_config
from hil.remote import PlantProcess
from lowlevel.backends.canopen import CanopenBackend
from lowlevel.can_tap import CanTap
from lowlevel.canopen_config import CanopenConfig, load_canopen_config
from lowlevel.drivers.cia402 import State402
from lowlevel.errors import LowlevelError

DEADLINE = 10.0  # s: bound on waiting for an asynchronous event (never asserted as a duration)


class StepClock:
    """A clock that advances 1 ms per reading (deterministic record times)."""

    def __init__(self, start: float = 100.0) -> None:
        self.now = start

    def __call__(self) -> float:
        self.now += 0.001
        return self.now


def wait_until(condition: Callable[[], bool], what: str) -> None:
    end = time.monotonic() + DEADLINE
    while not condition():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.005)


# --------------------------------------------------------------------------- pure


def test_records_round_trip_through_the_wire_message() -> None:
    clock = StepClock()
    tap = CanTap(16, clock=clock, channel="can1")
    tap.tx(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
    tap.tx(can.Message(arbitration_id=0x201, data=bytes([0x0F, 0x00, 0xF4, 0x01]), is_extended_id=False))
    tap.rx(can.Message(arbitration_id=0x181, data=bytes([0x27, 0x06, 1, 2, 3, 4]), is_extended_id=False))
    tap(can.Message(arbitration_id=0x1ABCDEF, data=b"\x01", is_extended_id=True))  # notifier listener: rx
    tap.rx(can.Message(arbitration_id=0x701, is_remote_frame=True, dlc=1, is_extended_id=False))
    tap.rx(can.Message(arbitration_id=0x040, is_error_frame=True, dlc=8, data=bytes(8), is_extended_id=False))
    tap.rx(can.Message(arbitration_id=0x123, data=bytes(range(12)), is_fd=True, is_extended_id=False))
    tap.append(0x000, b"\x01\x00", rx=False)
    tap.origin = 100.004  # robot time 0 after the fourth frame
    assert tap.pending == 8
    batch = tap.drain()
    assert (batch.count, batch.dropped, batch.total, tap.pending) == (8, 0, 8, 0)
    msg = m.CanFrames.pack(batch.records, seq=1, t=0.5, channel=tap.channel, dropped=0, total=batch.total)
    decoded = m.decode(m.encode(msg), m.CanFrames)
    assert decoded == msg and decoded.channel == "can1"
    frames = decoded.frames()
    assert [round(f.t, 9) for f in frames] == [-0.003, -0.002, -0.001, 0.0, 0.001, 0.002, 0.003, 0.004]
    assert [(f.arbitration_id, f.rx, f.extended) for f in frames] == [
        (0x080, False, False),
        (0x201, False, False),
        (0x181, True, False),
        (0x1ABCDEF, True, True),
        (0x701, True, False),
        (0x040, True, False),
        (0x123, True, False),
        (0x000, False, False),
    ]
    assert [f.data for f in frames[:4]] == [b"", bytes([0x0F, 0, 0xF4, 1]), bytes([0x27, 6, 1, 2, 3, 4]), b"\x01"]
    assert frames[4].remote and frames[4].dlc == 1 and frames[4].data == b""
    assert frames[5].error and not frames[5].remote
    # a CAN FD frame keeps its length and its first 8 bytes, flagged as truncated
    raw = decoded.raw()
    fd = m.CAN_RECORD.unpack_from(raw, 6 * m.CAN_RECORD_SIZE)
    assert fd[2] & m.CAN_FLAG_TRUNCATED and fd[3] == 12 and frames[6].data == bytes(range(8))
    assert frames[7].data == b"\x01\x00"


def test_overflow_is_counted_and_the_buffer_never_grows() -> None:
    tap = CanTap(3, clock=StepClock())
    size = len(tap._buf)
    for i in range(5):
        tap.append(0x180 + i, bytes([i]), rx=True)
    assert tap.pending == 3 and tap.dropped_total == 2 and len(tap._buf) == size
    batch = tap.drain()
    assert (batch.count, batch.dropped, batch.total) == (3, 2, 5)
    ids = [f.arbitration_id for f in m.CanFrames.pack(batch.records, total=batch.total, dropped=2).frames()]
    assert ids == [0x180, 0x181, 0x182]  # the oldest are kept, the newest dropped
    empty = tap.drain()
    assert (empty.count, empty.dropped, empty.total, empty.records) == (0, 0, 5, b"")
    tap.append(0x77F, b"\x05", rx=False)
    again = tap.drain()
    assert (again.count, again.dropped, again.total) == (1, 0, 6) and tap.dropped_total == 2


def test_concurrent_appenders_and_a_drainer_lose_and_tear_nothing() -> None:
    threads, per_thread = 4, 5000
    tap = CanTap(65536)
    start = threading.Barrier(threads + 1)

    def produce(k: int) -> None:
        start.wait()
        for i in range(per_thread):
            tap.append(0x100 + k, i.to_bytes(4, "little") + bytes([k] * 4), rx=k % 2 == 0)

    workers = [threading.Thread(target=produce, args=(k,)) for k in range(threads)]
    for w in workers:
        w.start()
    start.wait()
    batches = []
    while any(w.is_alive() for w in workers):
        batches.append(tap.drain())
    for w in workers:
        w.join()
    batches.append(tap.drain())
    assert sum(b.count for b in batches) == threads * per_thread and sum(b.dropped for b in batches) == 0
    assert batches[-1].total == threads * per_thread
    seen: dict[int, list[int]] = {k: [] for k in range(threads)}
    times: list[float] = []
    for b in batches:
        for f in m.CanFrames.pack(b.records, total=b.total).frames():
            k = f.arbitration_id - 0x100
            assert f.data[4:] == bytes([k] * 4) and f.rx == (k % 2 == 0)  # no torn record
            seen[k].append(int.from_bytes(f.data[:4], "little"))
            times.append(f.t)
    assert all(v == list(range(per_thread)) for v in seen.values())  # each producer's frames in order
    assert times == sorted(times)  # the clock is read under the lock: records are in time order


def test_bad_values_are_clear_errors() -> None:
    with pytest.raises(LowlevelError, match=r"capacity must be an integer in \[1, 65536\], got 0"):
        CanTap(0)
    with pytest.raises(LowlevelError, match="channel must be a non-empty string"):
        CanTap(channel="")
    tap = CanTap(4)
    with pytest.raises(LowlevelError, match=r"arbitration id 0x20000000 outside 29 bits"):
        tap.append(0x2000_0000, b"", rx=True)
    with pytest.raises(LowlevelError, match=r"dlc 300 outside 0\.\.255"):
        tap.append(0x100, b"", rx=True, dlc=300)
    record = m.CAN_RECORD.pack(0.0, 0x80, 0, 0, b"")
    with pytest.raises(WireError, match=r"\$\.records: 25 bytes is not a whole number of 24-byte records"):
        m.CanFrames.pack(record + b"x")
    with pytest.raises(WireError, match=r"\$\.total: must be >= count \+ dropped \(3\), got 1"):
        m.CanFrames.pack(record, dropped=2, total=1)
    good = m.encode(m.CanFrames.pack(record, total=1)).decode()
    with pytest.raises(WireError, match=r"\$\.records: must be the base64 of 2 records"):
        m.decode(good.replace('"count":1', '"count":2'), m.CanFrames)
    with pytest.raises(WireError) as bad_chars:
        m.decode(good.replace('"records":"', '"records":"!!!!'), m.CanFrames)
    assert bad_chars.value.field == "$.records"
    undefined = m.CanFrames.pack(m.CAN_RECORD.pack(0.0, 0x80, 0x40, 0, b""), total=1)
    with pytest.raises(WireError, match=r"\$\.records\[0\]\.flags: undefined bits 0x40"):
        undefined.frames()
    infinite = m.CanFrames.pack(m.CAN_RECORD.pack(float("inf"), 0x80, 0, 0, b""), total=1)
    with pytest.raises(WireError, match=r"\$\.records\[0\]\.t: must be finite"):
        infinite.frames()


def test_attach_taps_a_canopen_network_on_a_virtual_bus() -> None:
    channel = f"tap-{time.monotonic_ns()}"
    master_bus = can.Bus(interface="virtual", channel=channel)
    other = can.Bus(interface="virtual", channel=channel)
    tap = CanTap(64)
    network = canopen.Network(master_bus)
    network.NOTIFIER_CYCLE = 0.01
    try:
        tap.attach(network)
        network.connect()
        with pytest.raises(LowlevelError, match="before the canopen network connects"):
            tap.attach(network)
        network.send_message(0x000, bytes([0x01, 0x00]))  # NMT start all
        network.send_message(0x601, bytes([0x40, 0x18, 0x10, 0x01, 0, 0, 0, 0]))  # SDO upload 0x1018:1
        sent = [other.recv(timeout=DEADLINE) for _ in range(2)]
        assert [s.arbitration_id for s in sent if s is not None] == [0x000, 0x601]
        other.send(can.Message(arbitration_id=0x581, data=bytes([0x43, 0x18, 0x10, 0x01, 0x9A, 0, 0, 0])))
        wait_until(lambda: tap.pending == 3, "the SDO response in the tap")
    finally:
        network.disconnect()
        other.shutdown()
    frames = m.CanFrames.pack(tap.drain().records, total=3).frames()
    assert [(f.arbitration_id, f.rx) for f in frames] == [(0x000, False), (0x601, False), (0x581, True)]
    assert frames[1].data == bytes([0x40, 0x18, 0x10, 0x01, 0, 0, 0, 0]) and frames[2].data[4] == 0x9A


# --------------------------------------------------------------------------- the backend over the bus

RELAXED = {"consumer_timeout_ms": 500, "drive_heartbeat_timeout_ms": 1000, "enable_timeout": 5.0}


@pytest.fixture(scope="session")
def robot(robot_hw: Robot) -> Robot:
    """The canopen backend runs the hardware limits, as the HIL's drives and twin do (the sim ones
    need an explicit opt-in: lowlevel/drive_limits.py)."""
    return robot_hw


@pytest.fixture
def plant(tmp_path: Path) -> Iterator[PlantProcess]:
    with PlantProcess() as process:
        process.open(load_hil_config(overrides=['hil.plant.stand="always"']), imu_link=str(tmp_path / "imu"))
        try:
            yield process
        finally:
            process.close_plant()


def canopen_config(plant: PlantProcess, *extra: str) -> CanopenConfig:
    overrides = [f"canopen.bus.port={plant.port}", f"canopen.imu.path={plant.imu_link}", 'canopen.mocap.source="none"']
    overrides += [f"canopen.{k}={v}" for k, v in RELAXED.items()]
    return load_canopen_config(overrides=[*overrides, *extra])


def test_backend_fills_the_tap_with_commissioning_and_cyclic_frames(robot: Robot, plant: PlantProcess) -> None:
    assert CanopenBackend(robot, config=canopen_config(plant, "canopen.record_can=false")).can_tap is None
    backend = CanopenBackend(robot, config=canopen_config(plant))
    tap = backend.can_tap
    assert tap is not None and tap.channel == "can0"
    watcher = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=plant.port, tcp_tune=True)
    watched: list[can.Message] = []
    stop = threading.Event()

    def watch() -> None:
        while not stop.is_set():
            msg = watcher.recv(timeout=0.05)
            if msg is not None:
                watched.append(msg)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    records: list[m.CanFrame] = []
    try:
        backend.start()
        commissioning = tap.drain()
        records += m.CanFrames.pack(commissioning.records, total=commissioning.total).frames()
        end = time.monotonic() + DEADLINE
        while set(backend.drive_states().values()) != {State402.SWITCH_ON_DISABLED}:
            assert time.monotonic() < end, "the drives never reported SWITCH ON DISABLED"
            backend.wait_next()
            backend.write(np.zeros(3), 0.0)
        backend.set_enabled(True)
        for _ in range(50):
            backend.wait_next()
            backend.write(np.array([0.1, -0.1, 0.0]), 10.0)
        batch = tap.drain()
        assert batch.dropped == 0
        records += m.CanFrames.pack(batch.records, total=batch.total).frames()
        sent = Counter((f.arbitration_id, f.data) for f in records if not f.rx and f.t >= 0.0)
        # every cyclic frame the tap says the master sent reached another client of the bus
        wait_until(
            lambda: all(Counter((w.arbitration_id, bytes(w.data)) for w in watched)[k] >= n for k, n in sent.items()),
            "the master's frames at the watcher",
        )
    finally:
        stop.set()
        thread.join()
        watcher.shutdown()
        backend.close()

    before = [f for f in records if f.t < 0.0]
    after = [f for f in records if f.t >= 0.0]
    assert [f.t for f in records] == sorted(f.t for f in records)
    ids_before_tx = {f.arbitration_id for f in before if not f.rx}
    ids_before_rx = {f.arbitration_id for f in before if f.rx}
    assert 0x000 in ids_before_tx  # NMT reset communication / start
    assert {0x601, 0x602, 0x603, 0x604} <= ids_before_tx  # SDO requests
    assert {0x581, 0x582, 0x583, 0x584} <= ids_before_rx  # SDO responses
    assert {0x701, 0x702, 0x703, 0x704} <= ids_before_rx  # boot-ups and heartbeats
    bootups = [f for f in before if f.rx and f.arbitration_id == 0x701 and f.data == b"\x00"]
    assert bootups, "no boot-up of node 1 in the commissioning frames"
    tx_after = Counter(f.arbitration_id for f in after if not f.rx)
    rx_after = Counter(f.arbitration_id for f in after if f.rx)
    assert tx_after[0x080] >= 50 and all(f.data == b"" for f in after if f.arbitration_id == 0x080)
    assert tx_after[0x77F] >= 1 and all(f.data == b"\x05" for f in after if f.arbitration_id == 0x77F)
    for node in (1, 2, 3, 4):
        assert tx_after[0x200 + node] >= 50  # RPDO1 per cycle
        assert rx_after[0x180 + node] >= 40  # TPDO1 per SYNC (a late one may still be in flight)
    assert all(rx_after[0x380 + node] >= 1 for node in (1, 2, 3))  # TPDO3: wheel positions every 10th SYNC
    enabled = [f for f in after if f.arbitration_id == 0x201 and f.data[:2] == b"\x0f\x00"]
    assert enabled and int.from_bytes(enabled[-1].data[2:4], "little", signed=True) == round(0.1e6 / 996)
    received = Counter((w.arbitration_id, bytes(w.data)) for w in watched)
    tpdos = Counter((f.arbitration_id, f.data) for f in after if f.rx and 0x181 <= f.arbitration_id <= 0x184)
    assert all(received[k] >= n for k, n in tpdos.items())  # what the tap received was on the bus
