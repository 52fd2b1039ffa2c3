"""The dynamic checks, through the lowlevel's own master (:class:`~lowlevel.backends.canopen.CanopenBackend`).

Its commissioning (vendor id, rated data, mode, max torque, heartbeats, PDO mapping, the VN-100's
first packet) runs first; a refusal there fails every check of this module with its message. Then:

1. **at rest**, drives disabled, ``rest_s``: the VN-100's packet rate (``stats.imu_samples``), the
   orientations and rates → ``imu.*`` (:func:`lowlevel.preflight.checks.imu_checks`);
2. drives enabled at zero torque for ``settle_s``. The torso must be free to turn and not drop: on
   a gimbal stand (the HIL: ``hil.plant.stand = "gimbal"``; a stand that lets go, the HIL's default
   ``until_commanded``, drops the robot onto its foot, where it hops and the readings are noise);
3. **foot** (first: upright and at rest): a cable pull of ``foot_force_n`` for ``foot_pull_s``; the
   deflection change → ``foot``; then ``wheel_gap_s`` at zero;
4. **wheels**, one at a time, the others at zero torque: ``+τ`` for ``wheel_pulse_s``, the torso's
   rate change Δω = mean of the last 3 cycles − mean of the 5 before the pulse, then ``−τ`` as long
   (the wheel and the torso end near rest), ``wheel_gap_s`` at zero → ``wheels``
   (:func:`~lowlevel.preflight.checks.wheel_check`); skipped when ``imu.gravity`` or ``imu.rate`` failed
   (the reaction is read in the IMU's frame);
5. **E-STOP**: wheel 0 pulsed, a quick stop (controlword 0x02) after half the pulse, then cycles until
   every drive reports a state other than OPERATION ENABLED → ``estop`` within ``estop_bound_s``
   counted in cycles (``estop_bound_s`` / period: each a SYNC and the drives' statuswords in reply,
   so a loaded computer that stretches the cycles does not fail a drive that stops at once).

Every cycle's backend faults are collected; one during a check fails it with the fault, and the
drives are quick-stopped. The backend is closed (drives disabled, NMT pre-operational) at the end.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import msgspec
import numpy as np
import numpy.typing as npt

from core.messages import PreflightCheck
from core.params import Robot
from lowlevel.backends.base import SensorReading
from lowlevel.backends.canopen import CanopenBackend
from lowlevel.canopen_config import CanopenConfig
from lowlevel.drivers.cia402 import State402
from lowlevel.errors import LowlevelError
from lowlevel.preflight.checks import failed, foot_check, imu_checks, not_run, passed, wheel_check
from lowlevel.preflight.config import PreflightConfig

FloatArray = npt.NDArray[np.float64]
#: The checks of this module, in order.
MOTION_CHECKS = ("imu.rate", "imu.gravity", "imu.gyro_bias", "wheels", "foot", "estop")
_BEFORE, _AFTER = 5, 3


class _Run:
    """One backend session: cycles with a torque command, sensor history and the faults seen."""

    def __init__(self, backend: CanopenBackend) -> None:
        self.backend = backend
        self.faults: list[tuple[str, str]] = []

    def cycles(
        self, n: int, wheel_nm: FloatArray | None = None, foot_n: float = 0.0
    ) -> list[tuple[float, SensorReading]]:
        """``n`` cycles commanding ``wheel_nm`` / ``foot_n`` (zero: None); the readings."""
        tau = np.zeros(3) if wheel_nm is None else wheel_nm
        out = []
        for _ in range(max(1, n)):
            self.backend.write(tau, foot_n)
            t = self.backend.wait_next()
            self.faults += self.backend.poll_faults()
            out.append((t, self.backend.read()))
        return out


def _n(seconds: float, period_s: float) -> int:
    return max(1, round(seconds / period_s))


def run_motion_checks(
    robot: Robot,
    cfg: CanopenConfig,
    pf: PreflightConfig,
    *,
    backend_factory: Callable[[], CanopenBackend] | None = None,
) -> list[PreflightCheck]:
    """The module docstring's checks; never raises for what it finds (a refused commissioning is a result)."""
    # The mocap check reads the topic on its own (lowlevel.preflight.checks): the motion checks' master needs none.
    no_mocap = msgspec.structs.replace(cfg, mocap=msgspec.structs.replace(cfg.mocap, source="none"))
    backend = (backend_factory or (lambda: CanopenBackend(robot, config=no_mocap, mocap=None)))()
    try:
        backend.start()
    except LowlevelError as exc:
        backend.close()
        why = f"the lowlevel's commissioning refused the bus: {exc}"
        return [failed(name, "not run", "commissioning passes", why) for name in MOTION_CHECKS]
    try:
        return _checks(robot, pf, _Run(backend))
    finally:
        backend.set_enabled(False)
        backend.close()


