"""The PDO codecs of lowlevel.drivers.pdo against golden bytes, hand-computed from the mapping of
its docstring (little endian: RPDO1 = controlword u16 + target torque i16, TPDO1 = statusword u16 +
velocity / position i32, TPDO3 = position i32 + following error i32, TPDO4 = current i16 + DC link
u32 + temperature i16), and the bus-load bit counts."""

from __future__ import annotations

import pytest

from lowlevel.drivers.cia402 import State402, decode_statusword
from lowlevel.drivers.errors import FrameError
from lowlevel.drivers.pdo import (
    bring_up_controlword,
    bus_load,
    cycle_bits,
    foot_motor_torque,
    frame_bits_range,
    parse_tpdo1,
    parse_tpdo3,
    parse_tpdo4,
    rpdo_frame,
    torque_permille,
)


@pytest.mark.parametrize(
    ("node", "controlword", "torque", "cob_id", "data"),
    [
        (3, 0x0F, 500, 0x203, b"\x0f\x00\xf4\x01"),  # enable operation, +500 ‰ = 0x01F4
        (1, 0x06, -1, 0x201, b"\x06\x00\xff\xff"),  # shutdown, -1 ‰ = 0xFFFF
        (127, 0x80, -32767, 0x27F, b"\x80\x00\x01\x80"),  # fault reset, -32767 ‰ = 0x8001
        (4, 0x02, 32767, 0x204, b"\x02\x00\xff\x7f"),  # quick stop, +32767 ‰ = 0x7FFF
    ],
)
def test_rpdo1_golden_bytes(node: int, controlword: int, torque: int, cob_id: int, data: bytes) -> None:
    frame = rpdo_frame(node, controlword, torque)
    assert frame.arbitration_id == cob_id
    assert not frame.is_extended_id and not frame.is_remote_frame
    assert frame.dlc == 4
    assert bytes(frame.data) == data


@pytest.mark.parametrize(
    ("data", "statusword", "value"),
    [
        (b"\x37\x06\x00\x90\x01\x00", 0x0637, 102400),  # OPERATION ENABLED, one wheel rev/s
        (b"\x27\x02\x00\x38\xfe\xff", 0x0227, -116736),  # 0xFFFE3800
        (b"\x08\x00\x00\x00\x00\x80", 0x0008, -(2**31)),  # FAULT, i32 minimum
    ],
)
def test_tpdo1_golden_bytes(data: bytes, statusword: int, value: int) -> None:
    assert parse_tpdo1(data) == (statusword, value)


def test_tpdo1_statuswords_decode_to_their_states() -> None:
    assert decode_statusword(parse_tpdo1(b"\x37\x06\x00\x00\x00\x00")[0]) is State402.OPERATION_ENABLED
    assert decode_statusword(parse_tpdo1(b"\x08\x00\x00\x00\x00\x00")[0]) is State402.FAULT


def test_tpdo3_golden_bytes() -> None:
    assert parse_tpdo3(b"\x00\x00\x01\x00\x66\x00\x00\x00") == (65536, 102)
    assert parse_tpdo3(b"\xff\xff\xff\xff\x9a\xff\xff\xff") == (-1, -102)
    assert parse_tpdo3(b"\xff\xff\xff\x7f\x00\x00\x00\x80") == (2**31 - 1, -(2**31))


@pytest.mark.parametrize(
    ("data", "current", "dc_mv", "temperature"),
    [
        (b"\xf6\x01\x80\xbb\x00\x00\xfd\x00", 502, 48000, 253),  # +502 ‰, 48.000 V = 0xBB80, 25.3 °C
        (b"\x06\xff\x30\x75\x00\x00\x9a\x01", -250, 30000, 410),  # -250 ‰ = 0xFF06, 30 V = 0x7530, 41.0 °C
        (b"\x00\x80\xff\xff\xff\xff\xce\xff", -32768, 2**32 - 1, -50),  # i16 minimum, u32 maximum, -5.0 °C
    ],
)
def test_tpdo4_golden_bytes(data: bytes, current: int, dc_mv: int, temperature: int) -> None:
    assert parse_tpdo4(data) == (current, dc_mv, temperature)


@pytest.mark.parametrize("data", [b"", b"\x00" * 4, b"\x00" * 6, b"\x00" * 7])
def test_a_tpdo4_of_the_wrong_length_is_a_frame_error(data: bytes) -> None:
    with pytest.raises(FrameError, match="TPDO4 must carry 8 bytes"):
        parse_tpdo4(data)


