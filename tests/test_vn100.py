"""VN-100 binary packets: codec, CRC, resync, and a real pty read through pyserial."""

from __future__ import annotations

import time

import numpy as np
import pytest

from hil.imu import ImuSimulator
from lowlevel.drivers.errors import Vn100Error
from lowlevel.drivers.vn100 import (
    Vn100Parser,
    Vn100Reader,
    Vn100Sample,
    crc16_ccitt,
    decode_vn100,
    encode_vn100,
    packet_size,
)

Q = np.array([0.8806, 0.3646, -0.2795, 0.1160])
Q = Q / np.linalg.norm(Q)
W = np.array([0.1, -2.5, 30.0])


def test_crc_reference_value() -> None:
    assert crc16_ccitt(b"123456789") == 0x31C3  # CRC-16/XMODEM check value


def test_round_trip_and_layout() -> None:
    packet = encode_vn100(Q, W, time_startup=12.5)
    assert len(packet) == 42 == packet_size(0x0031)
    assert packet[:4] == bytes((0xFA, 0x01, 0x31, 0x00))
    assert crc16_ccitt(packet[1:]) == 0
    sample = decode_vn100(packet)
    np.testing.assert_allclose(sample.quat_wxyz, Q, atol=1e-7)
    np.testing.assert_allclose(sample.angular_rate_body, W, rtol=1e-6)
    assert sample.time_startup == pytest.approx(12.5)
    # On the wire the quaternion is scalar last (x, y, z, w).
    xyzw = np.frombuffer(packet[12:28], dtype="<f4")
    np.testing.assert_allclose(xyzw, [Q[1], Q[2], Q[3], Q[0]], atol=1e-7)


def test_crc_catches_every_single_bit_flip() -> None:
    packet = encode_vn100(Q, W)
    for bit in range(8, len(packet) * 8):
        corrupted = bytearray(packet)
        corrupted[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(Vn100Error):
            decode_vn100(bytes(corrupted))
    parser = Vn100Parser()
    corrupted = bytearray(packet)
    corrupted[20] ^= 0x10
    assert parser.feed(bytes(corrupted)) == []
    assert parser.stats.crc_errors == 1


def test_resync_after_garbage_and_split_reads() -> None:
    rng = np.random.default_rng(0)
    packets = [encode_vn100(Q, W * k, time_startup=k * 0.00125) for k in range(50)]
    stream = bytearray()
    for k, packet in enumerate(packets):
        stream += bytes(rng.integers(0, 256, size=k % 7, dtype=np.uint8))
        if k % 10 == 3:
            stream += b"\xfa\x01\x31\x00" + bytes(10)  # a fake header
        stream += packet
    parser = Vn100Parser()
    samples = []
    cuts = np.sort(rng.choice(len(stream), size=80, replace=False))
    for chunk in np.split(np.frombuffer(bytes(stream), dtype=np.uint8), cuts):
        samples += parser.feed(chunk.tobytes())
    assert len(samples) == len(packets)
    assert [s.time_startup for s in samples] == pytest.approx([k * 0.00125 for k in range(50)])
    assert parser.stats.packets == 50 and parser.stats.garbage_bytes > 0


def test_unsupported_groups_are_skipped() -> None:
    parser = Vn100Parser()
    samples = parser.feed(b"\xfa\x04\x01\x00" + bytes(8) + encode_vn100(Q, W))
    assert len(samples) == 1 and parser.stats.unsupported >= 1


def test_pty_read_through_pyserial() -> None:
    with ImuSimulator(lambda: (Q, W), rate_hz=800.0) as imu, Vn100Reader(imu.path, timeout=0.05) as reader:
        for k in range(20):
            assert imu.write_packet(Q, W * k, t=k * 0.001)
        imu.inject_garbage(25)
        assert imu.write_packet(Q, -W, t=1.0)
        samples: list[Vn100Sample] = []
        deadline = time.monotonic() + 5.0
        while len(samples) < 21 and time.monotonic() < deadline:
            samples += reader.read()
        assert len(samples) == 21
        np.testing.assert_allclose(samples[5].angular_rate_body, 5 * W, rtol=1e-6)
        np.testing.assert_allclose(samples[-1].angular_rate_body, -W, rtol=1e-6)
        np.testing.assert_allclose(samples[0].quat_wxyz, Q, atol=1e-7)
        imu.dropout(10.0)
        assert not imu.write_packet(Q, W)
        assert imu.packets_dropped == 1 and imu.garbage_written == 25


def test_simulator_thread_streams_packets() -> None:
    with ImuSimulator(lambda: (Q, W), rate_hz=500.0) as imu, Vn100Reader(imu.path, timeout=0.05) as reader:
        reader.start()
        imu.start()
        deadline = time.monotonic() + 5.0
        while reader.parser.stats.packets < 10 and time.monotonic() < deadline:
            time.sleep(0.01)
        latest = reader.latest()
        assert latest is not None
        np.testing.assert_allclose(latest[0].angular_rate_body, W, rtol=1e-6)
        assert reader.parser.stats.crc_errors == 0
