"""`archer calibrate` against the real HIL plant with deliberately wrong sensors (``[hil.sensor_errors]``: a
gyro bias, the IMU mounted tilted, a foot encoder offset): it measures them back, and the lowlevel's
parts loaded with the file (the canopen backend with its foot zero, the estimator with its IMU
correction) see the torso upright, at rest and the foot at zero, where without it they are off by
the injected errors. Everything is real: `archer hil` and `archer calibrate` as processes, the
socketcand bus, the CiA 402 drives and the VN-100 over TCP.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core.params import load_robot
from lowlevel.backends.canopen import CanopenBackend
from lowlevel.calibration import Calibration, CalibrationError, load_calibration
from lowlevel.canopen_config import load_canopen_config
from lowlevel.config import EstimatorConfig
from lowlevel.estimator import Estimator
from lowlevel.preflight.checks import gravity_angle_deg
from tests.test_preflight_hil import HIL_DEADLINES, REPO, Hil

BIAS_RAD_S = (0.01, -0.02, 0.005)
TILT_RAD = (0.05, -0.03)
FOOT_OFFSET_M = 0.004
ERRORS = (
    f"hil.sensor_errors.gyro_bias_rad_s={list(BIAS_RAD_S)}",
    f"hil.sensor_errors.imu_tilt_rad={list(TILT_RAD)}",
    f"hil.sensor_errors.foot_offset_m={FOOT_OFFSET_M}",
)
TILT_DEG = math.degrees(math.acos(math.cos(TILT_RAD[0]) * math.cos(TILT_RAD[1])))  # the IMU's gravity error


def _calibrate(hil: Hil, cal_dir: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    argv = [sys.executable, "-m", "deploy.cli", "calibrate", "--json", "--rest", "2", "--zenoh-config", str(hil.zenoh)]
    env = {**hil.env, "ARCHER_CALIBRATION_DIR": str(cal_dir)}
    return subprocess.run([*argv, *hil.canopen_sets, *extra], cwd=REPO, env=env, capture_output=True, text=True)


def _at_rest(hil: Hil, calibration: Calibration | None) -> tuple[float, float, float]:
    """(gravity angle deg, |ω| rad/s, foot m) the backend + estimator report at rest, mean of 1 s."""
    sets = [f"canopen.bus.port={hil.bus_port}", f'canopen.imu.path="socket://127.0.0.1:{hil.imu_port}"']
    cfg = load_canopen_config(overrides=[*sets, *HIL_DEADLINES, 'canopen.mocap.source="none"'])
    robot = load_robot("hardware")
    cal = calibration or Calibration()
    backend = CanopenBackend(robot, config=cfg, mocap=None, foot_zero_m=cal.foot_zero_m)
    estimator = Estimator(robot, EstimatorConfig(), dt=backend.period_s, calibration=calibration)
    angles, rates, foot = [], [], []
    try:
        backend.start()
        for _ in range(round(1.0 / backend.period_s)):
            backend.write(np.zeros(3), 0.0)
            t = backend.wait_next()
            estimate = estimator.update(backend.read(), t, 0.0)
            angles.append(gravity_angle_deg(estimate.quat_wxyz))
            rates.append(float(np.linalg.norm(estimate.angular_velocity_body)))
            foot.append(estimate.foot_deflection)
    finally:
        backend.close()
    return float(np.mean(angles)), float(np.mean(rates)), float(np.mean(foot))


@pytest.fixture
def hil(tmp_path: Path) -> Iterator[Hil]:
    """`archer hil` on its gimbal stand with the sensor errors."""
    started = Hil(tmp_path, *ERRORS)
    yield started
    started.stop()


def test_calibrate_measures_the_injected_errors_and_the_lowlevel_corrects_them(hil: Hil, tmp_path: Path) -> None:
    run = _calibrate(hil, tmp_path / "cal")
    assert run.returncode == 0, run.stdout + run.stderr
    printed = json.loads(run.stdout)
    path = tmp_path / "cal" / "archer.toml"
    assert printed["path"] == str(path) and path.stat().st_mode & 0o777 == 0o644
    cal = load_calibration(path)
    np.testing.assert_allclose(cal.gyro_bias_rad_s, BIAS_RAD_S, atol=2e-3)
    np.testing.assert_allclose(cal.imu_alignment_rad, TILT_RAD, atol=math.radians(0.3))
    assert cal.foot_zero_m == pytest.approx(FOOT_OFFSET_M, abs=2e-4)
    assert cal.robot_id == "archer" and cal.imu_samples > 100 and cal.mocap_body_to_torso_m is not None

    angle, rate, foot = _at_rest(hil, cal)
    assert angle < 1.0 and rate < 3e-3 and abs(foot) < 3e-4, (angle, rate, foot)
    angle, rate, foot = _at_rest(hil, None)
    assert angle > TILT_DEG - 0.5 and rate > 0.015 and foot > FOOT_OFFSET_M - 3e-4, (angle, rate, foot)


def test_a_calibration_of_another_robot_or_out_of_bounds_is_refused(tmp_path: Path, monkeypatch: Any) -> None:
    monkeypatch.setenv("ARCHER_CALIBRATION_DIR", str(tmp_path))
    assert load_calibration(robot_id="archer") == Calibration()  # none measured: no correction
    (tmp_path / "archer.toml").write_text('[calibration]\nrobot_id = "other"\n')
    with pytest.raises(CalibrationError, match="measured for robot 'other'"):
        load_calibration(robot_id="archer")
    (tmp_path / "archer.toml").write_text('[calibration]\nrobot_id = "archer"\nimu_alignment_rad = [0.5, 0.0]\n')
    with pytest.raises(CalibrationError, match="imu_alignment_rad"):
        load_calibration(robot_id="archer")
    with pytest.raises(CalibrationError, match="does not exist"):
        load_calibration(tmp_path / "missing.toml")