@pytest.mark.parametrize("data", [b"", b"\x00\x01", b"\x00" * 5, b"\x00" * 7, b"\x00" * 8])
def test_a_tpdo1_of_the_wrong_length_is_a_frame_error(data: bytes) -> None:
    with pytest.raises(FrameError, match="TPDO1 must carry 6 bytes"):
        parse_tpdo1(data)


@pytest.mark.parametrize("data", [b"", b"\x00" * 3, b"\x00" * 4, b"\x00" * 6, b"\x00" * 7])
def test_a_tpdo3_of_the_wrong_length_is_a_frame_error(data: bytes) -> None:
    with pytest.raises(FrameError, match="TPDO3 must carry 8 bytes"):
        parse_tpdo3(data)


def test_frame_bits_of_the_mapped_frames() -> None:
    # 47 + 8·bytes bits unstuffed; worst-case stuffing adds (34 + 8·bytes − 1) // 4.
    assert frame_bits_range(0) == (47, 55)  # SYNC
    assert frame_bits_range(4) == (79, 95)  # RPDO1, TPDO3
    assert frame_bits_range(6) == (95, 115)  # TPDO1
    assert frame_bits_range(8) == (111, 135)


def test_cycle_bits_of_the_compact_mapping() -> None:
    lo, hi = cycle_bits()
    # SYNC, 4 RPDO1, 4 TPDO1, 3 wheel TPDO3 every 10th, the foot's TPDO3 and 4 TPDO4 every 50th SYNC
    assert lo == pytest.approx(47 + 4 * 79 + 4 * 95 + 0.3 * 111 + 0.02 * 111 + 0.08 * 111)  # 787.4
    assert hi == pytest.approx(55 + 4 * 95 + 4 * 115 + 0.3 * 135 + 0.02 * 135 + 0.08 * 135)  # 949.0


def test_the_telemetry_adds_about_one_percent_of_the_bus_at_500_hz() -> None:
    lo, hi = bus_load(500.0)
    # Before the telemetry: wheel TPDO3 of 4 bytes (79–95 bits), no foot TPDO3, no TPDO4.
    before_lo, before_hi = (47 + 4 * 79 + 4 * 95 + 0.3 * 79) * 500 / 1e6, (55 + 4 * 95 + 4 * 115 + 0.3 * 95) * 500 / 1e6
    assert lo - before_lo == pytest.approx((0.3 * 32 + 0.02 * 111 + 0.08 * 111) * 500 / 1e6)  # 1.04 %
    assert hi - before_hi == pytest.approx((0.3 * 40 + 0.02 * 135 + 0.08 * 135) * 500 / 1e6)  # 1.28 %


def test_bus_load_of_the_compact_mapping() -> None:
    lo500, hi500 = bus_load(500.0)
    lo1k, hi1k = bus_load(1000.0)
    assert 0.39 <= lo500 < hi500 <= 0.48  # 39.3–47.5 %
    assert 0.78 <= lo1k < hi1k <= 0.95  # the telemetry adds 2.1–2.6 % at 1 kHz


def test_torque_scaling_and_pull_only_cable() -> None:
    assert torque_permille(0.498, 996) == 500
    assert torque_permille(1e6, 996) == 32767 and torque_permille(-1e6, 996) == -32767
    assert torque_permille(float("nan"), 996) == 0
    assert foot_motor_torque(100.0, 0.0375, 3.0) == pytest.approx(1.25)
    assert foot_motor_torque(-50.0, 0.0375, 3.0) == 0.0
    with pytest.raises(FrameError):
        parse_tpdo1(b"\x00\x01")


def test_bring_up_sequence_from_every_state() -> None:
    assert bring_up_controlword(State402.SWITCH_ON_DISABLED, 0) == 0x06
    assert bring_up_controlword(State402.READY_TO_SWITCH_ON, 0x06) == 0x07
    assert bring_up_controlword(State402.SWITCHED_ON, 0x07) == 0x0F
    assert bring_up_controlword(State402.FAULT, 0x00) == 0x80  # rising edge of fault reset
    assert bring_up_controlword(State402.FAULT, 0x80) == 0x00
    assert bring_up_controlword(State402.QUICK_STOP_ACTIVE, 0x02) == 0x00
