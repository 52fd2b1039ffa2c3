"""The calibration file's round trip and its loading by robot id into the processes that use it: the
canopen backend built by ``archer lowlevel`` (the foot zero), the lowlevel's loop (the estimator's IMU
correction, on the canopen backend only), and the correction's math against the HIL's IMU model."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pytest

from core.params import Robot
from core.so3 import quat_conj_wxyz, quat_from_rpy_wxyz, quat_mul_wxyz, quat_rotate_wxyz
from deploy.commands.lowlevel import calibration_for
from lowlevel.backends import BackendContext
from lowlevel.backends.canopen import CanopenBackend
from lowlevel.calibration import (
    CALIBRATION_DIR_ENV,
    Calibration,
    alignment_from_quats,
    calibration_path,
    load_calibration,
    write_calibration,
)

CAL = Calibration(
    robot_id="r2", gyro_bias_rad_s=(0.01, -0.02, 0.003), imu_alignment_rad=(0.04, -0.06), foot_zero_m=0.003
)


def test_the_file_round_trips_and_is_found_by_robot_id(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(CALIBRATION_DIR_ENV, str(tmp_path))
    write_calibration(CAL, calibration_path("r2"))
    assert (tmp_path / "r2.toml").stat().st_mode & 0o777 == 0o644
    assert load_calibration(robot_id="r2") == CAL


def test_the_lowlevel_loads_it_on_the_canopen_backend(
    robot: Robot, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(CALIBRATION_DIR_ENV, str(tmp_path))
    write_calibration(CAL, calibration_path("r2"))
    args = argparse.Namespace(overrides=['canopen.mocap.source="none"'], lockstep=False, allow_sim_limits=True)
    backend = CanopenBackend.from_args(args, robot, BackendContext(robot_id="r2"))
    assert backend.foot_zero_m == CAL.foot_zero_m
    other = CanopenBackend.from_args(args, robot, BackendContext(robot_id="archer"))
    assert other.foot_zero_m == 0.0  # no file for that robot: no correction
    assert calibration_for(argparse.Namespace(backend="canopen", robot="r2")) == CAL
    assert calibration_for(argparse.Namespace(backend="twin", robot="r2")) is None


def test_the_correction_undoes_the_hils_imu_model() -> None:
    """The HIL reports ``q_torso ⊗ q_m`` and ``R_mᵀ ω + b`` (hil/plant.py): the correction gives back the
    torso's attitude and rate, and the alignment is measured whatever the torso's yaw."""
    q_m = quat_from_rpy_wxyz(*CAL.imu_alignment_rad, 0.0)
    q_torso = quat_from_rpy_wxyz(0.1, -0.2, 2.5)
    omega = np.array([0.3, -0.1, 0.7])
    q_imu = quat_mul_wxyz(q_torso, q_m)
    gyro = quat_rotate_wxyz(quat_conj_wxyz(q_m), omega) + np.array(CAL.gyro_bias_rad_s)
    q, w = CAL.correct_imu(q_imu, gyro)
    assert abs(abs(float(np.dot(q, q_torso))) - 1.0) < 1e-12
    np.testing.assert_allclose(w, omega, atol=1e-12)
    roll, pitch = alignment_from_quats([quat_mul_wxyz(quat_from_rpy_wxyz(0.0, 0.0, yaw), q_m) for yaw in (0.0, 2.0)])
    assert roll == pytest.approx(CAL.imu_alignment_rad[0], abs=1e-12)
    assert pitch == pytest.approx(CAL.imu_alignment_rad[1], abs=1e-12)
    assert math.isclose(float(np.linalg.norm(q)), 1.0)


def test_the_mocap_bridge_takes_the_calibrated_body_to_torso_offset(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``archer mocap`` loads the robot's file too: its ``mocap_body_to_torso_m`` replaces configs/mocap.toml's
    pivot offset; without one (or without a file) the config's stays."""
    import msgspec

    from deploy.commands.mocap import with_calibrated_offset
    from lowlevel.mocap_config import load_mocap_config

    monkeypatch.setenv(CALIBRATION_DIR_ENV, str(tmp_path))
    config = load_mocap_config()
    assert with_calibrated_offset(config, "r2") == config  # no file: the config's offset
    write_calibration(CAL, calibration_path("r2"))
    assert with_calibrated_offset(config, "r2") == config  # a file without a mocap offset
    measured = msgspec.structs.replace(CAL, mocap_body_to_torso_m=(0.01, -0.02, 0.11))
    write_calibration(measured, calibration_path("r2"))
    assert with_calibrated_offset(config, "r2").frame.pivot_offset_torso_m == (0.01, -0.02, 0.11)
    assert with_calibrated_offset(config, "r2").frame.up_axis == config.frame.up_axis  # nothing else changes
