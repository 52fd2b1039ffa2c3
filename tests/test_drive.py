"""The simulated CiA 402 drive as a pure state object, driven with a fake clock."""

from __future__ import annotations

import math
import struct

import can
import pytest

from core.params import Robot
from hil.drive import Drive, drive_configs, foot_drive_config, wheel_drive_config
from lowlevel.drivers import cia301
from lowlevel.drivers.cia402 import State402, decode_statusword, next_state

DT = 0.001  # s, one bus tick


class Bench:
    """A drive, its clock, and everything it sent."""

    def __init__(self, drive: Drive):
        self.drive = drive
        self.t = 0.0
        self.sent: list[can.Message] = []
        self.sent += drive.power_on()

    def tick(self, n: int = 1) -> list[can.Message]:
        out = []
        for _ in range(n):
            self.t += DT
            out += self.drive.tick(DT, self.t)
        self.sent += out
        return out

    def rx(self, cob: int, data: bytes) -> list[can.Message]:
        out = self.drive.handle(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
        self.sent += out
        return out

    def sdo(self, data: bytes) -> bytes:
        out = [m for m in self.rx(0x600 + self.drive.node_id, data) if m.arbitration_id == 0x580 + self.drive.node_id]
        assert len(out) == 1
        return bytes(out[0].data)

    def write(self, index: int, sub: int, payload: bytes) -> int | None:
        """Expedited download; None on success, else the abort code."""
        command = 0x23 | ((4 - len(payload)) << 2)
        reply = self.sdo(struct.pack("<BHB", command, index, sub) + payload.ljust(4, b"\0"))
        return None if reply[0] == 0x60 else struct.unpack_from("<I", reply, 4)[0]

    def read(self, index: int, sub: int) -> bytes:
        """Upload (expedited or segmented); the data (a failed read fails the test)."""
        result = self.upload(index, sub)
        assert isinstance(result, bytes), f"abort 0x{result:08X}"
        return result

    def upload(self, index: int, sub: int) -> bytes | int:
        """Upload (expedited or segmented); the data, or the abort code (int)."""
        reply = self.sdo(struct.pack("<BHB4x", 0x40, index, sub))
        if reply[0] == 0x80:
            return int(struct.unpack_from("<I", reply, 4)[0])
        if reply[0] & 0x02:
            return reply[4 : 8 - ((reply[0] >> 2) & 3)]
        size = struct.unpack_from("<I", reply, 4)[0]
        data, toggle = b"", 0
        while True:
            seg = self.sdo(bytes((0x60 | toggle << 4,)) + bytes(7))
            assert (seg[0] >> 4) & 1 == toggle
            data += seg[1 : 8 - ((seg[0] >> 1) & 7)]
            toggle ^= 1
            if seg[0] & 1:
                break
        assert len(data) == size
        return data

    def nmt(self, command: int) -> list[can.Message]:
        return self.rx(0x000, bytes((command, self.drive.node_id)))

    def cw(self, value: int) -> None:
        assert self.write(0x6040, 0, struct.pack("<H", value)) is None

    def enable(self) -> None:
        assert self.write(0x6060, 0, b"\x0a") is None
        for value in (0x06, 0x07, 0x0F):
            self.cw(value)
        assert self.drive.state is State402.OPERATION_ENABLED


@pytest.fixture
def bench(robot: Robot) -> Bench:
    return Bench(Drive(wheel_drive_config(robot, 1)))


def _u16(value: int) -> bytes:
    return struct.pack("<H", value)


def _u32(value: int) -> bytes:
    return struct.pack("<I", value)


def test_configs_follow_the_robot(robot: Robot, robot_hw: Robot) -> None:
    configs = drive_configs(robot)
    assert [c.node_id for c in configs] == [1, 2, 3, 4]
    wheel = configs[0]
    assert wheel.rated_current_ma == 12000 and wheel.rated_torque_mnm == 996
    assert wheel.counts_per_unit == pytest.approx(102400 / (2 * math.pi))
    assert wheel_drive_config(robot_hw, 1).max_torque_permille == round(1.5 / 0.996 * 1000)
    foot = foot_drive_config(robot)
    assert foot.counts_per_unit == 512_000.0 and foot.kind == "foot"


def test_power_on_sends_boot_up_and_enters_pre_operational(bench: Bench) -> None:
    assert [(m.arbitration_id, bytes(m.data)) for m in bench.sent] == [(0x701, b"\x00")]
    assert bench.drive.nmt_state is cia301.NmtState.PRE_OPERATIONAL
    assert bench.drive.state is State402.SWITCH_ON_DISABLED


def test_heartbeat_producer_period(bench: Bench) -> None:
    assert bench.write(0x1017, 0, _u16(10)) is None
    out = bench.tick(100)
    beats = [m for m in out if m.arbitration_id == 0x701]
    assert 10 <= len(beats) <= 11 and all(bytes(m.data) == b"\x7f" for m in beats)
    bench.drive.stop_heartbeat()
    assert not [m for m in bench.tick(50) if m.arbitration_id == 0x701]


def test_sdo_expedited_and_segmented_transfers(bench: Bench) -> None:
    assert bench.read(0x1018, 1) == _u32(0x9A)
    assert bench.read(0x1008, 0) == b"Gold Solo Twitter (archer HIL)"
    assert bench.write(0x6072, 0, _u16(500)) is None
    assert bench.read(0x6072, 0) == _u16(500)
    # Segmented download of a 4-byte object: initiate with size, then one segment of 4 bytes.
    reply = bench.sdo(struct.pack("<BHBI", 0x21, 0x6076, 0, 4))
    assert reply[0] == 0x60
    reply = bench.sdo(bytes((0x00 | (3 << 1) | 1,)) + _u32(1234) + bytes(3))
    assert reply[0] == 0x20
    assert bench.read(0x6076, 0) == _u32(1234)


@pytest.mark.parametrize(
    ("request_bytes", "code"),
    [
        (struct.pack("<BHB4x", 0x40, 0x2000, 0), 0x06020000),  # no such object
        (struct.pack("<BHB4x", 0x40, 0x1018, 9), 0x06090011),  # no such subindex
        (struct.pack("<BHBH2x", 0x2B, 0x6041, 0, 0), 0x06010002),  # statusword is read-only
        (struct.pack("<BHBI", 0x23, 0x6072, 0, 0), 0x06070010),  # 4 bytes into a u16
        (struct.pack("<BHB4x", 0xE0, 0x6040, 0), 0x05040001),  # unknown command specifier
        (struct.pack("<BHB4x", 0xA0, 0x1008, 0), 0x05040001),  # block upload unsupported
        (struct.pack("<BHBI", 0x21, 0x1008, 0, 10), 0x06010002),  # segmented write of a const
        (struct.pack("<BHBh2x", 0x2B, 0x6007, 0, 9), 0x06090031),  # above the EDS high limit
        (struct.pack("<BHBb3x", 0x2F, 0x6060, 0, 1), 0x06090030),  # mode 1 unsupported
        (bytes((0x60,)) + bytes(7), 0x05040001),  # upload segment without a transfer
    ],
)
def test_sdo_abort_codes(bench: Bench, request_bytes: bytes, code: int) -> None:
    reply = bench.sdo(request_bytes)
    assert reply[0] == 0x80
    assert struct.unpack_from("<I", reply, 4)[0] == code


def test_sdo_toggle_error_and_timeout(bench: Bench) -> None:
    assert bench.sdo(struct.pack("<BHBI", 0x21, 0x6076, 0, 4))[0] == 0x60
    reply = bench.sdo(bytes((0x10 | (3 << 1) | 1,)) + bytes(7))  # toggle 1 first: wrong
    assert struct.unpack_from("<I", reply, 4)[0] == 0x05030000
    assert bench.sdo(struct.pack("<BHB4x", 0x40, 0x1008, 0))[0] == 0x41
    aborts = [m for m in bench.tick(1100) if m.arbitration_id == 0x581]
    assert len(aborts) == 1 and struct.unpack_from("<I", bytes(aborts[0].data), 4)[0] == 0x05040000


def _map_tpdo1(bench: Bench, entries: list[int], trans_type: int = 1) -> None:
    assert bench.write(0x1800, 1, _u32(0x80000181)) is None
    assert bench.write(0x1800, 2, bytes((trans_type,))) is None
    assert bench.write(0x1A00, 0, b"\x00") is None
    for sub, entry in enumerate(entries, start=1):
        assert bench.write(0x1A00, sub, _u32(entry)) is None
    assert bench.write(0x1A00, 0, bytes((len(entries),))) is None
    assert bench.write(0x1800, 1, _u32(0x181)) is None


def test_pdo_mapping_rules(bench: Bench) -> None:
    assert bench.write(0x1A00, 0, b"\x00") == 0x08000022  # PDO still valid
    assert bench.write(0x1800, 1, _u32(0x182)) == 0x06090030  # COB-ID change while valid
    assert bench.write(0x1800, 1, _u32(0x80000181)) is None
    assert bench.write(0x1A00, 1, _u32(0x60410010)) == 0x08000022  # count not 0
    assert bench.write(0x1A00, 0, b"\x00") is None
    assert bench.write(0x1A00, 1, _u32(0x20000010)) == 0x06020000  # no such object
    assert bench.write(0x1A00, 1, _u32(0x10080008)) == 0x06040041  # string not mappable
    assert bench.write(0x1A00, 1, _u32(0x60410020)) == 0x06040041  # wrong length
    for sub in range(1, 4):
        assert bench.write(0x1A00, sub, _u32(0x60640020)) is None
    assert bench.write(0x1A00, 0, b"\x03") == 0x06040042  # 12 bytes
    assert bench.write(0x1600, 1, _u32(0x60410010)) == 0x08000022  # RPDO1 valid
    assert bench.write(0x1400, 1, _u32(0x80000201)) is None
    assert bench.write(0x1600, 0, b"\x00") is None
    assert bench.write(0x1600, 1, _u32(0x60410010)) == 0x06040041  # statusword not writable


def test_tpdos_follow_sync_transmission_type_and_nmt_state(bench: Bench) -> None:
    _map_tpdo1(bench, [0x60640020, 0x606C0020], trans_type=2)
    bench.drive.set_feedback(1.0, -2.0)
    assert bench.drive.on_sync() == []  # pre-operational: no PDOs
    bench.nmt(0x01)
    out = bench.drive.on_sync() + bench.drive.on_sync() + bench.drive.on_sync() + bench.drive.on_sync()
    assert [m.arbitration_id for m in out] == [0x181, 0x181]  # every 2nd SYNC
    position, velocity = struct.unpack("<ii", bytes(out[0].data))
    assert position == round(102400 / (2 * math.pi))
    assert velocity == round(-2.0 * 102400 / (2 * math.pi))
    bench.nmt(0x02)
    assert bench.drive.on_sync() == [] and bench.drive.on_sync() == []
    assert bench.rx(0x080, b"") == []  # SYNC frames ignored when stopped
    bench.nmt(0x80)
    assert bench.drive.on_sync() == []


def test_rpdo_is_latched_until_sync(bench: Bench) -> None:
    assert bench.write(0x6060, 0, b"\x0a") is None
    bench.nmt(0x01)
    for cw in (0x06, 0x07, 0x0F):
        bench.rx(0x201, _u16(cw) + struct.pack("<h", 250))
        assert bench.drive.state is not State402.OPERATION_ENABLED or cw == 0x0F
        bench.drive.on_sync()
    assert bench.drive.state is State402.OPERATION_ENABLED
    bench.tick(20)
    assert bench.drive.torque_command() == pytest.approx(0.25 * 0.996, rel=1e-6)
    bench.rx(0x201, _u16(0x0F))  # too short: EMCY 0x8210, ignored
    assert bench.drive.emcy_sent[-1] == 0x8210


def test_cia402_enable_sequence_and_statuswords(bench: Bench) -> None:
    words = []
    assert bench.write(0x6060, 0, b"\x0a") is None
    for cw in (0x06, 0x07, 0x0F):
        bench.cw(cw)
        words.append(struct.unpack("<H", bench.read(0x6041, 0))[0])
    assert [w & 0x6F for w in words] == [0x21, 0x23, 0x27]
    assert [decode_statusword(w) for w in words] == [
        State402.READY_TO_SWITCH_ON,
        State402.SWITCHED_ON,
        State402.OPERATION_ENABLED,
    ]
    bench.cw(0x02)  # quick stop
    assert bench.drive.state is State402.QUICK_STOP_ACTIVE
    bench.tick()
    assert bench.drive.state is State402.SWITCH_ON_DISABLED  # option code 2


def test_enable_is_stepwise() -> None:
    assert next_state(State402.SWITCH_ON_DISABLED, 0x0F, 0) is State402.SWITCH_ON_DISABLED
    assert next_state(State402.READY_TO_SWITCH_ON, 0x0F, 0x06) is State402.SWITCHED_ON
    assert next_state(State402.FAULT, 0x80, 0x80) is State402.FAULT  # no rising edge
    assert next_state(State402.FAULT, 0x80, 0x00) is State402.SWITCH_ON_DISABLED


def test_torque_scaling_saturation_and_lag(bench: Bench) -> None:
    bench.enable()
    assert bench.write(0x6071, 0, struct.pack("<h", 600)) is None
    assert bench.drive.torque_command() == 0.0  # nothing before the current loop runs
    bench.tick()
    tau = bench.drive.config.torque_time_constant
    target = 0.6 * 0.996
    assert bench.drive.torque_command() == pytest.approx(target * (1 - math.exp(-DT / tau)))
    bench.tick(10)
    assert bench.drive.torque_command() == pytest.approx(target)
    assert struct.unpack("<h", bench.read(0x6077, 0))[0] == 600
    assert bench.write(0x6072, 0, _u16(300)) is None
    assert bench.write(0x6071, 0, struct.pack("<h", -800)) is None
    bench.tick(10)
    assert bench.drive.torque_command() == pytest.approx(-0.3 * 0.996)
    assert struct.unpack("<H", bench.read(0x6041, 0))[0] & 0x0800  # internal limit active
    bench.cw(0x07)  # disable operation
    assert bench.drive.torque_command() == 0.0


def test_temperature_rises_with_i2t_and_following_error_follows_the_velocity(bench: Bench) -> None:
    cfg = bench.drive.config
    bench.tick(100)  # no current: the drive stays at ambient
    assert struct.unpack("<h", bench.read(0x22A2, 0))[0] == round(cfg.ambient_c * 10)
    bench.enable()
    assert bench.write(0x6071, 0, struct.pack("<h", 600)) is None
    bench.tick(1000)
    t_s = 1000 * DT
    equilibrium = cfg.ambient_c + cfg.heating_c_per_s * cfg.thermal_time_constant * 0.6**2
    expected = equilibrium + (cfg.ambient_c - equilibrium) * math.exp(-t_s / cfg.thermal_time_constant)
    assert bench.drive.temperature_c() == pytest.approx(expected, abs=1e-3)  # ≈ 25 + 0.72 °C after 1 s
    assert struct.unpack("<h", bench.read(0x22A2, 0))[0] == round(expected * 10)
    bench.drive.set_feedback(0.0, 10.0)  # 10 rad/s
    following = struct.unpack("<i", bench.read(0x60F4, 0))[0]
    assert following == round(10.0 * cfg.counts_per_unit * cfg.following_lag) != 0


def test_heartbeat_consumer_timeout_leaves_operation_enabled_within_150_ms(bench: Bench) -> None:
    assert bench.write(0x1016, 1, _u32((0x7F << 16) | 100)) is None
    bench.enable()
    bench.tick(500)
    assert bench.drive.state is State402.OPERATION_ENABLED  # not armed before the first heartbeat
    for _ in range(30):
        bench.rx(0x77F, b"\x05")
        bench.tick(20)
    assert bench.drive.state is State402.OPERATION_ENABLED
    ticks = 0
    while bench.drive.state is State402.OPERATION_ENABLED and ticks < 1000:
        bench.tick()
        ticks += 1
    assert ticks * DT < 0.150
    assert 0x8130 in bench.drive.emcy_sent
    assert bench.drive.state in (State402.FAULT_REACTION_ACTIVE, State402.FAULT)  # 0x6007 = 1


def test_heartbeat_consumer_counts_from_the_frame_arrival_not_the_last_tick(bench: Bench) -> None:
    """A heartbeat that arrived while the drive's tick was late is consumed at its arrival: the late
    tick must not age it (a drive's CAN controller timestamps frames in hardware)."""
    assert bench.write(0x1016, 1, _u32((0x7F << 16) | 100)) is None
    bench.enable()
    beat = can.Message(arbitration_id=0x77F, data=b"\x05", is_extended_id=False)
    bench.drive.handle(beat, bench.t)
    bench.tick(10)
    arrival = bench.t + 0.060  # the next heartbeat arrives 60 ms later, while no tick ran ...
    bench.drive.handle(beat, arrival)
    bench.t = arrival + 0.030  # ... and the next tick comes 90 ms after the previous one
    bench.drive.tick(0.090, bench.t)
    assert bench.drive.state is State402.OPERATION_ENABLED  # 30 ms since the heartbeat, not 90
    while True:
        bench.tick()
        if bench.t - arrival > 0.100:  # the drive's own test, on its own time
            break
        assert bench.drive.state is State402.OPERATION_ENABLED
    assert bench.drive.state in (State402.FAULT_REACTION_ACTIVE, State402.FAULT)
    expiry = bench.drive.consumer_expiries[-1]
    assert expiry.last == arrival
    assert expiry.previous_tick - expiry.last <= expiry.timeout < expiry.detected - expiry.last


def test_heartbeat_without_an_arrival_time_is_consumed_at_the_last_tick(bench: Bench) -> None:
    assert bench.write(0x1016, 1, _u32((0x7F << 16) | 100)) is None
    bench.enable()
    bench.tick(5)
    bench.rx(0x77F, b"\x05")
    assert bench.drive.consumer_expiries == []
    bench.tick(101)
    assert bench.drive.consumer_expiries[-1].last == pytest.approx(5 * DT)


def test_rx_cob_ids_follow_pdo_and_consumer_changes(bench: Bench) -> None:
    ids = bench.drive.rx_cob_ids()
    assert {0x000, 0x080, 0x601} <= ids and 0x77F not in ids
    assert bench.write(0x1016, 1, _u32((0x7F << 16) | 100)) is None
    assert 0x77F in bench.drive.rx_cob_ids()
    assert bench.write(0x1005, 0, _u32(0x081)) is None
    assert 0x081 in bench.drive.rx_cob_ids() and 0x080 not in bench.drive.rx_cob_ids()
    assert bench.write(0x1400, 1, _u32(0x8000_0201)) is None  # RPDO1 disabled
    assert 0x201 not in bench.drive.rx_cob_ids()
    bench.nmt(0x81)  # reset node: the factory mapping again
    assert bench.drive.rx_cob_ids() == ids


@pytest.mark.parametrize(("option", "state"), [(2, State402.SWITCH_ON_DISABLED), (3, State402.QUICK_STOP_ACTIVE)])
def test_abort_connection_options(bench: Bench, option: int, state: State402) -> None:
    assert bench.write(0x6007, 0, struct.pack("<h", option)) is None
    assert bench.write(0x1016, 1, _u32((0x7F << 16) | 50)) is None
    bench.enable()
    bench.rx(0x77F, b"\x05")
    bench.tick(60)
    assert bench.drive.transitions[-1].new is state or bench.drive.state is State402.SWITCH_ON_DISABLED
    assert bench.drive.torque_command() == 0.0


def test_injected_fault_sends_emcy_and_fault_reset_recovers(bench: Bench) -> None:
    bench.enable()
    out = bench.drive.inject_fault(0x8311)
    emcy = cia301.parse_emcy(out[0])
    assert (emcy.node, emcy.code, emcy.register) == (1, 0x8311, 0x03)
    bench.tick()
    assert bench.drive.state is State402.FAULT
    assert bench.read(0x603F, 0) == _u16(0x8311)
    bench.cw(0x00)
    bench.cw(0x80)
    assert bench.drive.state is State402.SWITCH_ON_DISABLED
    assert bench.drive.emcy_sent[-1] == 0x0000
    bench.drive.inject_fault(0x3120, persistent=True)
    bench.tick()
    bench.cw(0x00)
    bench.cw(0x80)
    assert bench.drive.state is State402.FAULT  # the cause is still there
    bench.drive.clear_fault_condition()
    bench.cw(0x00)
    bench.cw(0x80)
    assert bench.drive.state is State402.SWITCH_ON_DISABLED


def test_nmt_resets(bench: Bench) -> None:
    assert bench.write(0x1017, 0, _u16(20)) is None
    assert bench.write(0x6072, 0, _u16(123)) is None
    bench.nmt(0x01)
    out = bench.nmt(0x82)  # reset communication: comm objects only
    assert [(m.arbitration_id, bytes(m.data)) for m in out] == [(0x701, b"\x00")]
    assert bench.drive.nmt_state is cia301.NmtState.PRE_OPERATIONAL
    assert bench.read(0x1017, 0) == _u16(0)
    assert bench.read(0x6072, 0) == _u16(123)
    bench.enable()
    out = bench.nmt(0x81)  # reset node: everything, power stage off
    assert [(m.arbitration_id, bytes(m.data)) for m in out] == [(0x701, b"\x00")]
    assert bench.read(0x6072, 0) == _u16(bench.drive.config.max_torque_permille)
    assert bench.drive.state is State402.SWITCH_ON_DISABLED
    assert bench.rx(0x000, bytes((0x81, 2))) == []  # addressed to another node


def test_foot_position_in_counts_of_travel(robot: Robot) -> None:
    b = Bench(Drive(foot_drive_config(robot)))
    b.drive.set_feedback(0.01, 0.5)  # ℓ = 10 mm, 0.5 m/s
    assert b.read(0x6064, 0) == struct.pack("<i", 5120)
    assert b.read(0x606C, 0) == struct.pack("<i", 256_000)
    assert b.sent[0].arbitration_id == 0x704
