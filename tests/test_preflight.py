"""The preflight's evaluations, its bounds, the pass marker and the lowlevel's arming rule (no bus here:
tests/test_preflight_hil.py runs the checks against the HIL plant)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from core import messages
from core.params import Robot
from hil.config import load_hil_config
from hil.faults import FaultError, FaultInjector
from hil.plant import Plant
from lowlevel.config import load_lowlevel_config
from lowlevel.loop import LowlevelLoop
from lowlevel.preflight.checks import gravity_angle_deg, wheel_check
from lowlevel.preflight.config import load_preflight_config
from lowlevel.preflight.errors import PreflightError
from lowlevel.preflight.marker import Marker, boot_id, make_marker, preflight_refusal, write_marker
from lowlevel.supervisor import ARMED, IDLE
from sim.twin_backend import TwinBackend

BUS = "socketcand 127.0.0.1:29536 can0"


def _reaction(robot: Robot, wheel: int, horizontal: float = 0.12) -> np.ndarray:
    """The torso's Δω for +τ on ``wheel``: −a_i, roll and pitch scaled down by a contact (as on the foot)."""
    delta = -robot.wheels.axes_matrix[:, wheel] * 0.3
    delta[:2] *= horizontal
    return np.asarray(delta)


def _wheels(robot: Robot, deltas: list[np.ndarray]) -> messages.PreflightCheck:
    return wheel_check(deltas, robot.wheels.axes_matrix, [1, 2, 3], min_rate_rad_s=0.05, min_cosine=0.8)


def test_wheel_reactions_as_the_model_predicts_pass(robot_hw: Robot) -> None:
    check = _wheels(robot_hw, [_reaction(robot_hw, i) for i in range(3)])
    assert check.passed, check


def test_swapped_reversed_and_dead_wheels_fail_naming_the_cause(robot_hw: Robot) -> None:
    swapped = _wheels(robot_hw, [_reaction(robot_hw, 1), _reaction(robot_hw, 0), _reaction(robot_hw, 2)])
    assert not swapped.passed
    assert "wheel 0 (node 1): the torso turned about wheel 1's axis" in swapped.hint and "swapped" in swapped.hint
    reversed_ = _wheels(robot_hw, [_reaction(robot_hw, 0), _reaction(robot_hw, 1), -_reaction(robot_hw, 2)])
    assert not reversed_.passed and "wheel 2 (node 3)" in reversed_.hint and "reversed" in reversed_.hint
    dead = _wheels(robot_hw, [_reaction(robot_hw, 0), np.zeros(3), _reaction(robot_hw, 2)])
    assert not dead.passed and "wheel 1 (node 2): no reaction" in dead.hint
    yaw_only = _wheels(robot_hw, [_reaction(robot_hw, i, horizontal=0.0) for i in range(3)])
    assert not yaw_only.passed and "blocks roll and pitch" in yaw_only.hint


def test_gravity_angle_of_an_upright_and_an_upside_down_imu() -> None:
    assert gravity_angle_deg(np.array([1.0, 0.0, 0.0, 0.0])) == pytest.approx(0.0)
    tilted = np.array([np.cos(np.radians(10) / 2), np.sin(np.radians(10) / 2), 0.0, 0.0])
    assert gravity_angle_deg(tilted) == pytest.approx(10.0)
    assert gravity_angle_deg(np.array([0.0, 1.0, 0.0, 0.0])) == pytest.approx(180.0)  # q ⊗ (0, 1, 0, 0)


def test_pulses_beyond_the_robot_limits_are_refused_naming_the_key(robot_hw: Robot) -> None:
    with pytest.raises(PreflightError, match=r"preflight\.wheel_torque_nm 2 N·m exceeds"):
        load_preflight_config(overrides=["preflight.wheel_torque_nm=2.0"]).check_against(robot_hw)
    with pytest.raises(PreflightError, match=r"preflight\.foot_force_n 900 N exceeds"):
        load_preflight_config(overrides=["preflight.foot_force_n=900.0"]).check_against(robot_hw)
    load_preflight_config().check_against(robot_hw)


def _result(passed: bool) -> messages.Preflight:
    checks = (messages.PreflightCheck(name="supply", passed=passed, value="48 V", expected="40..56 V"),)
    return messages.Preflight(passed=passed, checks=checks)


