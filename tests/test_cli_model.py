"""``archer model urdf|mjcf``: prints models that Pinocchio / MuJoCo load; bad input exits 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from core import modelgen
from core.params import Robot
from deploy.cli import main

ARCHER = Path(sys.prefix) / "bin" / "archer"


def _ctrlranges(model: mujoco.MjModel) -> dict[str, list[float]]:
    return {model.actuator(i).name: model.actuator_ctrlrange[i].tolist() for i in range(model.nu)}


def test_urdf_parses_in_pinocchio(capsys: pytest.CaptureFixture[str], robot: Robot) -> None:
    assert main(["model", "urdf"]) == 0
    out = capsys.readouterr().out
    assert out == modelgen.urdf(robot)
    model = pin.buildModelFromXML(out, pin.JointModelFreeFlyer())
    assert (model.nq, model.nv) == (14, 10)
    assert pin.computeTotalMass(model) == pytest.approx(robot.total_mass, abs=1e-12)
    assert {str(n) for n in model.names} >= {*modelgen.WHEEL_JOINTS, modelgen.FOOT_JOINT}


def test_mjcf_parses_in_mujoco(capsys: pytest.CaptureFixture[str], robot: Robot) -> None:
    assert main(["model", "mjcf"]) == 0
    model = mujoco.MjModel.from_xml_string(capsys.readouterr().out)
    assert (model.nq, model.nv, model.nu) == (11, 10, 4)
    assert float(np.sum(model.body_mass)) == pytest.approx(robot.total_mass, abs=1e-12)
    assert _ctrlranges(model)["wheel_1_motor"] == [-15.0, 15.0]
    assert model.jnt_stiffness[model.joint(modelgen.FOOT_JOINT).id] == 11732.0


def test_limits_hardware_changes_ctrlrange(capsys: pytest.CaptureFixture[str], robot_hw: Robot) -> None:
    assert main(["model", "mjcf", "--limits", "hardware"]) == 0
    model = mujoco.MjModel.from_xml_string(capsys.readouterr().out)
    ranges = _ctrlranges(model)
    for motor in modelgen.WHEEL_MOTORS:
        assert ranges[motor] == [-1.5, 1.5]
    assert ranges[modelgen.FOOT_MOTOR] == [0.0, robot_hw.foot.cable_force_max]
    assert model.jnt_stiffness[model.joint(modelgen.FOOT_JOINT).id] == 6213.0


def test_set_override_reaches_the_model(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["model", "mjcf", "--set", "torso.mass=4.8", "--set", "wheels.mass=0.3"]) == 0
    model = mujoco.MjModel.from_xml_string(capsys.readouterr().out)
    assert model.body(modelgen.TORSO_BODY).mass[0] == 4.8
    assert float(np.sum(model.body_mass)) == pytest.approx(4.8 + 3 * 0.3 + 0.4, abs=1e-12)


def test_bad_override_exits_2_naming_the_key(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["model", "urdf", "--set", "torso.mass=-1"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "torso.mass" in captured.err
    assert captured.err.startswith("archer model: error:")
    assert len(captured.err.strip().splitlines()) == 1


def test_missing_robot_config_exits_2(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    missing = tmp_path / "robot.toml"
    assert main(["model", "mjcf", "--robot-config", str(missing)]) == 2
    assert str(missing) in capsys.readouterr().err


def test_unknown_format_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["model", "sdf"])
    assert info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_console_script(robot: Robot) -> None:
    assert ARCHER.is_file(), f"console script not installed at {ARCHER}"
    result = subprocess.run([str(ARCHER), "model", "mjcf"], capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 0, result.stderr
    assert result.stdout == modelgen.mjcf(robot)
    model = mujoco.MjModel.from_xml_string(result.stdout)
    assert model.opt.timestep == 0.001
