"""The VN-100 over the HIL's serial-over-TCP transport (``hil.imu.transport = "tcp"``).

The same reader (:class:`lowlevel.drivers.vn100.Vn100Reader`, pyserial's ``socket://`` URL handler)
and parser as on the pty, on real sockets on 127.0.0.1: packets arrive with their values, garbage
and dropouts behave as on the pty, one client at a time (a second is closed, a restarted reader is
taken), a refused connection and a taken port give errors saying what to do, and the canopen
backend opens the URL, reconnects after a restart and reports a refused connection clearly. The
supervisor's reactions to the injected IMU faults over TCP are in tests/test_hil_faults.py. Waits
are bounded by a deadline, never asserted as a time.
"""

from __future__ import annotations

import re
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import serial

from core.errors import ConfigError
from core.params import Robot
from hil.config import load_hil_config
from hil.errors import HilError
from hil.imu import ImuSimulator, PtyTransport, TcpTransport, open_transport
from hil.plant import Plant
from hil.remote import PlantProcess
from lowlevel.backends.canopen import CanopenBackend
from lowlevel.canopen_config import load_canopen_config
from lowlevel.drivers.vn100 import Vn100ConnectionError, Vn100Error, Vn100Reader, Vn100Sample, parse_socket_url
from lowlevel.errors import LowlevelError

DEADLINE = 5.0  # s: bound on waiting for bytes on loopback (never asserted)
Q = np.array([0.9238795, 0.0, 0.3826834, 0.0])
W = np.array([0.1, -0.2, 0.3])


def read_until(reader: Vn100Reader, n: int) -> list[Vn100Sample]:
    """Samples from ``reader`` until there are ``n`` or :data:`DEADLINE` s passed."""
    samples: list[Vn100Sample] = []
    end = time.monotonic() + DEADLINE
    while len(samples) < n and time.monotonic() < end:
        samples += reader.read()
    return samples


def wait_for(done: Callable[[], bool], step: Callable[[], object] = lambda: time.sleep(0.005)) -> bool:
    """Run ``step`` until ``done()`` or :data:`DEADLINE` s passed; whether ``done()``."""
    end = time.monotonic() + DEADLINE
    while not done():
        if time.monotonic() > end:
            return False
        step()
    return True