def test_a_passing_marker_allows_arming_and_every_untrusted_one_says_to_run_preflight(tmp_path: Path) -> None:
    path = tmp_path / "run" / "preflight-archer.json"
    assert "no preflight marker" in str(preflight_refusal("archer", BUS, 3600.0, path))
    write_marker(make_marker("archer", BUS, _result(True), {1: 7}), path)
    assert path.stat().st_mode & 0o777 == 0o600 and path.parent.stat().st_mode & 0o777 == 0o700
    assert preflight_refusal("archer", BUS, 3600.0, path) is None
    for robot_id, bus, why in (("robot2", BUS, "robot 'archer'"), ("archer", "socketcan can0", "not 'archer' on")):
        refusal = preflight_refusal(robot_id, bus, 3600.0, path)
        assert refusal is not None and why in refusal and "run `archer preflight" in refusal
    os.chmod(path, 0o644)
    assert "not trusted" in str(preflight_refusal("archer", BUS, 3600.0, path))
    write_marker(make_marker("archer", BUS, _result(False), {}), path)
    assert "the last preflight failed (supply)" in str(preflight_refusal("archer", BUS, 3600.0, path))
    old = Marker(robot="archer", passed=True, written_unix=0.0, boot_id=boot_id(), bus=BUS)
    write_marker(old, path)
    assert "s old (more than 3600 s)" in str(preflight_refusal("archer", BUS, 3600.0, path))
    other_boot = json.loads(path.read_text()) | {"boot_id": "another-boot", "written_unix": 1e12}
    path.write_text(json.dumps(other_boot))
    assert "before this computer's boot" in str(preflight_refusal("archer", BUS, 1e15, path))


def test_arm_is_refused_by_the_gate_and_an_override_is_recorded(robot: Robot, tmp_path: Path) -> None:
    path = tmp_path / "preflight-archer.json"
    backend = TwinBackend(robot, realtime=False)
    loop = LowlevelLoop(
        robot,
        load_lowlevel_config(),
        backend,
        preflight_gate=lambda: preflight_refusal("archer", BUS, 3600.0, path),
    )
    loop.start()
    try:
        refused = loop.command("arm", messages.CommandRequest(operator="ana"))
        assert not refused.ok and refused.state == IDLE and "run `archer preflight" in refused.error
        assert loop.supervisor.state == IDLE
        accepted = loop.command("arm", messages.CommandRequest(operator="ana", override_preflight="IMU replaced"))
        assert accepted.ok and loop.supervisor.state == ARMED
        assert "preflight overridden: IMU replaced" in loop.supervisor.reason
        loop.command("disarm")
        write_marker(make_marker("archer", BUS, _result(True), {}), path)
        assert loop.command("arm").ok and "overridden" not in loop.supervisor.reason
    finally:
        backend.close()


def test_autostart_does_not_arm_past_the_gate(robot: Robot, tmp_path: Path) -> None:
    backend = TwinBackend(robot, realtime=False)
    gate = lambda: preflight_refusal("archer", BUS, 3600.0, tmp_path / "none.json")  # noqa: E731
    loop = LowlevelLoop(robot, load_lowlevel_config(), backend, autostart=True, preflight_gate=gate)
    loop.start()
    try:
        assert loop.supervisor.state == IDLE
    finally:
        backend.close()


def test_miswiring_fault_kinds_act_on_the_plant_and_undo(robot_hw: Robot) -> None:
    config = load_hil_config(overrides=["hil.bus.port=0", 'hil.imu.link=""', "hil.mocap.enabled=false"])
    plant = Plant(robot_hw, config)
    try:
        _apply_miswirings(plant)
    finally:
        plant.stop()


def _apply_miswirings(plant: Plant) -> None:
    injector = FaultInjector(plant)
    drive2 = plant.bus.drive(2)
    injector.apply(messages.FaultSpec(kind="wrong_identity", node=2))
    assert drive2.store.get(0x1018, 2) == 0x00020000
    injector.apply(messages.FaultSpec(kind="low_supply", code=31000))
    assert {d.store.get(0x6079) for d in plant.drives} == {31000}
    injector.apply(messages.FaultSpec(kind="imu_upside_down"))
    assert plant.imu_upside_down
    injector.clear()
    assert drive2.store.get(0x1018, 2) == 0x00010000 and {d.store.get(0x6079) for d in plant.drives} == {48000}
    assert not plant.imu_upside_down
    with pytest.raises(FaultError, match="wheel_nodes_swapped needs code = the other wheel node"):
        injector.apply(messages.FaultSpec(kind="wheel_nodes_swapped", node=1, code=1))
    with pytest.raises(FaultError, match="no wheel drive with node id 4"):
        injector.apply(messages.FaultSpec(kind="wheel_reversed", node=4))
