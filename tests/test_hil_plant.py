"""The HIL plant: IMU link, mocap, and the robot kept upright in lockstep by the lowlevel's attitude hold.

Lockstep: the plant — in its own process (:class:`hil.remote.PlantProcess`), as ``archer hil``
runs next to ``archer lowlevel`` — advances 2 ms of physics per SYNC of the canopen backend, and
its drives tick only on SYNC; the backend's master heartbeat and its drive-heartbeat consumer
count SYNCs too. So the outcome (heartbeats and every detector included) does not depend on how
loaded the machine is.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from core import messages, so3
from core.params import Robot
from hil.config import load_hil_config
from hil.plant import RELEASE_TIME, RELEASE_TORQUE, Plant
from hil.remote import PlantProcess
from lowlevel.backends.canopen import CanopenBackend
from lowlevel.canopen_config import load_canopen_config
from lowlevel.config import load_lowlevel_config
from lowlevel.loop import LowlevelLoop
from lowlevel.mocap_source import MocapBuffer
from lowlevel.supervisor import ARMED, RUNNING, SAFE, SupervisorConfig
from sim.twin import TruthSample

DEADLINE = 30.0  # s: bound on waiting for an asynchronous event (never asserted as a time)


@pytest.fixture(scope="module")
def plant_process() -> Iterator[PlantProcess]:
    with PlantProcess() as process:
        yield process


def upright_plan(t0: float) -> messages.Plan:
    """A 40 ms upright plan with zero inputs (it goes stale at once: attitude hold in SAFE)."""
    n = 4
    flight: messages.Mode = "flight"
    return messages.Plan(
        t=t0,
        times=tuple(t0 + 0.01 * k for k in range(n + 1)),
        modes=(flight,) * (n + 1),
        positions=((0.0, 0.0, 0.5),) * (n + 1),
        quats_wxyz=((1.0, 0.0, 0.0, 0.0),) * (n + 1),
        velocities=((0.0, 0.0, 0.0),) * (n + 1),
        angular_velocities_body=((0.0, 0.0, 0.0),) * (n + 1),
        inputs=((0.0, 0.0, 0.0),) * n,
        status="solved",
        deadline=t0 + 0.03,
    )


def test_imu_link_and_mocap_in_real_time(robot: Robot, tmp_path: Path) -> None:
    got: list[tuple[np.ndarray, float, float]] = []
    five = threading.Event()

    def on_mocap(p: np.ndarray, lat: float, t: float) -> None:
        got.append((p, lat, t))
        if len(got) >= 5:
            five.set()

    link = tmp_path / "imu"
    plant = Plant(robot, load_hil_config(), port=0, imu_link=str(link), on_mocap=on_mocap)
    with plant:
        assert os.readlink(link) == plant.imu_path
        assert five.wait(DEADLINE)
        position, latency, _ = got[-1]
        assert latency >= plant.config.sensors.mocap_latency - 1e-9
        marker = robot.sensors.mocap_marker_offset
        np.testing.assert_allclose(position, np.add(plant.config.plant.initial_position, marker), atol=1e-9)
        assert not plant.stats().released  # on its stand: the drives were never enabled
    assert not link.exists()


def test_lockstep_plant_stays_upright_under_the_attitude_hold(
    robot: Robot, tmp_path: Path, plant_process: PlantProcess
) -> None:
    # The sim limits, opted in on both sides (plant and backend): the standing height asserted below is
    # that of the sim spring (11732 N/m; the hardware's 6213 N/m stands the torso at 0.29 m).
    hil_config = load_hil_config(
        overrides=['hil.limits="sim"', "hil.plant.lockstep_steps_per_sync=2", "hil.plant.release_after=0.2"]
    )
    mocap = MocapBuffer()
    truths: list[TruthSample] = []
    plant_process.on_mocap = lambda p, lat, t: mocap.push(p, lat)
    plant_process.on_truth = truths.append
    info = plant_process.open(hil_config, lockstep=True, imu_link=str(tmp_path / "imu"))
    # Every detector at its configured (robot-time) setting, except the two fed asynchronously
    # by the plant process (VN-100 pty, mocap pipe): their arrival is not tied to a SYNC.
    overrides = [f"canopen.bus.port={info.port}", f"canopen.imu.path={info.imu_link}", "canopen.rate_hz=500"]
    overrides += ["canopen.imu.timeout=1.0", "canopen.mocap.fault_timeout=0.0"]
    backend = CanopenBackend(
        robot, config=load_canopen_config(overrides=overrides), mocap=mocap, lockstep=True, allow_sim_limits=True
    )
    loop = LowlevelLoop(
        robot,
        # mocap arrives on wall time, the lockstep loop runs on SYNC time: on a loaded machine 0.1 s of
        # robot time can pass between two samples, so the validity window is the bound's widest.
        load_lowlevel_config(overrides=["lowlevel.rate_hz=500", "lowlevel.estimator.mocap_timeout=0.5"]),
        backend,
        supervisor_config=SupervisorConfig(safe_timeout=60.0),
        autostart=True,
    )
    states = set()
    try:
        loop.start()
        end = time.monotonic() + DEADLINE
        # A plan starts RUNNING only with a valid position (a fused mocap fix): wait for one first.
        while (
            loop.supervisor.state != ARMED
            or not backend._enabled
            or not loop.controller.estimator.position_valid(loop.t)
        ):
            assert time.monotonic() < end, loop.supervisor.faults
            loop.cycle()
        t_enabled = loop.t
        loop.submit_plan(upright_plan(loop.t))
        while loop.t < 3.0:
            states.add(loop.cycle().state)
        stats = plant_process.stats()
    finally:
        backend.close()
        plant_process.close_plant()
    assert states <= {RUNNING, SAFE} and loop.supervisor.state == SAFE, loop.supervisor.faults
    assert loop.supervisor.faults == ()  # heartbeats both ways, TPDOs, drive states: all on SYNC time
    assert backend.stats.missed_tpdos == 0
    assert stats.sim_s == pytest.approx(2 * 1e-3 * backend._syncs, abs=1e-6)  # one 2 ms period per SYNC
    # Released by the controller's torque, or 0.2 s after every drive was enabled at the latest.
    assert stats.released and stats.release_reason in (RELEASE_TORQUE, RELEASE_TIME)
    held = [s for s in truths if s.t <= t_enabled]
    assert held and all(abs(s.position[2] - hil_config.plant.initial_position[2]) < 1e-9 for s in held)
    after = [s for s in truths if s.t > t_enabled + 0.2 + 1.0]
    assert len(after) > 100  # ≥ 1.5 s of simulated time free on its foot, at 200 Hz
    assert max(so3.tilt_angle_wxyz(s.quat_wxyz) for s in truths) < np.radians(10.0)
    assert min(float(s.position[2]) for s in after) > 0.3  # standing on its foot, not lying on the floor