def _checks(robot: Robot, pf: PreflightConfig, run: _Run) -> list[PreflightCheck]:
    backend = run.backend
    period = backend.period_s
    run.cycles(5)
    imu0, readings = backend.stats.imu_samples, run.cycles(_n(pf.rest_s, period))
    span = readings[-1][0] - readings[0][0] + period
    rate = (backend.stats.imu_samples - imu0) / span
    out = imu_checks(
        rate,
        [r.quat_wxyz for _, r in readings],
        [r.angular_velocity_body for _, r in readings],
        rate_range_hz=pf.imu_rate_hz,
        gravity_max_deg=pf.gravity_max_deg,
        gyro_bias_max_rad_s=pf.gyro_bias_max_rad_s,
    )
    lost = [m for c, m in run.faults if c == "imu_lost"]
    run.faults = [(c, m) for c, m in run.faults if c != "imu_lost"]
    if lost and out[0].passed:  # packets at the rate on average, but a gap past canopen.imu.timeout
        out[0] = failed(
            "imu.rate",
            f"{out[0].value}, {lost[0]}",
            f"{out[0].expected}, no gap > canopen.imu.timeout",
            "the VN-100 stream stalls: check the serial link (baud rate, USB adapter latency timer), and that "
            "canopen.imu.timeout suits it",
        )
    imu_ok = all(c.passed for c in out if c.name in ("imu.rate", "imu.gravity"))
    backend.set_enabled(True)
    run.faults += backend.poll_faults()
    if run.faults:
        text = "; ".join(f"{c}: {m}" for c, m in run.faults)
        why = f"the drives did not enable: {text}"
        return [*out, *(failed(n, "not run", "drives enable", why) for n in ("wheels", "foot", "estop"))]
    run.cycles(_n(pf.settle_s, period))
    foot = _foot(pf, run)  # first, upright at rest: the wheel doublets leave the torso slowly tipping
    run.cycles(_n(pf.wheel_gap_s, period))
    out.append(
        _wheels(robot, pf, run)
        if imu_ok
        else not_run(
            "wheels", "not run: fix the imu checks first (the wheel test reads the torso's reaction with the IMU)"
        )
    )
    out += [foot, _estop(pf, run)]
    return out


def _fault_check(name: str, run: _Run, expected: str) -> PreflightCheck | None:
    if not run.faults:
        return None
    run.backend.quick_stop()
    text = "; ".join(f"{c}: {m}" for c, m in run.faults)
    run.faults.clear()
    return failed(name, f"fault {text}", expected, "the bus or a sensor faulted during the test: fix that fault first")


def _gyro(readings: list[tuple[float, SensorReading]]) -> FloatArray:
    return np.asarray(np.mean([r.angular_velocity_body for _, r in readings], axis=0), dtype=np.float64)


def _wheels(robot: Robot, pf: PreflightConfig, run: _Run) -> PreflightCheck:
    period = run.backend.period_s
    n_pulse, n_gap = _n(pf.wheel_pulse_s, period), _n(pf.wheel_gap_s, period)
    wheels = sorted((d.entry for d in run.backend.drives if d.entry.kind == "wheel"), key=lambda e: e.wheel)
    deltas = []
    for entry in wheels:
        tau = np.zeros(3)
        tau[entry.wheel] = pf.wheel_torque_nm
        before = _gyro(run.cycles(_BEFORE))
        after = _gyro(run.cycles(n_pulse, tau)[-_AFTER:])
        run.cycles(n_pulse, -tau)
        run.cycles(n_gap)
        deltas.append(after - before)
        check = _fault_check("wheels", run, "no fault")
        if check is not None:
            return check
    return wheel_check(
        deltas,
        robot.wheels.axes_matrix,
        [e.node for e in wheels],
        min_rate_rad_s=pf.wheel_min_rate_rad_s,
        min_cosine=pf.wheel_min_cosine,
    )


def _foot(pf: PreflightConfig, run: _Run) -> PreflightCheck:
    period = run.backend.period_s
    before = float(np.mean([r.foot_deflection_m for _, r in run.cycles(_BEFORE)]))
    pulled = run.cycles(_n(pf.foot_pull_s, period), foot_n=pf.foot_force_n)
    after = float(np.mean([r.foot_deflection_m for _, r in pulled[-_AFTER:]]))
    run.cycles(_n(pf.foot_pull_s, period))
    check = _fault_check("foot", run, "no fault")
    if check is not None:
        return check
    foot_node = next(d.node for d in run.backend.drives if d.entry.kind == "foot")
    return foot_check(after - before, pf.foot_min_deflection_m, foot_node)


def _estop(pf: PreflightConfig, run: _Run) -> PreflightCheck:
    backend, period = run.backend, run.backend.period_s
    bound = max(1, math.ceil(pf.estop_bound_s / period - 1e-9))
    expected = (
        f"every drive out of OPERATION ENABLED within {bound} cycles ({1e3 * pf.estop_bound_s:g} ms) of the quick stop"
    )
    if any(s is not State402.OPERATION_ENABLED for s in backend.drive_states().values()):
        backend.set_enabled(True)
    tau = np.zeros(3)
    tau[0] = pf.wheel_torque_nm
    run.cycles(_n(pf.wheel_pulse_s / 2.0, period), tau)
    enabled = {n for n, s in backend.drive_states().items() if s is State402.OPERATION_ENABLED}
    if len(enabled) != len(backend.drives):
        return failed(
            "estop",
            f"enabled before the stop: nodes {sorted(enabled)}",
            expected,
            "the drives did not stay enabled for the pulse: see the bus and drive faults",
        )
    t_stop = backend.wait_next()
    backend.quick_stop()
    cycles, t = 0, t_stop
    while cycles < 20 * bound:
        t = backend.wait_next()
        cycles += 1
        if all(s is not State402.OPERATION_ENABLED for s in backend.drive_states().values()):
            break
    run.faults.clear()
    still = sorted(n for n, s in backend.drive_states().items() if s is State402.OPERATION_ENABLED)
    took = f"{cycles} cycles ({1e3 * (t - t_stop):.0f} ms)"
    value = took if not still else f"nodes {still} still enabled after {took}"
    if not still and cycles <= bound:
        return passed("estop", value, expected)
    return failed(
        "estop",
        value,
        expected,
        "a drive kept its power stage on after the quick stop (controlword 0x02): check its quick stop option "
        "code 0x605A and the controlword in RPDO1; never arm until it stops",
    )
