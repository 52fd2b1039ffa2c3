"""Pure evaluations of the preflight's measurements: each returns a :class:`~core.messages.PreflightCheck`.

Names (the ``name`` of each check, in the order :func:`lowlevel.preflight.runner.run_preflight` runs them):
``bus.nodes``, ``bus.identity``, ``bus.pdo``, ``bus.heartbeat``, ``bus.emcy``, ``supply``,
``imu.rate``, ``imu.gravity``, ``imu.gyro_bias``, ``mocap``, ``wheels``, ``foot``, ``estop``.

The wheel test (:func:`wheel_check`): wheel ``i`` given torque τ > 0 puts −τ a_i on the torso
(docs/CONVENTIONS.md; ``a_i`` column ``i`` of ``robot.wheels.axes_matrix``, torso frame), so the
torso's angular rate changes by Δω ∝ −a_i in the IMU's (= torso) frame. On the stand (or on its
foot) the contact resists roll and pitch and leaves yaw free, scaling the horizontal components
down by a factor that varies with the contact, and ARCHER's three axes share the same z component
(yaw cannot tell them apart). So the wheels are told apart by the direction of Δω's horizontal
(torso x, y) part: its cosine with −a_j's for every wheel j; wheel i passes when its own cosine is
the largest in magnitude, positive and at least ``wheel_min_cosine``, with the reaction at least
``wheel_min_rate_rad_s`` and its horizontal part a fifth of that. Another wheel's axis fitting best means
the command reached another wheel (nodes swapped, or ``wheel`` misnumbered in configs/canopen.toml);
a negative cosine, the direction reversed (motor phases, polarity); no reaction, no torque.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from core.messages import PreflightCheck

FloatArray = npt.NDArray[np.float64]


def passed(name: str, value: str, expected: str) -> PreflightCheck:
    return PreflightCheck(name=name, passed=True, value=value, expected=expected)


def failed(name: str, value: str, expected: str, hint: str) -> PreflightCheck:
    return PreflightCheck(name=name, passed=False, value=value, expected=expected, hint=hint)


def not_run(name: str, why: str, *, ok: bool = False) -> PreflightCheck:
    """A check that did not run: ``ok`` (nothing to check, e.g. no mocap configured) passes, else it fails."""
    return PreflightCheck(name=name, passed=ok, value="not run", hint=why, skipped=True)


def gravity_angle_deg(quat_wxyz: FloatArray) -> float:
    """Angle (deg) between gravity in the IMU's frame, ``Rᵀ(q)·(0, 0, −1)``, and the model's at rest on the
    stand (upright: ``(0, 0, −1)``): ``acos(1 − 2(x² + y²))`` for ``q = (w, x, y, z)``."""
    _, x, y, _ = (float(c) for c in quat_wxyz / np.linalg.norm(quat_wxyz))
    return math.degrees(math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y)))))


def imu_checks(
    rate_hz: float,
    quats: Sequence[FloatArray],
    gyros: Sequence[FloatArray],
    *,
    rate_range_hz: tuple[float, float],
    gravity_max_deg: float,
    gyro_bias_max_rad_s: float,
) -> list[PreflightCheck]:
    """``imu.rate``, ``imu.gravity`` (mean quaternion's), ``imu.gyro_bias`` (|mean rate|) at rest."""
    lo, hi = rate_range_hz
    out = []
    expected = f"{lo:g}..{hi:g} Hz"
    if lo <= rate_hz <= hi:
        out.append(passed("imu.rate", f"{rate_hz:.0f} Hz", expected))
    else:
        out.append(
            failed(
                "imu.rate",
                f"{rate_hz:.0f} Hz",
                expected,
                "the VN-100's output rate or baud rate is not the configured one (canopen.imu.baudrate, the "
                "sensor's async output register), or the serial link drops packets",
            )
        )
    if not quats:
        hint = "no VN-100 packet at rest: check canopen.imu.path and the cable"
        out += [not_run("imu.gravity", hint), not_run("imu.gyro_bias", hint)]
        return out
    q = np.mean(np.asarray(quats), axis=0)
    angle = gravity_angle_deg(q)
    expected = f"≤ {gravity_max_deg:g}° from upright"
    if angle <= gravity_max_deg:
        out.append(passed("imu.gravity", f"{angle:.1f}°", expected))
    else:
        flipped = " (upside down: the IMU is mounted rotated 180°)" if angle > 150.0 else ""
        out.append(
            failed(
                "imu.gravity",
                f"{angle:.1f}°",
                expected,
                f"gravity in the IMU's frame is {angle:.0f}° off the model's{flipped}: check the VN-100's "
                "mounting and its reference-frame rotation register against the torso frame (docs/CONVENTIONS.md), "
                "and that the robot stands upright on its stand",
            )
        )
    bias = float(np.linalg.norm(np.mean(np.asarray(gyros), axis=0)))
    expected = f"≤ {gyro_bias_max_rad_s:g} rad/s"
    if bias <= gyro_bias_max_rad_s:
        out.append(passed("imu.gyro_bias", f"{bias:.4f} rad/s", expected))
    else:
        out.append(
            failed(
                "imu.gyro_bias",
                f"{bias:.4f} rad/s",
                expected,
                "the robot moved during the rest window, or the VN-100's gyro bias is off: keep it still on the "
                "stand and rerun; if it persists, run the VN-100's gyro bias calibration",
            )
        )
    return out


def wheel_cosines(delta_omega: FloatArray, axes: FloatArray) -> FloatArray:
    """Cosine of Δω's horizontal (x, y) part with that of the predicted reaction −a_j of each wheel j
    (``axes``: columns a_j, torso frame); zeros where either is 0."""
    h = np.asarray(delta_omega, dtype=np.float64)[:2]
    predicted = -np.asarray(axes, dtype=np.float64)[:2, :]
    norms = np.linalg.norm(predicted, axis=0) * float(np.linalg.norm(h))
    dots = predicted.T @ h
    return np.asarray(np.divide(dots, norms, out=np.zeros_like(dots), where=norms > 0.0), dtype=np.float64)


def wheel_check(
    deltas: Sequence[FloatArray],
    axes: FloatArray,
    nodes: Sequence[int],
    *,
    min_rate_rad_s: float,
    min_cosine: float,
) -> PreflightCheck:
    """``wheels``: ``deltas[i]`` the torso's Δω (rad/s, IMU frame) after +τ on wheel ``i`` (drive ``nodes[i]``)."""
    values, problems = [], []
    for i, delta in enumerate(deltas):
        rate = float(np.linalg.norm(delta))
        cos = wheel_cosines(delta, axes)
        best = int(np.argmax(np.abs(cos)))
        horizontal = float(np.linalg.norm(np.asarray(delta)[:2]))
        values.append(f"wheel {i}: |Δω| {rate:.2f} rad/s, cos {cos[i]:+.2f}")
        who = f"wheel {i} (node {nodes[i]})"
        if rate < min_rate_rad_s:
            problems.append(
                f"{who}: no reaction ({rate:.3f} rad/s): the drive produced no torque (enabled? max torque 0x6072, "
                "motor cable, brake)"
            )
        elif horizontal < min_rate_rad_s / 5.0:
            problems.append(
                f"{who}: the torso only turned about z ({horizontal:.3f} rad/s in x, y): the stand blocks roll and "
                "pitch, so the wheels cannot be told apart — let the torso tilt a few degrees on the stand"
            )
        elif best != i:
            problems.append(
                f"{who}: the torso turned about wheel {best}'s axis (cos {cos[best]:+.2f}): its motor is wheel "
                f"{best}'s — motor cables or node ids swapped, or the wheel index is misnumbered in "
                "configs/canopen.toml [[canopen.drives]]"
            )
        elif cos[i] <= -min_cosine:
            problems.append(
                f"{who}: the torso turned the wrong way (cos {cos[i]:+.2f}): the direction is reversed — "
                "motor phases or the drive's polarity 0x607E (and its encoder) against the model's axis"
            )
        elif cos[i] < min_cosine:
            problems.append(
                f"{who}: the reaction is {math.degrees(math.acos(max(-1.0, min(1.0, float(cos[i]))))):.0f}° off the "
                "model's axis: check the wheel's mounting against robot.toml wheels.axes"
            )
    expected = (
        f"per wheel |Δω| ≥ {min_rate_rad_s:g} rad/s, cos(Δω, −a_i) in x, y ≥ {min_cosine:g} and the best of all wheels"
    )
    value = "; ".join(values)
    if problems:
        return failed("wheels", value, expected, "; ".join(problems))
    return passed("wheels", value, expected)


def foot_check(delta_m: float, min_m: float, node: int) -> PreflightCheck:
    """``foot``: the deflection change (m) during the cable pull; the model: a pull compresses the leg (ℓ grows)."""
    value, expected = f"Δℓ {1e3 * delta_m:+.1f} mm", f"Δℓ ≥ +{1e3 * min_m:g} mm"
    if delta_m >= min_m:
        return passed("foot", value, expected)
    if delta_m <= -min_m:
        hint = (
            f"the foot deflection shrank while the cable pulled: the foot encoder (node {node}) counts the other way "
            "(its polarity, or canopen.foot_counts_per_mm's sign)"
        )
    else:
        hint = (
            f"the foot did not move: the cable motor (node {node}) does not pull — cable slack or off its pulley, "
            "motor cable, max torque 0x6072 — or the foot encoder is not read"
        )
    return failed("foot", value, expected, hint)


def range_check(name: str, value: float, lo: float, hi: float, unit: str, hint: str) -> PreflightCheck:
    """``lo ≤ value ≤ hi`` (unit for the text)."""
    text, expected = f"{value:g} {unit}", f"{lo:g}..{hi:g} {unit}"
    return passed(name, text, expected) if lo <= value <= hi else failed(name, text, expected, hint)