def refusing_port() -> Iterator[int]:
    """A loopback port bound but not listening: a connection to it is refused while it is held."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        yield s.getsockname()[1]


@pytest.fixture(scope="session")
def robot(robot_hw: Robot) -> Robot:
    """The canopen backend runs the hardware limits, as the HIL's drives and twin do (the sim ones
    need an explicit opt-in: lowlevel/drive_limits.py)."""
    return robot_hw


@pytest.fixture
def refused_port() -> Iterator[int]:
    yield from refusing_port()


@pytest.fixture(params=["pty", "tcp"])
def imu(request: pytest.FixtureRequest) -> Iterator[ImuSimulator]:
    """A simulator on each transport (TCP on an ephemeral port)."""
    with ImuSimulator(lambda: (Q, W), rate_hz=800.0, transport=open_transport(request.param, 0)) as sim:
        yield sim


# --------------------------------------------------------------------------- the byte stream


def test_reader_receives_what_the_simulator_writes(imu: ImuSimulator) -> None:
    with Vn100Reader(imu.path, timeout=0.05) as reader:
        for k in range(20):
            assert imu.write_packet(Q, W * k, t=k * 0.001)
        imu.inject_garbage(25)
        assert imu.write_packet(Q, -W, t=1.0)
        samples = read_until(reader, 21)
        assert len(samples) == 21
        for k, sample in enumerate(samples[:20]):
            np.testing.assert_allclose(sample.angular_rate_body, W * k, rtol=1e-6)
            np.testing.assert_allclose(sample.quat_wxyz, Q, atol=1e-7)
            assert sample.time_startup == pytest.approx(k * 0.001)
        np.testing.assert_allclose(samples[-1].angular_rate_body, -W, rtol=1e-6)
        assert reader.parser.stats.garbage_bytes > 0
        assert imu.garbage_written == 25
        imu.dropout(10.0)
        assert not imu.write_packet(Q, W)
        assert imu.packets_dropped == 1


def test_poll_reads_a_backlog_at_once(imu: ImuSimulator) -> None:
    """After a stall the reader takes everything queued in one poll (pyserial's socket ``in_waiting``
    only says 0 or 1: the reader reads in chunks instead)."""
    with Vn100Reader(imu.path, timeout=0.0) as reader:
        for k in range(150):  # 6300 bytes: more than one 4096-byte chunk
            assert imu.write_packet(Q, W, t=k * 0.00125)
        got: list[Vn100Sample] = []
        assert wait_for(
            lambda: len(got) == 150 or reader.parser.stats.packets >= 150, lambda: got.extend(reader.poll())
        )
        assert len(got) == 150


def test_simulator_thread_streams_over_tcp() -> None:
    with ImuSimulator(lambda: (Q, W), rate_hz=500.0, transport=TcpTransport(0)) as imu:
        with Vn100Reader(imu.path, timeout=0.05) as reader:
            reader.start()
            imu.start()
            assert wait_for(lambda: reader.parser.stats.packets >= 10)
            latest = reader.latest()
            assert latest is not None
            np.testing.assert_allclose(latest[0].angular_rate_body, W, rtol=1e-6)
            assert reader.parser.stats.crc_errors == 0


def test_nothing_queues_without_a_client() -> None:
    """Packets written while no lowlevel is connected are dropped, not delivered stale later."""
    with ImuSimulator(lambda: (Q, W), transport=TcpTransport(0)) as imu:
        assert not imu.write_packet(Q, W, t=0.5)
        assert imu.packets_dropped == 1
        with Vn100Reader(imu.path, timeout=0.05) as reader:
            assert imu.write_packet(Q, W, t=1.0)
            samples = read_until(reader, 1)
            assert [s.time_startup for s in samples] == [pytest.approx(1.0)]


# --------------------------------------------------------------------------- one client at a time


def test_second_client_is_closed_and_a_restarted_one_is_taken() -> None:
    transport = TcpTransport(0)
    with ImuSimulator(lambda: (Q, W), transport=transport) as imu:
        first = Vn100Reader(imu.path, timeout=0.05)
        assert imu.write_packet(Q, W, t=0.1)
        assert len(read_until(first, 1)) == 1
        with Vn100Reader(imu.path, timeout=0.05) as second:
            assert imu.write_packet(Q, W, t=0.2)  # accepts and closes the second: the first keeps the stream
            with pytest.raises(serial.SerialException, match="disconnected"):
                end = time.monotonic() + DEADLINE
                while time.monotonic() < end:
                    second.read()
        assert transport.clients_refused == 1
        assert [s.time_startup for s in read_until(first, 1)] == [pytest.approx(0.2)]
        first.close()  # the lowlevel stops (or dies: the kernel closes its socket the same way)
        with Vn100Reader(imu.path, timeout=0.05) as restarted:
            assert imu.write_packet(Q, 2 * W, t=0.3)
            samples = read_until(restarted, 1)
            assert len(samples) == 1
            np.testing.assert_allclose(samples[0].angular_rate_body, 2 * W, rtol=1e-6)
        assert transport.clients_accepted == 2 and transport.disconnects == 1


def test_server_gone_is_a_port_error_for_the_reader() -> None:
    imu = ImuSimulator(lambda: (Q, W), transport=TcpTransport(0))
    with Vn100Reader(imu.path, timeout=0.05) as reader:
        assert imu.write_packet(Q, W)
        assert len(read_until(reader, 1)) == 1
        imu.close()
        with pytest.raises(OSError):  # serial.SerialException: the backend's `imu_lost` "VN-100 port error"
            end = time.monotonic() + DEADLINE
            while time.monotonic() < end:
                reader.poll()


# --------------------------------------------------------------------------- errors that say what to do


def test_refused_connection_says_to_start_archer_hil(refused_port: int) -> None:
    with pytest.raises(Vn100ConnectionError, match=r"connection refused.*start `archer hil`"):
        Vn100Reader(f"socket://127.0.0.1:{refused_port}")


def test_taken_port_is_a_clear_error() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        with pytest.raises(HilError, match=re.escape(f"127.0.0.1:{port} is already in use") + r".*hil\.imu\.port"):
            TcpTransport(port)


@pytest.mark.parametrize(
    "url",
    ["socket://127.0.0.1", "socket://:29537", "socket://h:99999", "rfc2217://h:1", "socket://h:1?logging=debug"],
)
def test_malformed_urls_are_rejected(url: str) -> None:
    with pytest.raises(Vn100Error, match="socket://HOST:PORT"):
        parse_socket_url(url)
    with pytest.raises(ConfigError, match="socket://HOST:PORT"):
        load_canopen_config(overrides=[f'canopen.imu.path="{url}"'])


def test_socket_urls_and_devices_are_accepted() -> None:
    assert parse_socket_url("socket://127.0.0.1:29537") == ("127.0.0.1", 29537)
    assert load_canopen_config(overrides=['canopen.imu.path="socket://localhost:2000"']).imu.path.endswith(":2000")
    assert load_canopen_config(overrides=['canopen.imu.path="/dev/ttyUSB0"']).imu.path == "/dev/ttyUSB0"


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ('hil.imu.transport="serial"', "transport"),
        ("hil.imu.port=0", "port"),
        ("hil.imu.port=70000", "port"),
        ('hil.imu.host="127.0.0.1"', "host"),  # unknown key
    ],
)
def test_hil_imu_settings_are_validated(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_hil_config(overrides=[override])


def test_tcp_port_must_differ_from_the_bus() -> None:
    with pytest.raises(ConfigError, match=r"bus\.port"):
        load_hil_config(overrides=['hil.imu.transport="tcp"', "hil.imu.port=29536"])
    assert load_hil_config(overrides=['hil.imu.transport="tcp"']).imu.port == 29537


def test_plant_serves_tcp_without_a_link(robot: Robot, tmp_path: Path) -> None:
    link = tmp_path / "imu"
    config = load_hil_config(overrides=['hil.imu.transport="tcp"', 'hil.plant.stand="always"'])
    plant = Plant(robot, config, port=0, imu_link=str(link), imu_port=0)
    with plant:
        assert plant.imu_path.startswith("socket://127.0.0.1:") and plant.imu_link == plant.imu_path
        assert not link.exists() and not link.is_symlink()
        with Vn100Reader(plant.imu_path, timeout=0.05) as reader:
            assert len(read_until(reader, 3)) >= 3
    assert isinstance(open_transport("pty"), PtyTransport)


# --------------------------------------------------------------------------- the canopen backend over TCP


@pytest.fixture(scope="module")
def plant_process() -> Iterator[PlantProcess]:
    with PlantProcess() as process:
        yield process


def backend_on(plant: PlantProcess, robot: Robot, path: str, **extra: object) -> CanopenBackend:
    """A canopen backend on ``plant``'s bus reading the VN-100 at ``path``, detectors not under test relaxed."""
    overrides = [f"canopen.bus.port={plant.port}", f'canopen.imu.path="{path}"', 'canopen.mocap.source="none"']
    settings = {"consumer_timeout_ms": 500, "drive_heartbeat_timeout_ms": 1000, "imu.timeout": 1.0, **extra}
    overrides += [f"canopen.{k}={v}" for k, v in settings.items()]
    return CanopenBackend(robot, config=load_canopen_config(overrides=overrides))


