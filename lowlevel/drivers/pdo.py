"""The compact PDO mapping of archer's CiA 402 drives as pure functions: frames, scaling, bus load.

The mapping (commissioned by :mod:`lowlevel.backends.canopen_commission`; PDO2 is ELMO's
binary-interpreter channel and is left alone), all fields little endian:

- RPDO1 0x200+n, synchronous (applied at the next SYNC): controlword 0x6040 (u16) + target
  torque 0x6071 (i16, ‰ of rated torque) — 4 bytes;
- TPDO1 0x180+n, every SYNC: statusword 0x6041 (u16) + velocity actual 0x606C (i32, counts/s)
  for a wheel, position actual 0x6064 (i32, counts of foot travel) for the foot — 6 bytes;
- TPDO3 0x380+n: position actual 0x6064 (i32) + following error actual 0x60F4 (i32, counts) —
  8 bytes; a wheel's every ``wheel_position_every`` SYNCs (between two, the wheel angle is
  extrapolated with the velocity), the foot's every ``telemetry_every`` SYNCs (its position is in
  TPDO1: only the following error is used);
- TPDO4 0x480+n, every ``telemetry_every`` SYNCs: current actual 0x6078 (i16, ‰ of rated
  current 0x6075) + DC link voltage 0x6079 (u32, mV) + drive temperature 0x22A2 (i16, 0.1 °C;
  the ELMO manufacturer object as modelled in ``hil/eds``) — 8 bytes, the most a frame holds,
  which is why the following error rides on TPDO3.

Bus load at 1 Mbit/s (bits per frame from 47 + 8·bytes to that plus the worst-case stuff
bits; heartbeats ≈ 0.6 %): per cycle SYNC 47–55, 4 RPDOs 4 × 79–95, 4 TPDO1 4 × 95–115,
wheel TPDO3 3/10 × 111–135 ≈ 33–41, foot TPDO3 1/50 × 111–135 ≈ 2–3, TPDO4 4/50 × 111–135 ≈
9–11 → 787–950 bits: **39–48 % at 500 Hz, 79–95 % at 1 kHz** (:func:`cycle_bits`; the telemetry
— TPDO4, the foot's TPDO3 and the wheels' 4 following-error bytes — adds 21–26 bits a cycle,
1.0–1.3 % at 500 Hz).

Also the CiA 402 bring-up step (:func:`bring_up_controlword`) and the names of the EMCY codes
the drives send. No I/O: parsers raise :class:`~lowlevel.drivers.errors.FrameError` on a frame
of the wrong length.
"""

from __future__ import annotations

import math
import struct

import can

from lowlevel.drivers.cia301 import RPDO_BASES
from lowlevel.drivers.cia402 import (
    CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    State402,
)
from lowlevel.drivers.errors import FrameError

_RPDO = struct.Struct("<Hh")
_TPDO1 = struct.Struct("<Hi")
_TPDO3 = struct.Struct("<ii")
_TPDO4 = struct.Struct("<hIh")
_INT16 = 32767
#: Names of the EMCY error codes (CiA 301 / ELMO) the fault messages quote.
EMCY_NAMES = {
    0x8311: "over-current",
    0x3120: "under-voltage",
    0x7300: "feedback error",
    0x8130: "heartbeat event",
    0x8140: "bus-off recovered",
    0x8210: "PDO length",
    0x8220: "PDO length exceeded",
    0xFF20: "STO",
}


def frame_bits_range(data_bytes: int) -> tuple[int, int]:
    """Bits of an 11-bit data frame with ``data_bytes`` bytes: without and with worst-case stuffing."""
    stuffed = 34 + 8 * data_bytes
    return 13 + stuffed, 13 + stuffed + (stuffed - 1) // 4


