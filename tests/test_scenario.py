"""Scenario files: parsing, validation (errors name the key), the reference they define."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from core.config import config_dir
from core.errors import ConfigError
from core.trajectory import FLIP_DURATION_S
from sim.scenario import REFERENCE_HEIGHT_M, Scenario, ScenarioReference, load_scenario, parse_scenario

SCENARIOS = sorted((config_dir() / "scenarios").glob("*.toml"))
MINIMAL = {"scenario": {"name": "x", "duration": 1.0}}


def with_table(**tables: object) -> dict[str, object]:
    return {**MINIMAL, **tables}


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_every_shipped_scenario_loads(path: Path) -> None:
    sc = load_scenario(path)
    assert sc.name == path.stem
    assert sc.scenario.duration > 0.0


def test_shipped_scenarios_cover_the_issue() -> None:
    names = {p.stem for p in SCENARIOS}
    assert {
        "hop_in_place",
        "hop_in_place_hardware",
        "square",
        "lissajous",
        "flip",
        "push",
        "model_error",
        "ci_hop",
        "ci_push",
    } <= names
    square = load_scenario(config_dir() / "scenarios" / "square.toml")
    assert square.trajectory is not None and square.trajectory.kind == "square"
    assert (square.trajectory.size, square.trajectory.period) == (1.0, 20.0)
    assert load_scenario(config_dir() / "scenarios" / "hop_in_place_hardware.toml").scenario.limits == "hardware"
    push = load_scenario(config_dir() / "scenarios" / "push.toml")
    (d,) = push.disturbances
    assert math.isclose(d.t_end - d.t_start, 0.1) and float(np.linalg.norm(d.force)) == 100.0
    err = load_scenario(config_dir() / "scenarios" / "model_error.toml")
    assert (err.model_error.torso_mass_scale, err.model_error.spring_stiffness_scale) == (1.1, 0.9)
    assert err.sensors.mocap_latency == 0.005 and err.scenario.duration == 30.0
    outage = load_scenario(config_dir() / "scenarios" / "ci_mpc_outage.toml")
    (fault,) = outage.faults
    assert fault.kind == "mpc_outage" and math.isclose(fault.t_end - fault.t_start, 0.2)


def test_faults_parse_in_order_and_default_to_none() -> None:
    assert parse_scenario(MINIMAL).faults == ()
    sc = parse_scenario(
        with_table(
            faults=[
                {"kind": "mpc_outage", "t_start": 0.2, "t_end": 0.4},
                {"kind": "mocap_dropout", "t_start": 0.5, "t_end": 2.0},
            ]
        )
    )
    assert [(f.kind, f.t_start, f.t_end) for f in sc.faults] == [("mpc_outage", 0.2, 0.4), ("mocap_dropout", 0.5, 2.0)]
    assert sc.faults[0].active(0.2) and not sc.faults[0].active(0.4)


def test_defaults_of_a_minimal_file() -> None:
    sc = parse_scenario(MINIMAL)
    assert sc.scenario.limits == "sim" and sc.scenario.seed == 0
    assert sc.initial.position == (0.0, 0.0, 0.5)
    assert sc.trajectory is None and sc.setpoints == () and sc.disturbances == ()
    np.testing.assert_allclose(sc.initial.quat_wxyz, [1.0, 0.0, 0.0, 0.0])


@pytest.mark.parametrize(
    ("table", "named"),
    [
        ({"scenario": {"name": "x", "duration": 1.0, "durration": 2.0}}, "durration"),
        (with_table(initial={"position": [0.0, 0.0, 0.5], "yaw": 1.0}), "yaw"),
        (with_table(sensors={"imu_noise": 0.1}), "imu_noise"),
        (with_table(model_error={"mass_scale": 1.1}), "mass_scale"),
        (with_table(trajectory={"kind": "square", "radius": 1.0}), "radius"),
        (with_table(disturbances=[{"t_start": 1.0, "t_end": 1.1, "force": [1.0, 0.0, 0.0], "torque": 1}]), "torque"),
        (with_table(controller={"kind": "mpc"}), "controller"),
        (with_table(faults=[{"kind": "mpc_outage", "t_start": 0.1, "t_end": 0.2, "during": 1}]), "during"),
    ],
)
def test_unknown_keys_are_errors_naming_the_key(table: dict[str, object], named: str) -> None:
    with pytest.raises(ConfigError, match=named):
        parse_scenario(table)


@pytest.mark.parametrize(
    ("table", "named"),
    [
        ({"scenario": {"name": "x", "duration": -1.0}}, "duration"),
        ({"scenario": {"name": "x", "duration": 1.0, "limits": "lab"}}, "limits"),
        ({"scenario": {"duration": 1.0}}, "name"),
        (with_table(trajectory={"kind": "circle"}), "kind"),
        (with_table(trajectory={"kind": "square", "size": -1.0}), "size"),
        (with_table(trajectory={"kind": "flip", "axis": "yaw"}), "axis"),
        (with_table(disturbances=[{"t_start": 2.0, "t_end": 1.0, "force": [1.0, 0.0, 0.0]}]), "t_end"),
        (with_table(disturbances=[{"t_start": 1.0, "t_end": 2.0, "force": [1.0, 0.0]}]), "force"),
        (with_table(sensors={"mocap_latency": -0.1}), "mocap_latency"),
        (with_table(model_error={"torso_mass_scale": 0.0}), "torso_mass_scale"),
        (with_table(initial={"position": [0.0, 0.0, -0.1]}), "position"),
        (with_table(setpoints=[{"t": 1.0, "position": [0.0, 0.0]}, {"t": 1.0, "position": [1.0, 0.0]}]), "setpoints"),
        (
            with_table(setpoints=[{"t": 0.0, "position": [0.0, 0.0]}], trajectory={"kind": "square"}),
            "not both",
        ),
        (with_table(faults=[{"kind": "imu_melt", "t_start": 0.1, "t_end": 0.2}]), "expected one of mpc_outage"),
        (with_table(faults=[{"kind": "mpc_outage", "t_start": 0.5, "t_end": 0.5}]), r"t_end.*faults\[0\]"),
        (with_table(faults=[{"kind": "mocap_dropout", "t_start": 0.5}]), "t_end"),
        (with_table(faults=[{"kind": "mpc_outage", "t_start": 1.0, "t_end": 1.2}]), "never happens"),
    ],
)
def test_invalid_values_are_errors_naming_the_key(table: dict[str, object], named: str) -> None:
    with pytest.raises(ConfigError, match=named):
        parse_scenario(table)


def test_bad_files_are_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_scenario(tmp_path / "missing.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[scenario\nname = 1\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_scenario(broken)


def test_overrides_are_validated() -> None:
    sc = parse_scenario(MINIMAL)
    assert sc.with_overrides(duration=5.0, seed=3).scenario.duration == 5.0
    assert sc.with_overrides(seed=3).scenario.seed == 3
    with pytest.raises(ConfigError, match="duration"):
        sc.with_overrides(duration=0.0)
    with pytest.raises(ConfigError, match="seed"):
        sc.with_overrides(seed=-1)


def test_setpoints_are_piecewise_constant_from_the_initial_position() -> None:
    sc = parse_scenario(
        with_table(
            initial={"position": [0.2, -0.1, 0.5]},
            setpoints=[{"t": 1.0, "position": [0.5, 0.0]}, {"t": 2.0, "position": [-1.0, 1.0]}],
        )
    )
    pos, vel, quat = ScenarioReference(sc).sample(np.array([0.0, 0.999, 1.0, 1.5, 2.0, 9.0]))
    np.testing.assert_allclose(pos[:, :2], [[0.2, -0.1], [0.2, -0.1], [0.5, 0.0], [0.5, 0.0], [-1.0, 1.0], [-1.0, 1.0]])
    np.testing.assert_allclose(pos[:, 2], REFERENCE_HEIGHT_M)
    np.testing.assert_allclose(vel, 0.0)
    np.testing.assert_allclose(quat, np.tile([1.0, 0.0, 0.0, 0.0], (6, 1)))


def test_square_reference_visits_the_four_corners() -> None:
    sc = load_scenario(config_dir() / "scenarios" / "square.toml")
    pos, vel, _ = ScenarioReference(sc).sample(np.array([0.0, 5.0, 10.0, 15.0, 2.5]))
    np.testing.assert_allclose(pos[:4, :2], [[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]], atol=1e-12)
    np.testing.assert_allclose(vel[4], [-8.0 / 20.0, 0.0, 0.0])


def test_flip_reference_turns_once_about_pitch_from_the_observed_liftoff() -> None:
    sc = load_scenario(config_dir() / "scenarios" / "flip.toml")
    assert sc.is_flip and sc.trajectory is not None and sc.trajectory.height > 0.0
    ref = ScenarioReference(sc)
    # Hopping with a lift-off at 3.2 s (after `at` = 3 s: the prepare flight), a touchdown at 3.5 s
    # (the boost stance) and a lift-off at 3.6 s: the turn starts there, not at 3 s.
    t = 2.0
    for t_end, contact in ((2.9, False), (3.2, True), (3.5, False), (3.6, True), (3.7, False)):
        while t < t_end - 1e-9:
            ref.observe(t, contact)
            t += 0.01
    assert ref.flip_start == pytest.approx(3.6)
    half = ref.flip_start + FLIP_DURATION_S / 2
    _, _, quat = ref.sample(np.array([3.2, half, 5.0]))
    np.testing.assert_allclose(quat[0], [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(quat[1], [0.0, 0.0, 1.0, 0.0], atol=1e-12)  # half way: π about y
    np.testing.assert_allclose(quat[2], [-1.0, 0.0, 0.0, 0.0], atol=1e-12)  # continuous on S³
    assert ref.angular_velocities_body(np.array([half]))[0, 1] > 0.0


def test_flip_reference_stays_upright_without_observations() -> None:
    ref = ScenarioReference(load_scenario(config_dir() / "scenarios" / "flip.toml"))
    _, _, quat = ref.sample(np.array([2.9, 3.2, 5.0]))
    np.testing.assert_allclose(quat, np.tile([1.0, 0.0, 0.0, 0.0], (3, 1)))
    assert ref.flip_start is None


def test_scenario_file_round_trip_matches_the_design_example(tmp_path: Path) -> None:
    text = """
[scenario]
name = "square"
duration = 20.0
limits = "sim"
seed = 0

[initial]
position = [0.0, 0.0, 0.5]
rpy = [0.0, 0.0, 0.0]
velocity = [0.0, 0.0, 0.0]
angular_velocity = [0.0, 0.0, 0.0]

[trajectory]
kind = "square"
size = 1.0
period = 20.0

[[disturbances]]
t_start = 3.0
t_end = 3.15
force = [100.0, 0.0, 0.0]

[model_error]
torso_mass_scale = 1.0
spring_stiffness_scale = 1.0

[sensors]
imu_gyro_noise = 0.0
mocap_latency = 0.0
"""
    path = tmp_path / "design.toml"
    path.write_text(text)
    sc = load_scenario(path)
    assert isinstance(sc, Scenario)
    assert sc == parse_scenario(tomllib.loads(text))
    assert sc.disturbances[0].force == (100.0, 0.0, 0.0)
