"""The per-robot calibration file (``archer calibrate``): what the sensors read at rest, measured, not hand-edited.

The file is ``$ARCHER_CALIBRATION_DIR/<robot>.toml``, else ``configs/calibration/<robot>.toml``
(:func:`calibration_path`); one ``[calibration]`` table, a :class:`Calibration`. Every process that
reads the sensors loads it by robot id (:func:`load_calibration`; a missing default file is no
correction, logged): the lowlevel's estimator applies the IMU's bias and alignment
(:meth:`Calibration.correct_imu`), the canopen backend subtracts the foot zero, the recorder
embeds the file in the session.

The IMU model (the HIL's ``[hil.sensor_errors]`` is the same): the VN-100 is mounted rotated by
``R_m = Ry(pitch) Rx(roll)`` from the torso and its gyro has a bias ``b`` in its own axes, so it
reports ``q_imu = q_torso ⊗ q_m`` and ``ω_imu = R_mᵀ ω + b``. At rest on the stand (torso upright,
any yaw, ``ω = 0``) the mean rate is ``b`` and gravity's up direction in the IMU's frame,
``u = R(q_imu)ᵀ e_z = R_mᵀ e_z = (−sin p, cos p sin r, cos p cos r)``, gives
``roll = atan2(u_y, u_z)``, ``pitch = atan2(−u_x, √(u_y² + u_z²))`` (:func:`alignment_from_quats`).
The correction: ``q_torso = q_imu ⊗ q_m⁻¹``, ``ω = R_m (ω_imu − b)``.

The foot zero ``foot_zero_m`` is the foot encoder's deflection reading (m) at its hard stop (the foot
hanging, the cable slack): the backend reports ``reading − foot_zero_m``.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated

import msgspec
import numpy as np
import numpy.typing as npt

from core import config as core_config
from core import topics
from core.params import Robot
from core.so3 import quat_conj_wxyz, quat_from_rpy_wxyz, quat_mul_wxyz, quat_normalize_wxyz, quat_rotate_wxyz
from lowlevel.canopen_config import CanopenConfig
from lowlevel.errors import LowlevelError

FloatArray = npt.NDArray[np.float64]
_LOG = logging.getLogger("archer.lowlevel.calibration")
#: Environment variable naming the directory of the calibration files (default: configs/calibration/).
CALIBRATION_DIR_ENV = "ARCHER_CALIBRATION_DIR"
#: rad/s: a VN-100's bias is ~1e-3; beyond this the robot was not at rest (or the IMU is broken).
MAX_GYRO_BIAS_RAD_S = 0.1
#: rad (≈ 11°): a mounting error the small-angle alignment may correct; beyond, fix the mount.
MAX_ALIGNMENT_RAD = 0.2
#: m: the foot encoder's zero within its travel's first 2 cm.
MAX_FOOT_ZERO_M = 0.02

GyroBias = Annotated[float, msgspec.Meta(ge=-MAX_GYRO_BIAS_RAD_S, le=MAX_GYRO_BIAS_RAD_S)]
Alignment = Annotated[float, msgspec.Meta(ge=-MAX_ALIGNMENT_RAD, le=MAX_ALIGNMENT_RAD)]


class CalibrationError(LowlevelError):
    """A calibration could not be measured, or its file is missing or out of bounds (the message says which)."""


class Calibration(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One robot's calibration (module docstring): ``gyro_bias_rad_s`` the IMU's rate at rest (its axes),
    ``imu_alignment_rad`` (roll, pitch) its mounting rotation ``R_m``, ``foot_zero_m`` the foot encoder's
    reading at the hard stop, ``mocap_body_to_torso_m`` the mocap bridge's pivot offset (torso frame) when
    it was calibrated (recorded, from configs/mocap.toml). ``robot_id``, ``measured_utc``, ``rest_s`` and
    ``imu_samples`` say where it came from. The default is no correction."""

    robot_id: str = topics.DEFAULT_ROBOT_ID
    measured_utc: str = ""
    rest_s: Annotated[float, msgspec.Meta(ge=0.0, le=3600.0)] = 0.0
    imu_samples: Annotated[int, msgspec.Meta(ge=0)] = 0
    gyro_bias_rad_s: tuple[GyroBias, GyroBias, GyroBias] = (0.0, 0.0, 0.0)
    imu_alignment_rad: tuple[Alignment, Alignment] = (0.0, 0.0)
    foot_zero_m: Annotated[float, msgspec.Meta(ge=-MAX_FOOT_ZERO_M, le=MAX_FOOT_ZERO_M)] = 0.0
    mocap_body_to_torso_m: tuple[float, float, float] | None = None

    @property
    def alignment_wxyz(self) -> FloatArray:
        """``q_m``: the IMU's mounting rotation ``Ry(pitch) Rx(roll)``."""
        return quat_from_rpy_wxyz(self.imu_alignment_rad[0], self.imu_alignment_rad[1], 0.0)

    def correct_imu(self, quat_imu_wxyz: FloatArray, gyro_imu: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The torso's attitude and rate from the IMU's: ``q_imu ⊗ q_m⁻¹`` and ``R_m (ω_imu − b)`` (rad/s)."""
        q_m = self.alignment_wxyz
        quat = quat_normalize_wxyz(quat_mul_wxyz(np.asarray(quat_imu_wxyz, dtype=np.float64), quat_conj_wxyz(q_m)))
        omega = quat_rotate_wxyz(q_m, np.asarray(gyro_imu, dtype=np.float64) - np.asarray(self.gyro_bias_rad_s))
        return quat, omega


class CalibrationFile(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The file as written: one ``[calibration]`` table."""

    calibration: Calibration


def calibration_dir() -> Path:
    """``$ARCHER_CALIBRATION_DIR``, else ``configs/calibration/``."""
    env = os.environ.get(CALIBRATION_DIR_ENV, "")
    return Path(env) if env else core_config.config_dir() / "calibration"


def calibration_path(robot_id: str) -> Path:
    """The calibration file of ``robot_id``: ``<calibration_dir>/<robot>.toml``."""
    return calibration_dir() / f"{topics.validate_robot_id(robot_id)}.toml"


def load_calibration(path: Path | str | None = None, *, robot_id: str = topics.DEFAULT_ROBOT_ID) -> Calibration:
    """The calibration at ``path`` (it must exist), else :func:`calibration_path` of ``robot_id`` (missing:
    no correction, logged). :class:`CalibrationError` naming the file and key when it does not validate,
    or when it was measured for another robot."""
    explicit = path is not None
    file = Path(path) if path is not None else calibration_path(robot_id)
    if not file.is_file():
        if explicit:
            raise CalibrationError(f"calibration file {file} does not exist (run `archer calibrate`)")
        _LOG.info("no calibration file %s: IMU and foot uncorrected (run `archer calibrate`)", file)
        return Calibration(robot_id=robot_id)
    try:
        calibration = core_config.load(CalibrationFile, file).calibration
    except core_config.ConfigError as exc:
        raise CalibrationError(f"calibration file {file}: {exc} (measure it again with `archer calibrate`)") from exc
    if not explicit and calibration.robot_id != robot_id:
        raise CalibrationError(
            f"calibration file {file} was measured for robot {calibration.robot_id!r}, not {robot_id!r}"
        )
    return calibration


def _toml_value(value: object) -> str:
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, tuple | list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)