def cycle_bits(
    n_drives: int = 4, wheel_position_every: int = 10, n_wheels: int = 3, telemetry_every: int = 50
) -> tuple[float, float]:
    """(min, max) bits per cycle of the mapping above: SYNC + RPDO1s + TPDO1s + the TPDO3s' and TPDO4s' shares."""
    lo = hi = 0.0
    shares = (
        (_TPDO3.size, n_wheels / wheel_position_every),
        (_TPDO3.size, (n_drives - n_wheels) / telemetry_every),
        (_TPDO4.size, n_drives / telemetry_every),
    )
    for size, count in ((0, 1), (4, n_drives), (6, n_drives), *shares):
        a, b = frame_bits_range(size)
        lo, hi = lo + a * count, hi + b * count
    return lo, hi


def bus_load(rate_hz: float, bitrate: int = 1_000_000, **kwargs: int) -> tuple[float, float]:
    """(min, max) fraction of the bitrate the cyclic traffic uses at ``rate_hz``."""
    lo, hi = cycle_bits(**kwargs)
    return lo * rate_hz / bitrate, hi * rate_hz / bitrate


def torque_permille(torque_nm: float, rated_mnm: int) -> int:
    """Target torque 0x6071 (‰ of the rated torque, i16) for ``torque_nm`` N·m."""
    value = round(torque_nm * 1e6 / rated_mnm) if math.isfinite(torque_nm) else 0
    return max(-_INT16, min(_INT16, value))


def foot_motor_torque(cable_force_n: float, pulley_radius: float, gear_ratio: float) -> float:
    """Foot motor-shaft torque (N·m) for a cable pull (N): ``f · r / gear``; the cable cannot push."""
    return max(0.0, cable_force_n) * pulley_radius / gear_ratio


def rpdo_frame(node: int, controlword: int, torque: int) -> can.Message:
    """RPDO1 of ``node``: controlword (u16) + target torque (i16, ‰)."""
    return can.Message(arbitration_id=RPDO_BASES[0] + node, data=_RPDO.pack(controlword, torque), is_extended_id=False)


def parse_tpdo1(data: bytes) -> tuple[int, int]:
    """(statusword, velocity or position counts) of a TPDO1; :class:`FrameError` if not 6 bytes."""
    if len(data) != _TPDO1.size:
        raise FrameError(f"TPDO1 must carry {_TPDO1.size} bytes, got {len(data)}")
    statusword, value = _TPDO1.unpack(data)
    return int(statusword), int(value)


def parse_tpdo3(data: bytes) -> tuple[int, int]:
    """(position, following error) counts of a TPDO3; :class:`FrameError` if not 8 bytes."""
    if len(data) != _TPDO3.size:
        raise FrameError(f"TPDO3 must carry {_TPDO3.size} bytes, got {len(data)}")
    position, following_error = _TPDO3.unpack(data)
    return int(position), int(following_error)


def parse_tpdo4(data: bytes) -> tuple[int, int, int]:
    """(current ‰ of rated, DC link mV, temperature 0.1 °C) of a TPDO4; :class:`FrameError` if not 8 bytes."""
    if len(data) != _TPDO4.size:
        raise FrameError(f"TPDO4 must carry {_TPDO4.size} bytes, got {len(data)}")
    current, dc_mv, temperature = _TPDO4.unpack(data)
    return int(current), int(dc_mv), int(temperature)


def bring_up_controlword(state: State402, previous: int) -> int:
    """The next controlword of the enable sequence from ``state`` (``previous`` for the reset edge)."""
    if state is State402.FAULT:
        return CW_FAULT_RESET if previous == CW_DISABLE_VOLTAGE else CW_DISABLE_VOLTAGE
    if state is State402.SWITCH_ON_DISABLED:
        return CW_SHUTDOWN
    if state is State402.READY_TO_SWITCH_ON:
        return CW_SWITCH_ON
    if state in (State402.SWITCHED_ON, State402.OPERATION_ENABLED):
        return CW_ENABLE_OPERATION
    return CW_DISABLE_VOLTAGE
