"""The HIL plant: IMU link, mocap, and the robot kept upright in lockstep by the lowlevel's attitude hold.

Lockstep: the plant advances 2 ms of physics per SYNC of the canopen backend (robot time =
SYNCs × 2 ms), so the outcome does not depend on how loaded the machine is.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from core import messages, so3
from core.params import Robot
from hil.config import load_hil_config
from hil.plant import Plant
from lowlevel.backends.canopen import CanopenBackend, MocapBuffer
from lowlevel.canopen_config import load_canopen_config
from lowlevel.config import load_lowlevel_config
from lowlevel.loop import LowlevelLoop
from lowlevel.supervisor import ARMED, RUNNING, SAFE, SupervisorConfig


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
    link = tmp_path / "imu"
    plant = Plant(
        robot, load_hil_config(), port=0, imu_link=str(link), on_mocap=lambda p, lat, t: got.append((p, lat, t))
    )
    with plant:
        assert os.readlink(link) == plant.imu_path
        while len(got) < 5:
            os.sched_yield()
        position, latency, _ = got[-1]
        assert latency >= plant.config.sensors.mocap_latency - 1e-9
        marker = robot.sensors.mocap_marker_offset
        np.testing.assert_allclose(position, np.add(plant.config.plant.initial_position, marker), atol=1e-9)
        assert not plant.stats().released  # on its stand until a drive produces torque
    assert not link.exists()


def test_lockstep_plant_stays_upright_under_the_attitude_hold(robot: Robot, tmp_path: Path) -> None:
    hil_config = load_hil_config(overrides=["hil.plant.lockstep_steps_per_sync=2", 'hil.plant.stand="none"'])
    mocap = MocapBuffer()
    plant = Plant(
        robot,
        hil_config,
        lockstep=True,
        port=0,
        imu_link=str(tmp_path / "imu"),
        on_mocap=lambda p, lat, t: mocap.push(p, lat),
    ).start()
    overrides = [f"canopen.bus.port={plant.port}", f"canopen.imu.path={plant.imu_link}", "canopen.rate_hz=500"]
    overrides += [
        "canopen.missed_cycles_fault=5000",
        "canopen.drive_heartbeat_timeout_ms=5000",
        "canopen.imu.timeout=1.0",
    ]
    backend = CanopenBackend(robot, config=load_canopen_config(overrides=overrides), mocap=mocap, lockstep=True)
    loop = LowlevelLoop(
        robot,
        load_lowlevel_config(overrides=["lowlevel.rate_hz=500"]),
        backend,
        supervisor_config=SupervisorConfig(safe_timeout=60.0),
        autostart=True,
    )
    tilts, heights, states = [], [], set()
    try:
        loop.start()
        while loop.supervisor.state != ARMED or not backend._enabled:
            loop.cycle()
        loop.submit_plan(upright_plan(loop.t))
        while loop.t < 3.0:
            result = loop.cycle()
            states.add(result.state)
            truth = plant.truth()
            tilts.append(so3.tilt_angle_wxyz(truth.quat_wxyz))
            heights.append(float(truth.position[2]))
        stats = plant.stats()
    finally:
        backend.close()
        plant.stop()
    assert stats.released
    assert stats.sim_s >= 2.99  # one 2 ms period per SYNC
    assert states <= {RUNNING, SAFE} and loop.supervisor.state == SAFE, loop.supervisor.faults
    assert max(tilts) < np.radians(10.0)
    assert min(heights[500:]) > 0.3  # standing on its foot, not lying on the floor