def calibration_toml(calibration: Calibration) -> str:
    """The file's text: a comment, then ``[calibration]`` with every field (``mocap_body_to_torso_m`` if set)."""
    lines = [
        "# archer calibration: written by `archer calibrate` (measured at rest on the stand), not hand-edited.",
        "[calibration]",
    ]
    for name in calibration.__struct_fields__:
        value = getattr(calibration, name)
        if value is not None:
            lines.append(f"{name} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def write_calibration(calibration: Calibration, path: Path) -> None:
    """Write ``calibration`` to ``path`` (mode 0644: no secrets), atomically (a temporary file renamed)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(calibration_toml(calibration))
    tmp.chmod(0o644)
    tmp.replace(path)


def alignment_from_quats(quats_wxyz: Sequence[FloatArray]) -> tuple[float, float]:
    """(roll, pitch) rad of the IMU's mounting from its orientations at rest (module docstring): the mean of
    gravity's up direction ``R(q)ᵀ e_z`` in the IMU's frame, whatever the torso's yaw."""
    up = np.mean(
        [quat_rotate_wxyz(quat_conj_wxyz(quat_normalize_wxyz(q)), np.array([0.0, 0.0, 1.0])) for q in quats_wxyz],
        axis=0,
    )
    ux, uy, uz = (float(c) for c in up)
    return math.atan2(uy, uz), math.atan2(-ux, math.hypot(uy, uz))


def calibration_from_samples(
    *,
    robot_id: str,
    rest_s: float,
    quats_wxyz: Sequence[FloatArray],
    gyros_rad_s: Sequence[FloatArray],
    foot_m: Sequence[float],
    mocap_body_to_torso_m: tuple[float, float, float] | None = None,
) -> Calibration:
    """The :class:`Calibration` of samples at rest: the mean rate, the alignment, the mean foot reading.
    :class:`CalibrationError` with no samples, or a value outside its bound (naming it and what to check)."""
    if not quats_wxyz or not gyros_rad_s or not foot_m:
        raise CalibrationError("no IMU or foot samples at rest: is the VN-100 streaming and the foot drive mapped?")
    bias = tuple(float(v) for v in np.mean(np.asarray(gyros_rad_s, dtype=np.float64), axis=0))
    roll, pitch = alignment_from_quats(quats_wxyz)
    table = {
        "robot_id": robot_id,
        "measured_utc": datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z"),
        "rest_s": float(rest_s),
        "imu_samples": len(quats_wxyz),
        "gyro_bias_rad_s": bias,
        "imu_alignment_rad": (roll, pitch),
        "foot_zero_m": float(np.mean(foot_m)),
        "mocap_body_to_torso_m": mocap_body_to_torso_m,
    }
    try:
        return msgspec.convert(table, Calibration)
    except msgspec.ValidationError as exc:
        raise CalibrationError(
            f"the measurement is out of bounds: {exc} (measured {table}); the robot must rest on its stand, drives "
            f"disabled; an alignment beyond {MAX_ALIGNMENT_RAD} rad is a mis-mounted IMU (fix the mount), a foot "
            f"zero beyond {MAX_FOOT_ZERO_M} m a foot not at its hard stop"
        ) from exc


def measure_at_rest(
    robot: Robot,
    cfg: CanopenConfig,
    *,
    robot_id: str,
    rest_s: float,
    mocap_body_to_torso_m: tuple[float, float, float] | None = None,
) -> Calibration:
    """Measure a :class:`Calibration` through the lowlevel's own master (a
    :class:`~lowlevel.backends.canopen.CanopenBackend` of ``cfg``, without mocap and without a foot zero): its
    commissioning, then ``rest_s`` of cycles with the drives disabled, every reading kept. A backend fault
    meanwhile (a lost IMU or drive) is a :class:`CalibrationError`."""
    from lowlevel.backends.canopen import CanopenBackend

    raw = msgspec.structs.replace(cfg, mocap=msgspec.structs.replace(cfg.mocap, source="none"))
    backend = CanopenBackend(robot, config=raw, mocap=None)
    quats: list[FloatArray] = []
    gyros: list[FloatArray] = []
    foot: list[float] = []
    try:
        backend.start()
        backend.set_enabled(False)
        for _ in range(max(1, round(rest_s / backend.period_s))):
            backend.write(np.zeros(3), 0.0)
            backend.wait_next()
            faults = backend.poll_faults()
            if faults:
                raise CalibrationError(f"a fault while measuring at rest: {faults[0][0]}: {faults[0][1]}")
            reading = backend.read()
            quats.append(np.asarray(reading.quat_wxyz, dtype=np.float64))
            gyros.append(np.asarray(reading.angular_velocity_body, dtype=np.float64))
            foot.append(float(reading.foot_deflection_m))
    finally:
        backend.close()
    return calibration_from_samples(
        robot_id=robot_id,
        rest_s=rest_s,
        quats_wxyz=quats,
        gyros_rad_s=gyros,
        foot_m=foot,
        mocap_body_to_torso_m=mocap_body_to_torso_m,
    )
