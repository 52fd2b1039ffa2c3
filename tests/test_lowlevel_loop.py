"""The lowlevel loop's supervisor paths over the ``mock`` backend (lowlevel/backends/mock.py): what the
loop asks of the drives on each transition, the torque it writes in each state, the fault latches it
clears on a reset. Scripted readings, no physics: every cycle is deterministic."""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import pytest

from core import messages, so3
from core.params import Robot
from lowlevel.backends.base import Backend, BackendContext, MocapFix, SensorReading
from lowlevel.backends.mock import MockBackend, still_reading
from lowlevel.config import LowlevelConfig, load_lowlevel_config
from lowlevel.loop import LowlevelLoop
from lowlevel.supervisor import ARMED, FAULT, IDLE, RUNNING, SAFE, SupervisorConfig


@pytest.fixture(scope="module")
def config() -> LowlevelConfig:
    return load_lowlevel_config()


def tilted(t_s: float = 0.0) -> SensorReading:
    """A robot rolled 0.3 rad at rest, mocap fresh: the attitude hold commands wheel torque."""
    upright = still_reading(t_s)
    return SensorReading(
        t_s=t_s,
        quat_wxyz=so3.quat_from_rpy_wxyz(0.3, 0.0, 0.0),
        angular_velocity_body=np.zeros(3),
        wheel_angles_rad=np.zeros(3),
        wheel_speeds_rad_s=np.zeros(3),
        foot_deflection_m=0.0,
        mocap=upright.mocap,
    )


def plan_at(t0: float, n: int = 4, dt: float = 0.01) -> messages.Plan:
    """A still, upright plan from robot time ``t0``."""
    return messages.Plan(
        t=t0,
        times=tuple(t0 + k * dt for k in range(n + 1)),
        modes=("flight",) * (n + 1),
        positions=((0.0, 0.0, 0.55),) * (n + 1),
        quats_wxyz=((1.0, 0.0, 0.0, 0.0),) * (n + 1),
        velocities=((0.0, 0.0, 0.0),) * (n + 1),
        angular_velocities_body=((0.0, 0.0, 0.0),) * (n + 1),
        inputs=((0.0, 0.0, 0.0),) * n,
        status="solved",
        flagged=False,
        deadline=t0 + 0.03,
    )


def make_loop(
    robot: Robot,
    config: LowlevelConfig,
    backend: MockBackend,
    *,
    supervisor_config: SupervisorConfig | None = None,
    autostart: bool = False,
) -> LowlevelLoop:
    loop = LowlevelLoop(robot, config, backend, supervisor_config=supervisor_config, autostart=autostart)
    loop.start()
    return loop


def test_the_mock_is_a_backend_with_the_base_defaults(robot: Robot) -> None:
    backend = MockBackend(robot)
    assert isinstance(backend, Backend)
    assert backend.drive_statuses() == () and backend.truth() is None and backend.can_tap is None
    built = MockBackend.from_args(argparse.Namespace(), robot, BackendContext(robot_id="archer"))
    assert isinstance(built, MockBackend) and built.robot is robot


def test_drives_follow_the_supervisor_enable_on_arm_disable_on_disarm_quick_stop_on_estop(
    robot: Robot, config: LowlevelConfig
) -> None:
    backend = MockBackend(robot, readings=[tilted()])
    loop = make_loop(robot, config, backend)
    for _ in range(5):
        loop.cycle()
    assert backend.calls == ["start"]  # IDLE: the drives are never touched
    assert loop.command("arm").ok
    loop.cycle()
    assert backend.calls == ["start", "enable"] and backend.enabled
    for _ in range(3):
        loop.cycle()
    assert backend.calls.count("enable") == 1  # once per transition, not per cycle
    assert loop.command("disarm").ok
    loop.cycle()
    assert backend.calls[-1] == "disable" and not backend.enabled
    assert loop.command("arm").ok
    loop.cycle()
    assert loop.command("estop").ok
    loop.cycle()
    assert backend.calls[-2:] == ["enable", "quick_stop"] and loop.supervisor.state == FAULT
    for _ in range(3):
        loop.cycle()
    assert backend.calls.count("quick_stop") == 1


def test_torque_is_zero_outside_running_and_safe(robot: Robot, config: LowlevelConfig) -> None:
    """A tilted robot: the controller's attitude hold asks for torque every cycle, but only RUNNING and
    SAFE write it; IDLE, ARMED and FAULT write zero (and the drives are enabled only from ARMED on)."""
    backend = MockBackend(robot, readings=[tilted()])
    supervisor = SupervisorConfig(safe_timeout=60.0)
    loop = make_loop(robot, config, backend, supervisor_config=supervisor)
    written: dict[str, list[np.ndarray]] = {}

    def run(n: int) -> None:
        for _ in range(n):
            result = loop.cycle()
            written.setdefault(result.state, []).append(backend.writes[-1].wheel_torques_nm)
            assert np.any(result.command.wheel_torques_nm != 0.0), "the controller asked for no torque"

    run(5)
    loop.command("arm")
    run(5)
    loop.submit_plan(plan_at(loop.t + backend.period_s))
    run(1)
    assert loop.supervisor.state == RUNNING
    run(round(config.plan_deadline / backend.period_s) + 5)  # no new plan: RUNNING → SAFE
    assert loop.supervisor.state == SAFE
    loop.command("estop")
    run(5)
    assert set(written) == {IDLE, ARMED, RUNNING, SAFE, FAULT}
    for state in (IDLE, ARMED, FAULT):
        assert all(np.all(tau == 0.0) for tau in written[state]), state
    for state in (RUNNING, SAFE):
        assert all(np.any(tau != 0.0) for tau in written[state]), state
    assert all(w.enabled or np.all(w.wheel_torques_nm == 0.0) for w in backend.writes)


