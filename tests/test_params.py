"""``core.params``: robot.toml loads into typed, frozen structures; every bad value is named."""

from __future__ import annotations

import copy
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core import config
from core.errors import ConfigError, CoreError
from core.params import LIMITS_PROFILES, Foot, Limits, Robot, Torso, Wheels, load_robot, robot_from_table


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")


def _toml_lines(table: dict[str, Any], prefix: str) -> list[str]:
    scalars = [f"{k} = {_toml_value(v)}" for k, v in table.items() if not isinstance(v, dict)]
    lines = ([f"[{prefix}]"] if prefix and scalars else []) + scalars
    for key, value in table.items():
        if isinstance(value, dict):
            lines += _toml_lines(value, f"{prefix}.{key}" if prefix else key)
    return lines


def write_toml(path: Path, table: dict[str, Any]) -> Path:
    """Write a table of tables / scalars / arrays as TOML (enough for robot.toml)."""
    path.write_text("\n".join(_toml_lines(table, "")) + "\n", encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def robot_table() -> dict[str, Any]:
    return config.read_toml(config.config_path("robot.toml"))


def test_toml_writer_round_trips(tmp_path: Path, robot_table: dict[str, Any]) -> None:
    path = write_toml(tmp_path / "robot.toml", robot_table)
    assert config.read_toml(path) == robot_table
    assert load_robot("sim", path) == load_robot("sim")


def test_loads_typed_values(robot: Robot) -> None:
    assert isinstance(robot.torso, Torso) and isinstance(robot.wheels, Wheels) and isinstance(robot.foot, Foot)
    assert isinstance(robot.limits, Limits)
    assert robot.robot.id == "archer"
    assert robot.torso.mass == 4.55 and isinstance(robot.torso.mass, float)
    assert robot.torso.inertia_diag == (0.04131, 0.04093, 0.02210)
    assert robot.wheels.positions[1] == (-0.0388, 0.0672, 0.0548)
    assert robot.foot.travel == (0.0, 0.1)
    assert isinstance(robot.actuators.wheel_encoder_counts_per_rev, int)
    assert robot.total_mass == pytest.approx(5.91, abs=1e-12)
    assert robot.gravity == 9.81
    assert robot.foot.cable_force_max == pytest.approx(6.0 * 3.0 / 0.0375, rel=1e-12)


def test_axes_matrix_is_the_orthogonal_triad(robot: Robot) -> None:
    a = robot.wheels.axes_matrix
    np.testing.assert_array_equal(a[:, 1], robot.wheels.axes[1])
    np.testing.assert_allclose(a.T @ a, np.eye(3), atol=1e-12)
    assert np.linalg.det(a) == pytest.approx(1.0, abs=1e-12)
    for axis in robot.wheels.axes:  # 54.74° from torso z
        assert math.degrees(math.acos(axis[2])) == pytest.approx(54.7356, abs=1e-3)


@pytest.mark.parametrize(
    ("attr", "value"),
    [("profile", "hardware"), ("torso", None), ("limits", None)],
)
def test_robot_is_frozen(robot: Robot, attr: str, value: Any) -> None:
    with pytest.raises(AttributeError):
        setattr(robot, attr, value)


def test_nested_structs_are_frozen(robot: Robot) -> None:
    with pytest.raises(AttributeError):
        setattr(robot.torso, "mass", 1.0)  # noqa: B010 (a static assignment would not type-check)
    with pytest.raises(AttributeError):
        setattr(robot.limits, "wheel_torque_max", 100.0)  # noqa: B010
    with pytest.raises(TypeError):
        robot.wheels.positions[0] = (0.0, 0.0, 0.0)  # type: ignore[index]


def test_both_limits_profiles(robot: Robot, robot_hw: Robot) -> None:
    assert LIMITS_PROFILES == ("sim", "hardware")
    assert robot.profile == "sim" and robot_hw.profile == "hardware"
    assert (robot.limits.wheel_torque_max, robot.limits.spring_stiffness) == (15.0, 11732.0)
    assert (robot_hw.limits.wheel_torque_max, robot_hw.limits.spring_stiffness) == (1.5, 6213.0)
    # the sim profile's wheels spin fast enough for a flip (docs/decisions.md); the hardware's do not
    assert (robot.limits.wheel_speed_max, robot_hw.limits.wheel_speed_max) == (2500.0, 600.0)
    assert robot.torso == robot_hw.torso and robot.foot == robot_hw.foot


def test_unknown_profile_is_named() -> None:
    with pytest.raises(ConfigError, match=r"unknown limits profile 'lab'.*\['sim', 'hardware'\]") as info:
        load_robot("lab")
    assert "robot.toml" in str(info.value)


def test_overrides_apply_and_ints_become_floats() -> None:
    robot = load_robot("sim", overrides=("torso.mass=5", "limits.sim.wheel_torque_max=7.5"))
    assert robot.torso.mass == 5.0 and isinstance(robot.torso.mass, float)
    assert robot.limits.wheel_torque_max == 7.5


def test_error_type() -> None:
    with pytest.raises(CoreError):
        load_robot("sim", overrides=("torso.mass=-1",))
    assert issubclass(ConfigError, ValueError)


def _edit(table: dict[str, Any], dotted: str, value: Any) -> dict[str, Any]:
    """A copy of ``table`` with ``dotted`` set to ``value`` (or deleted when ``value`` is ``...``)."""
    out = copy.deepcopy(table)
    *parents, last = dotted.split(".")
    node = out
    for part in parents:
        node = node.setdefault(part, {})
    if value is Ellipsis:
        del node[last]
    else:
        node[last] = value
    return out


_R = 1.0 / math.sqrt(2.0)

BAD_FILES = [
    ("bogus", {"x": 1}, [r"unknown field `bogus`"]),
    ("torso.bogus", 1.0, [r"unknown field `bogus`", r"\$\.torso"]),
    ("limits.sim.bogus", 1.0, [r"unknown field `bogus`", r"\$\.limits"]),
    ("torso.mass", ..., [r"missing required field `mass`", r"\$\.torso"]),
    ("sensors", ..., [r"missing required field `sensors`"]),
    ("torso.mass", -1.0, [r"> 0", r"\$\.torso\.mass"]),
    ("wheels.mass", 0.0, [r"> 0", r"\$\.wheels\.mass"]),
    ("torso.mass", "heavy", [r"Expected `float`, got `str`", r"\$\.torso\.mass"]),
    ("torso.inertia_diag", [0.04, -0.01, 0.02], [r"positive definite", r"inertia_diag", r"\$\.torso"]),
    ("foot.inertia_diag", [0.001, 0.001, 0.0], [r"positive definite", r"\$\.foot"]),
    ("wheels.inertia_diag", [0.0005, 0.0005, 0.0011], [r"triangle inequality", r"\$\.wheels"]),
    ("torso.inertia_diag", [0.04], [r"length 3", r"\$\.torso\.inertia_diag"]),
    (
        "wheels.axes",
        [[1.0, 0.0, 0.1], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        [r"axes\[0\] = \(1\.0, 0\.0, 0\.1\) is not a unit vector", r"\$\.wheels"],
    ),
    (
        "wheels.axes",
        [[1.0, 0.0, 0.0], [0.0, _R, _R], [0.0, 0.0, 1.0]],
        [r"orthogonal triad", r"\$\.wheels"],
    ),
    (
        "wheels.axes",
        [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
        [r"right-handed", r"\$\.wheels"],
    ),
    ("foot.travel", [0.01, 0.1], [r"travel \(0\.01, 0\.1\)", r"\$\.foot"]),
    ("foot.travel", [0.0, 0.0], [r"travel", r"\$\.foot"]),
    ("foot.travel", [0.0, -0.1], [r"travel", r"\$\.foot"]),
    ("foot.travel", [0.0, 0.05, 0.1], [r"length 2", r"\$\.foot\.travel"]),
    ("foot.rest_offset_z", 0.1, [r"rest_offset_z", r"\$\.foot"]),
    ("foot.spring_damping", -1.0, [r">= 0", r"\$\.foot\.spring_damping"]),
    ("robot.id", 3, [r"Expected `str`, got `int`", r"\$\.robot\.id"]),
    ("actuators.wheel_encoder_counts_per_rev", 1.5, [r"Expected `int`", r"wheel_encoder_counts_per_rev"]),
    ("limits.hardware", ..., [r"missing required field", r"hardware", r"limits"]),
    ("limits.hardware.spring_stiffness", -6213.0, [r"> 0", r"limits\.hardware\.spring_stiffness"]),
]


@pytest.mark.parametrize(("key", "value", "patterns"), BAD_FILES, ids=[f"{k}={v!r}"[:40] for k, v, _ in BAD_FILES])
def test_invalid_file_names_file_and_key(
    tmp_path: Path, robot_table: dict[str, Any], key: str, value: Any, patterns: list[str]
) -> None:
    path = write_toml(tmp_path / "robot.toml", _edit(robot_table, key, value))
    with pytest.raises(ConfigError) as info:
        load_robot("sim", path)
    message = str(info.value)
    assert message.startswith(str(path)), message
    assert "np.float64" not in message
    for pattern in patterns:
        assert re.search(pattern, message), (pattern, message)


def test_override_errors_name_the_key() -> None:
    with pytest.raises(ConfigError, match=r"\$\.torso\.mass"):
        load_robot("sim", overrides=("torso.mass=-1",))
    with pytest.raises(ConfigError, match=r"'mass' is not a table"):
        load_robot("sim", overrides=("torso.mass.value=1",))


def test_missing_and_invalid_files(tmp_path: Path) -> None:
    missing = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match="not found") as info:
        load_robot("sim", missing)
    assert str(missing) in str(info.value)
    broken = tmp_path / "broken.toml"
    broken.write_text("[torso]\nmass = = 4.55\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="invalid TOML") as info:
        load_robot("sim", broken)
    assert str(broken) in str(info.value)


def test_robot_from_table_uses_source_name(robot_table: dict[str, Any]) -> None:
    with pytest.raises(ConfigError, match=r"^my-source: "):
        robot_from_table(_edit(robot_table, "torso.mass", -1.0), source="my-source")
    assert robot_from_table(robot_table, "hardware").limits.spring_stiffness == 6213.0
