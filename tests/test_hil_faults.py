"""Each injected fault gives its documented supervisor reaction, and no torque is left on.

The plant (real time, robot held on its stand) runs in its own process
(:class:`hil.remote.PlantProcess`, a fresh plant per case) and the lowlevel loop over the canopen
backend in the test's, on 127.0.0.1 — as ``archer hil`` and ``archer lowlevel`` do. The IMU faults
run on both VN-100 transports (the pty and serial over TCP) and must give the same reactions. The machine
may be loaded: every detector not under test is relaxed, so the first fault is the one the
injection causes; waits are bounded by a deadline.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from core.messages import CommandRequest, FaultSpec
from core.params import Robot
from deploy.zenoh_session import open_session
from hil.config import load_hil_config
from hil.faults import FaultError, load_fault_schedule, validate_fault
from hil.process import HilProcess
from hil.remote import PlantProcess
from lowlevel.backends.canopen import CanopenBackend
from lowlevel.canopen_config import load_canopen_config
from lowlevel.config import load_lowlevel_config
from lowlevel.drivers.cia402 import State402
from lowlevel.loop import LowlevelLoop
from lowlevel.mocap_source import MocapBuffer
from lowlevel.supervisor import ARMED, FAULT, SupervisorConfig

DEADLINE = 10.0  # s: bound on waiting for an asynchronous reaction (never asserted as a time)
RELAXED = {  # each at its configuration bound (lowlevel/canopen_config.py)
    "missed_cycles_fault": 500,
    "drive_heartbeat_timeout_ms": 1000,
    "imu.timeout": 1.0,
    "mocap.fault_timeout": 0.0,
    "consumer_timeout_ms": 500,
}

#: A tolerated disturbance is checked with its detector on, at a threshold that a scheduling stall
#: of the loaded test machine (tens of ms, both processes) does not reach and that still catches
#: an escalation: a parser that never resynchronises after garbage (1 s), a drop or a 5 ms delay
#: that kept TPDOs away (100 cycles = 0.2 s), a 50 ms mocap gap not bridged (0.5 s).
TOLERANCE = {"imu.timeout": 1.0, "missed_cycles_fault": 100, "mocap.fault_timeout": 0.5}

CASES = [
    # (fault, detector settings under test, expected first fault code or None = tolerated)
    (FaultSpec(kind="drive_fault", node=2, code=0x8311), {}, "emcy_0x8311"),
    (FaultSpec(kind="drive_fault", node=1, code=0x3120), {}, "emcy_0x3120"),
    (FaultSpec(kind="drive_fault", node=4, code=0x7300), {}, "emcy_0x7300"),
    (FaultSpec(kind="heartbeat_stop", node=3), {"drive_heartbeat_timeout_ms": 150}, "heartbeat_lost"),
    (FaultSpec(kind="frame_drop", probability=1.0, duration=2.0), {"missed_cycles_fault": 25}, "tpdo_timeout"),
    (
        FaultSpec(kind="frame_delay", probability=1.0, code=150, duration=2.0),
        {"consumer_timeout_ms": 100},
        "emcy_0x8130|drive_state",
    ),
    (
        FaultSpec(kind="frame_delay", probability=1.0, code=5, duration=0.5),
        {"missed_cycles_fault": TOLERANCE["missed_cycles_fault"]},
        None,
    ),
    (FaultSpec(kind="bus_off", duration=0.3), {}, "bus_off"),
    (FaultSpec(kind="imu_dropout", duration=1.0), {"imu.timeout": 0.1}, "imu_lost"),
    (FaultSpec(kind="mocap_dropout", duration=2.0), {"mocap.fault_timeout": 0.25}, "mocap_lost"),
    (FaultSpec(kind="imu_garbage", code=200), {"imu.timeout": TOLERANCE["imu.timeout"]}, None),
    (
        FaultSpec(kind="mocap_dropout", duration=0.05),
        {"mocap.fault_timeout": TOLERANCE["mocap.fault_timeout"]},
        None,
    ),
    (
        FaultSpec(kind="frame_drop", probability=0.02, duration=0.5),
        {"missed_cycles_fault": TOLERANCE["missed_cycles_fault"]},
        None,
    ),
]


#: The IMU faults, checked on the TCP transport too (:func:`test_imu_faults_over_tcp_give_the_same_reaction`).
IMU_CASES = [case for case in CASES if case[0].kind.startswith("imu_")]


class Rig:
    def __init__(
        self,
        robot: Robot,
        plant: PlantProcess,
        tmp_path: Path,
        settings: dict[str, object],
        transport: str = "pty",
        *,
        mocap: bool = True,
    ) -> None:
        self.mocap = MocapBuffer()
        self.plant = plant
        plant.on_mocap = (lambda p, lat, t: self.mocap.push(p, lat)) if mocap else None
        hil_config = load_hil_config(overrides=['hil.plant.stand="always"', f'hil.imu.transport="{transport}"'])
        info = plant.open(hil_config, imu_link=str(tmp_path / "imu"))  # tcp: info.imu_link is the socket:// URL
        options = {**RELAXED, **settings}
        overrides = [f"canopen.bus.port={info.port}", f"canopen.imu.path={info.imu_link}"]
        overrides += [f"canopen.{k}={v}" for k, v in options.items()]
        self.backend = CanopenBackend(robot, config=load_canopen_config(overrides=overrides), mocap=self.mocap)
        lowlevel = load_lowlevel_config(overrides=["lowlevel.rate_hz=500"])
        self.loop = LowlevelLoop(
            robot, lowlevel, self.backend, supervisor_config=SupervisorConfig(safe_timeout=60.0), autostart=True
        )

    def run_until(self, done: object, timeout: float = DEADLINE) -> bool:
        end = time.monotonic() + timeout
        while not done():  # type: ignore[operator]
            if time.monotonic() > end:
                return False
            self.loop.cycle()
        return True

    def close(self) -> None:
        self.backend.close()
        self.plant.close_plant()


@pytest.fixture(scope="session")
def robot(robot_hw: Robot) -> Robot:
    """The canopen backend runs the hardware limits, as the HIL's drives and twin do (the sim ones
    need an explicit opt-in: lowlevel/drive_limits.py)."""
    return robot_hw


@pytest.fixture(scope="module")
def plant_process() -> Iterator[PlantProcess]:
    with PlantProcess() as process:
        yield process


@pytest.fixture
def make_rig(robot: Robot, tmp_path: Path, plant_process: PlantProcess) -> Iterator[object]:
    rigs: list[Rig] = []

    def make(settings: dict[str, object], transport: str = "pty", *, mocap: bool = True) -> Rig:
        rigs.append(Rig(robot, plant_process, tmp_path, settings, transport, mocap=mocap))
        return rigs[-1]

    yield make
    for rig in rigs:
        rig.close()


def _armed(rig: Rig) -> bool:
    return rig.loop.supervisor.state == ARMED and set(rig.plant.drive_states().values()) == {State402.OPERATION_ENABLED}


@pytest.mark.parametrize(("spec", "settings", "code"), CASES, ids=lambda v: getattr(v, "kind", None))
def test_injected_fault_gives_the_documented_reaction(
    make_rig: object, spec: FaultSpec, settings: dict[str, object], code: str | None
) -> None:
    check_reaction(make_rig(settings), spec, code)  # type: ignore[operator]


@pytest.mark.parametrize(("spec", "settings", "code"), IMU_CASES, ids=lambda v: getattr(v, "kind", None))
def test_imu_faults_over_tcp_give_the_same_reaction(
    make_rig: object, spec: FaultSpec, settings: dict[str, object], code: str | None
) -> None:
    rig: Rig = make_rig(settings, "tcp")  # type: ignore[operator]
    assert rig.backend.config.imu.path.startswith("socket://127.0.0.1:")
    check_reaction(rig, spec, code)


def check_reaction(rig: Rig, spec: FaultSpec, code: str | None) -> None:
    """Arm, inject ``spec``; ``code`` None: still ARMED with the drives enabled after it; else the first
    FAULT is ``code`` (one of ``a|b``) and the drives leave OPERATION ENABLED with no torque."""
    rig.loop.start()
    assert rig.run_until(lambda: _armed(rig) and rig.mocap.received > 3)
    assert rig.plant.inject(spec)
    if code is None:
        end = time.monotonic() + max(spec.duration, 0.2) + 0.5
        rig.run_until(lambda: time.monotonic() > end)
        assert rig.loop.supervisor.state == ARMED, rig.loop.supervisor.faults
        assert set(rig.plant.drive_states().values()) == {State402.OPERATION_ENABLED}
        return
    assert rig.run_until(lambda: rig.loop.supervisor.state == FAULT), "no FAULT"
    first = rig.loop.supervisor.faults[0]
    assert first.code in code.split("|"), rig.loop.supervisor.faults
    if spec.kind == "drive_fault" and spec.code == 0x8311:
        assert first.message.startswith("node 2 over-current")
    rig.plant.clear_faults()

    def stopped() -> bool:
        return State402.OPERATION_ENABLED not in rig.plant.drive_states().values()

    assert rig.run_until(stopped)
    assert set(rig.plant.torque_commands().values()) == {0.0}


def test_fault_requests_are_validated() -> None:
    nodes = {1, 2, 3, 4}
    with pytest.raises(FaultError, match="unknown"):
        validate_fault(FaultSpec(kind="meteor"), nodes)
    with pytest.raises(FaultError, match="node"):
        validate_fault(FaultSpec(kind="drive_fault", node=9, code=0x8311), nodes)
    with pytest.raises(FaultError, match="EMCY code"):
        validate_fault(FaultSpec(kind="drive_fault", node=2), nodes)
    with pytest.raises(FaultError, match="duration"):
        validate_fault(FaultSpec(kind="bus_off"), nodes)
    assert validate_fault(FaultSpec(kind="heartbeat_stop", node=1), nodes).node == 1


def test_fault_schedule_file(tmp_path: Path) -> None:
    path = tmp_path / "faults.toml"
    path.write_text(
        '[[faults]]\nat = 2.0\nkind = "drive_fault"\nnode = 2\ncode = 0x8311\n\n'
        '[[faults]]\nat = 0.5\nkind = "imu_dropout"\nduration = 0.1\n'
    )
    schedule = load_fault_schedule(path)
    assert [(f.at, f.kind) for f in schedule] == [(0.5, "imu_dropout"), (2.0, "drive_fault")]
    path.write_text('[[faults]]\nat = 1.0\nkind = "bus_off"\n')
    with pytest.raises(FaultError, match="duration"):
        load_fault_schedule(path)


def test_inject_fault_over_zenoh(robot: Robot, tmp_path: Path) -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    config = load_hil_config(overrides=['hil.plant.stand="always"'])
    from core import messages, topics

    with open_session(endpoint=endpoint) as session:
        process = HilProcess(robot, config, session, port=0, imu_link=str(tmp_path / "imu")).start()
        try:
            key = topics.cmd_key("archer", "inject_fault")
            request = CommandRequest(fault=FaultSpec(kind="drive_fault", node=2, code=0x8311))
            replies = list(session.get(key, payload=messages.encode(request), timeout=5.0))
            sample = replies[0].ok
            assert sample is not None
            reply = messages.decode(sample.payload.to_bytes(), messages.CommandReply)
            assert reply.ok and "over-current" in str(reply.detail["fault"])
            assert process.plant.drive_states()[2] in (State402.FAULT, State402.FAULT_REACTION_ACTIVE)
            bad = list(session.get(key, payload=messages.encode(CommandRequest()), timeout=5.0))
            bad_sample = bad[0].ok
            assert bad_sample is not None
            assert not messages.decode(bad_sample.payload.to_bytes(), messages.CommandReply).ok
        finally:
            process.close()


def test_mocap_that_never_arrives_faults_after_arming_not_before(make_rig: object) -> None:
    """No mocap sample ever (the plant's mocap unplugged): disarmed that is not a fault (on the stand
    mocap may come up late), but ``mocap.fault_timeout`` after arming it is ``mocap_lost``, as a
    mocap that stops is."""
    timeout = 0.25
    rig: Rig = make_rig({"mocap.fault_timeout": timeout}, mocap=False)  # type: ignore[operator]
    rig.loop.autostart = False
    rig.loop.start()
    assert rig.run_until(lambda: rig.loop.t > 4.0 * timeout)
    assert rig.loop.supervisor.state == "IDLE" and rig.loop.supervisor.faults == ()
    assert rig.loop.command("arm").ok
    assert rig.run_until(lambda: rig.loop.supervisor.state == FAULT), "no FAULT after arming without mocap"
    first = rig.loop.supervisor.faults[0]
    assert first.code == "mocap_lost" and "since the drives were enabled" in first.message, first
    assert rig.mocap.received == 0


def test_a_bus_off_after_a_reset_faults_again(make_rig: object) -> None:
    """The CAN error flag is cleared by ``reset``: error frame → FAULT ``bus_off``; reset; a second
    error frame → FAULT ``bus_off`` again (not swallowed by the first one's latch)."""
    rig: Rig = make_rig({})  # type: ignore[operator]
    rig.loop.start()
    assert rig.run_until(lambda: _armed(rig))
    assert rig.plant.inject(FaultSpec(kind="bus_off", duration=0.3))
    assert rig.run_until(lambda: rig.loop.supervisor.state == FAULT)
    assert rig.loop.supervisor.faults[0].code == "bus_off", rig.loop.supervisor.faults
    rig.plant.clear_faults()
    settle = time.monotonic() + 1.0  # the drives' own reaction (EMCYs, FAULT states) comes and goes
    rig.run_until(lambda: time.monotonic() > settle)
    assert rig.loop.command("reset").ok
    settle = time.monotonic() + 0.5
    rig.run_until(lambda: time.monotonic() > settle)
    assert rig.loop.supervisor.state == "IDLE", rig.loop.supervisor.faults
    t_reset = rig.loop.t
    assert rig.plant.inject(FaultSpec(kind="bus_off", duration=0.3))
    assert rig.run_until(lambda: rig.loop.supervisor.state == FAULT), "the second bus-off was not reported"
    after = [f for f in rig.loop.supervisor.faults if f.t > t_reset]
    assert after and after[0].code == "bus_off", rig.loop.supervisor.faults