def test_backend_reads_over_tcp_and_reconnects_after_a_restart(plant_process: PlantProcess, robot: Robot) -> None:
    config = load_hil_config(overrides=['hil.imu.transport="tcp"', 'hil.plant.stand="always"'])
    info = plant_process.open(config)
    try:
        assert info.imu_link.startswith("socket://127.0.0.1:")
        for _ in range(2):  # the second backend is a restarted lowlevel: the server takes it
            backend = backend_on(plant_process, robot, info.imu_link)
            try:
                assert samples_flow(backend)
                assert "imu_lost" not in [code for code, _ in backend.poll_faults()]
            finally:
                backend.close()
    finally:
        plant_process.close_plant()


def samples_flow(backend: CanopenBackend, n: int = 20) -> bool:
    """Start ``backend`` and run cycles until it has read ``n`` more VN-100 samples (or the deadline)."""
    backend.start()
    start = backend.stats.imu_samples

    def cycle() -> None:
        backend.wait_next()
        backend.write(np.zeros(3), 0.0)

    return wait_for(lambda: backend.stats.imu_samples > start + n, cycle)


def test_backend_refused_connection_is_a_clear_error(
    plant_process: PlantProcess, robot: Robot, refused_port: int
) -> None:
    plant_process.open(load_hil_config(overrides=['hil.plant.stand="always"']))
    try:
        backend = backend_on(plant_process, robot, f"socket://127.0.0.1:{refused_port}", **{"imu.wait": 0.2})
        with pytest.raises(LowlevelError, match=r"connection refused.*start `archer hil`"):
            backend.start()
    finally:
        plant_process.close_plant()