def test_the_backend_is_released_once_when_tracking_starts(robot: Robot, config: LowlevelConfig) -> None:
    backend = MockBackend(robot)
    loop = make_loop(robot, config, backend, autostart=True)
    for _ in range(3):
        loop.cycle()
    assert "release" not in backend.calls  # armed, on the stand
    for _ in range(10):
        loop.submit_plan(plan_at(loop.t + backend.period_s))
        loop.cycle()
    assert loop.supervisor.state == RUNNING and backend.calls.count("release") == 1


def test_a_reset_clears_the_backend_fault_latches_at_the_next_cycle(robot: Robot, config: LowlevelConfig) -> None:
    backend = MockBackend(robot)
    loop = make_loop(robot, config, backend, autostart=True)
    loop.cycle()
    backend.inject_fault("imu_lost", "no VN-100 packet for 25 ms")
    loop.cycle()
    assert loop.supervisor.state == FAULT and backend.calls[-1] == "quick_stop"
    assert not loop.command("arm").ok
    assert "reset_faults" not in backend.calls
    assert loop.command("reset").ok
    assert "reset_faults" not in backend.calls  # on the loop's thread, not the command's
    loop.cycle()
    assert backend.calls.count("reset_faults") == 1 and loop.supervisor.state == IDLE
    loop.cycle()
    assert backend.calls.count("reset_faults") == 1


def test_scripted_readings_are_restamped_at_the_cycle_time(robot: Robot) -> None:
    """The script's last reading repeats, at each cycle's robot time, its mocap sample as old as scripted."""
    scripted = dataclasses.replace(still_reading(0.0), mocap=MocapFix(np.array([0.0, 0.0, 0.5]), -0.004, 0.004))
    backend = MockBackend(robot, readings=[scripted], period_s=0.002)
    assert backend.wait_next() == pytest.approx(0.002) and backend.read().t_s == pytest.approx(0.002)
    assert backend.wait_next() == pytest.approx(0.004)
    reading = backend.read()
    assert reading.t_s == pytest.approx(0.004)
    assert reading.mocap is not None and reading.mocap.t_s == pytest.approx(0.0) and reading.mocap.latency_s == 0.004


# --------------------------------------------------------------------------- one reading, one interface


def test_the_twin_reads_the_backend_reading_with_its_mocap_sample_stamped(robot: Robot) -> None:
    from sim.twin_backend import TwinBackend

    backend = TwinBackend(robot, realtime=False)
    try:
        reading = backend.read()  # the state it was put at, robot time 0, a mocap sample taken then
        assert isinstance(reading, SensorReading) and reading.t_s == 0.0
        assert reading.mocap is not None and reading.mocap.t_s == 0.0 and reading.mocap.latency_s == 0.0
        np.testing.assert_allclose(reading.quat_wxyz, backend.truth().quat_wxyz, atol=1e-12)
        backend.mocap_dropped = True
        assert backend.read().mocap is None
    finally:
        backend.close()


def _canopen_args(*overrides: str, allow_sim_limits: bool = True) -> argparse.Namespace:
    return argparse.Namespace(overrides=list(overrides), lockstep=False, allow_sim_limits=allow_sim_limits)


def test_the_canopen_backend_takes_the_mocap_source_it_is_given_and_opens_none(robot: Robot) -> None:
    from lowlevel.backends.canopen import CanopenBackend
    from lowlevel.canopen_config import load_canopen_config
    from lowlevel.errors import LowlevelError
    from lowlevel.mocap_source import MocapBuffer

    built: list[MocapBuffer] = []

    def source() -> MocapBuffer:
        built.append(MocapBuffer())
        return built[-1]

    context = BackendContext(robot_id="archer", mocap_source=source)
    backend = CanopenBackend.from_args(_canopen_args(), robot, context)
    assert len(built) == 1 and backend.mocap is built[0]
    none = CanopenBackend.from_args(_canopen_args('canopen.mocap.source="none"'), robot, context)
    assert len(built) == 1 and none.mocap is None
    with pytest.raises(LowlevelError, match=r'mocap.source is "zenoh" but no mocap source was given.*MocapBuffer'):
        CanopenBackend(robot, config=load_canopen_config(), allow_sim_limits=True)
    with pytest.raises(LowlevelError, match=r'mocap.source is "zenoh" but the command gave no mocap source'):
        CanopenBackend.from_args(_canopen_args(), robot, BackendContext(robot_id="archer"))
    with pytest.raises(LowlevelError, match="--allow-sim-limits"):  # refused before the source is built
        CanopenBackend.from_args(_canopen_args(allow_sim_limits=False), robot, context)
    assert len(built) == 1


def test_each_backend_adds_its_own_command_line_options(capsys: pytest.CaptureFixture[str]) -> None:
    from deploy.stack_limits import subcommand_parsers

    parser = subcommand_parsers()["lowlevel"]
    assert parser.parse_args(["--seed", "3"]).seed == 3
    assert parser.parse_args(["--backend", "canopen", "--allow-sim-limits"]).allow_sim_limits
    for argv in (["--backend", "canopen", "--seed", "3"], ["--backend", "twin", "--allow-sim-limits"]):
        fresh = subcommand_parsers()["lowlevel"]
        with pytest.raises(SystemExit):
            fresh.parse_args(argv)
        assert "unrecognized arguments" in capsys.readouterr().err
