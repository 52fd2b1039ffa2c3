"""The canopen lowlevel backend against the simulated bus over real socketcand TCP.

The plant (``hil.plant.Plant``: server, drives, VN-100 pty, twin) runs in its own process
(:class:`hil.remote.PlantProcess`, one fresh plant per test) on an ephemeral port, so the
plant's real-time threads and the master do not share a GIL; the backend connects with
python-can's socketcand client and commissions the drives with the ``canopen`` package. The
kill test runs ``archer lowlevel --backend canopen`` as a real subprocess and SIGKILLs it.
Waits are bounded by a generous deadline; detectors not under test are relaxed.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from core.errors import ConfigError
from core.messages import FaultSpec
from core.params import Robot
from hil.config import load_hil_config
from hil.drive import DriveConfig, drive_configs
from hil.od import EDS_PATH
from hil.remote import PlantProcess
from lowlevel.backends import BACKENDS
from lowlevel.backends.canopen import CanopenBackend
from lowlevel.canopen_config import CanopenConfig, load_canopen_config
from lowlevel.drivers.cia402 import State402
from lowlevel.errors import LowlevelError

DEADLINE = 10.0  # s: generous bound for waiting on an asynchronous event (never asserted)
REPO = Path(__file__).resolve().parent.parent


#: Detectors not under test, relaxed so a loaded machine does not trip them (the kill test and
#: tests/test_hil_faults.py exercise them at their configured values).
RELAXED = {"consumer_timeout_ms": 500, "drive_heartbeat_timeout_ms": 1000, "enable_timeout": 5.0}


def canopen_config(plant: PlantProcess, **extra: object) -> CanopenConfig:
    overrides = [f"canopen.bus.port={plant.port}", f"canopen.imu.path={plant.imu_link}", 'canopen.mocap.source="none"']
    overrides += [f"canopen.{k}={v}" for k, v in {**RELAXED, **extra}.items()]
    return load_canopen_config(overrides=overrides)


@pytest.fixture(scope="session")
def robot(robot_hw: Robot) -> Robot:
    """The canopen backend runs the hardware limits, as the HIL's drives and twin do (the sim ones
    need an explicit opt-in: lowlevel/drive_limits.py)."""
    return robot_hw


@pytest.fixture(scope="module")
def plant_process() -> Iterator[PlantProcess]:
    with PlantProcess() as process:
        yield process


def open_plant(process: PlantProcess, tmp_path: Path, drives: list[DriveConfig] | None = None) -> PlantProcess:
    """A fresh plant (robot on its stand) in ``process``."""
    process.open(load_hil_config(overrides=['hil.plant.stand="always"']), drives=drives, imu_link=str(tmp_path / "imu"))
    return process


@pytest.fixture
def plant(plant_process: PlantProcess, tmp_path: Path) -> Iterator[PlantProcess]:
    try:
        yield open_plant(plant_process, tmp_path)
    finally:
        plant_process.close_plant()


def run_cycles(backend: CanopenBackend, n: int, torques: np.ndarray | None = None, foot: float = 0.0) -> None:
    for _ in range(n):
        backend.wait_next()
        backend.write(np.zeros(3) if torques is None else torques, foot)


def cycle_until(
    backend: CanopenBackend, done: Callable[[], bool], torques: np.ndarray | None = None, foot: float = 0.0
) -> bool:
    """Run cycles until ``done()`` or :data:`DEADLINE` s (the machine may be loaded: never count on a cycle)."""
    end = time.monotonic() + DEADLINE
    while not done():
        if time.monotonic() > end:
            return False
        run_cycles(backend, 1, torques, foot)
    return True


# --------------------------------------------------------------------------- pure parts


def test_config_matches_the_simulated_drives(robot: Robot) -> None:
    config = load_canopen_config()
    expected = {c.node_id: (c.kind, c.rated_current_ma, c.rated_torque_mnm) for c in drive_configs(robot)}
    assert {d.node: (d.kind, d.rated_current_ma, d.rated_torque_mnm) for d in config.drives} == expected
    assert "canopen" in BACKENDS


# --------------------------------------------------------------------------- over the bus


def test_commissioning_bring_up_torque_and_quick_stop(robot: Robot, plant: PlantProcess) -> None:
    backend = CanopenBackend(robot, config=canopen_config(plant))
    max_torque = {c.node_id: c.max_torque_permille for c in drive_configs(robot)}
    try:
        backend.start()
        assert set(plant.nmt_states().values()) == {"OPERATIONAL"}
        for node in max_torque:
            assert plant.od_get(node, 0x6060) == 10 and plant.od_get(node, 0x1017) == 50
            assert plant.od_get(node, 0x1016, 1) == (127 << 16) | RELAXED["consumer_timeout_ms"]
            assert plant.od_get(node, 0x6072) == max_torque[node]
        assert cycle_until(backend, lambda: set(backend.drive_states().values()) == {State402.SWITCH_ON_DISABLED})
        backend.set_enabled(True)
        assert set(plant.drive_states().values()) == {State402.OPERATION_ENABLED}
        reasons = [t.reason for t in plant.transitions(1)[-3:]]
        assert reasons == ["controlword 0x0006", "controlword 0x0007", "controlword 0x000F"]
        expected = {1: 0.5, 2: -0.25, 3: 0.0, 4: 1.25}  # 100 N of cable = 1.25 N·m at the motor

        def commanded() -> bool:
            torques = plant.torque_commands()
            return all(abs(torques[n] - v) < 3e-3 for n, v in expected.items())

        assert cycle_until(backend, commanded, np.array([0.5, -0.25, 0.0]), foot=100.0)
        assert backend.poll_faults() == []
        statuses = backend.drive_statuses()  # what LowlevelStatus.drives carries to the dashboard
        assert [d.node for d in statuses] == sorted(max_torque)
        assert {d.state for d in statuses} == {"OPERATION_ENABLED"}
        assert all(d.statusword & 0x6F == 0x27 for d in statuses)
        backend.quick_stop()
        assert cycle_until(
            backend, lambda: State402.OPERATION_ENABLED not in plant.drive_states().values(), np.full(3, 0.5), 100.0
        )
        assert set(plant.torque_commands().values()) == {0.0}
        backend.set_enabled(True)  # re-enable after a quick stop
        assert set(plant.drive_states().values()) == {State402.OPERATION_ENABLED}
        backend.set_enabled(False)
        assert cycle_until(backend, lambda: set(plant.drive_states().values()) == {State402.SWITCH_ON_DISABLED})
    finally:
        backend.close()


def test_a_stalled_loop_stops_every_drive_through_the_heartbeat_consumer(robot: Robot, plant: PlantProcess) -> None:
    """The master heartbeat goes out with the cycle's SYNC, not from a thread of its own: a loop that
    stops cycling (hung, not dead) is seen by every drive's consumer (100 ms) like a dead master."""
    backend = CanopenBackend(robot, config=canopen_config(plant, consumer_timeout_ms=100))
    try:
        backend.start()
        backend.set_enabled(True)
        assert set(plant.drive_states().values()) == {State402.OPERATION_ENABLED}
        run_cycles(backend, 50, np.full(3, 0.1))
        end = time.monotonic() + DEADLINE
        while State402.OPERATION_ENABLED in plant.drive_states().values() and time.monotonic() < end:
            time.sleep(0.01)  # the loop is "hung": no cycle, no SYNC, no heartbeat
        for node in (1, 2, 3, 4):
            left = next(t for t in reversed(plant.transitions(node)) if t.old is State402.OPERATION_ENABLED)
            assert left.reason == "heartbeat of node 127 lost"
        assert set(plant.torque_commands().values()) == {0.0}
        assert cycle_until(backend, lambda: any(code.startswith("emcy_0x8130") for code, _ in backend.poll_faults()))
    finally:
        backend.close()


def test_a_vanished_bus_is_a_fault_not_a_crash(robot: Robot, plant_process: PlantProcess, tmp_path: Path) -> None:
    plant = open_plant(plant_process, tmp_path)
    backend = CanopenBackend(robot, config=canopen_config(plant))
    try:
        backend.start()
        run_cycles(backend, 5)
        plant.close_plant()  # the server goes away under the running loop
        codes: set[str] = set()

        def both_seen() -> bool:
            codes.update(code for code, _ in backend.poll_faults())
            return {"can_error", "imu_lost"} <= codes  # the bus and the VN-100 pty went away

        assert cycle_until(backend, both_seen)
        backend.set_enabled(False)  # never raises
        backend.quick_stop()
    finally:
        backend.close()


def test_drive_with_a_different_rated_torque_is_rejected(
    robot: Robot, tmp_path: Path, plant_process: PlantProcess
) -> None:
    configs = list(drive_configs(robot))
    configs[1] = dataclasses.replace(configs[1], rated_torque_mnm=1200)
    plant = open_plant(plant_process, tmp_path, drives=configs)
    try:
        backend = CanopenBackend(robot, config=canopen_config(plant))
        with pytest.raises(LowlevelError, match=r"drive node 2: object 0x6076:00 \(rated torque \(mN·m\)\) is 1200"):
            backend.start()
        backend.close()
    finally:
        plant.close_plant()


def test_drive_refusing_the_torque_mode_is_rejected(robot: Robot, tmp_path: Path, plant_process: PlantProcess) -> None:
    eds = tmp_path / "no_mode.eds"
    text = EDS_PATH.read_text()
    section = text.index("[6060]")
    end = text.index("\n\n", section)
    eds.write_text(text[:section] + text[section:end].replace("AccessType=rw", "AccessType=ro") + text[end:])
    configs = list(drive_configs(robot))
    configs[2] = dataclasses.replace(configs[2], eds_path=eds)
    plant = open_plant(plant_process, tmp_path, drives=configs)
    try:
        backend = CanopenBackend(robot, config=canopen_config(plant))
        with pytest.raises(
            LowlevelError, match=r"drive node 3: writing 10 to 0x6060:00 \(modes of operation\) refused"
        ):
            backend.start()
        backend.close()
    finally:
        plant.close_plant()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_killed_lowlevel_stops_every_drive_through_the_heartbeat_consumer(plant: PlantProcess, tmp_path: Path) -> None:
    """SIGKILL of the lowlevel: every drive's consumer (100 ms) expires on its first tick past the
    timeout (drive time) and takes the 0x6007 reaction. The delay after the last master heartbeat
    on the wire (the 150 ms requirement) is printed as a measurement, not asserted: it includes
    how the two processes were scheduled."""
    canopen_toml = tmp_path / "canopen.toml"
    text = (REPO / "configs" / "canopen.toml").read_text()
    text = re.sub(r"^port = \d+", f"port = {plant.port}", text, flags=re.M)
    text = re.sub(r'^path = ".*"', f'path = "{plant.imu_link}"', text, flags=re.M)
    text = text.replace('source = "zenoh"', 'source = "none"')
    # The master's detectors are not under test: each at its configuration bound.
    for key, bound in (("drive_heartbeat_timeout_ms", 1000), ("missed_cycles_fault", 500)):
        text = re.sub(rf"^{key} = \d+", f"{key} = {bound}", text, flags=re.M)
    text = re.sub(r"^timeout = [\d.]+", "timeout = 1.0", text, flags=re.M)
    canopen_toml.write_text(text)
    zenoh_cfg = tmp_path / "zenoh.json5"
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    zenoh_cfg.write_text(
        json.dumps(
            {
                "mode": "peer",
                "listen": {"endpoints": [endpoint]},
                "connect": {"endpoints": []},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        )
    )
    env = {**os.environ, "ARCHER_CANOPEN_CONFIG": str(canopen_toml), "OPENBLAS_NUM_THREADS": "1"}
    argv = [sys.executable, "-m", "deploy.cli", "lowlevel", "--backend", "canopen", "--autostart"]
    argv += ["--zenoh-config", str(zenoh_cfg), "--set", "lowlevel.rate_hz=500"]
    heartbeats: list[float] = []
    watch_bus = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=plant.port, tcp_tune=True)
    stop = threading.Event()

    def watch() -> None:
        while not stop.is_set():
            msg = watch_bus.recv(timeout=0.05)
            if msg is not None and msg.arbitration_id == 0x77F:
                heartbeats.append(time.monotonic())

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    proc = subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        end = time.monotonic() + 60.0
        while set(plant.drive_states().values()) != {State402.OPERATION_ENABLED}:
            assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else ""
            assert time.monotonic() < end, "the lowlevel never enabled the drives"
            time.sleep(0.01)
        t_kill = time.monotonic()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=DEADLINE)
        end = time.monotonic() + DEADLINE
        while State402.OPERATION_ENABLED in plant.drive_states().values() and time.monotonic() < end:
            time.sleep(0.005)
    finally:
        stop.set()
        watcher.join()
        watch_bus.shutdown()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert State402.OPERATION_ENABLED not in plant.drive_states().values()
    left, expiries = [], []
    for node in (1, 2, 3, 4):
        transition = next(t for t in reversed(plant.transitions(node)) if t.old is State402.OPERATION_ENABLED)
        assert transition.reason == "heartbeat of node 127 lost"
        assert transition.t >= t_kill  # enabled until the kill
        expiry = plant.consumer_expiries(node)[-1]
        assert expiry.node == 127 and expiry.timeout == pytest.approx(0.1)
        # detected on the first drive tick past the consumer timeout, and that tick is the reaction
        assert expiry.previous_tick - expiry.last <= expiry.timeout < expiry.detected - expiry.last
        assert transition.t == expiry.detected
        left.append(transition.t)
        expiries.append(expiry)
    last_beat = max(t for t in heartbeats if t <= t_kill)
    print(
        f"drives left OPERATION ENABLED {[round(1e3 * (t - t_kill)) for t in left]} ms after SIGKILL, "
        f"{[round(1e3 * (t - last_beat)) for t in left]} ms after the last master heartbeat on the wire "
        f"(requirement 150 ms); in drive time {[round(1e3 * (e.detected - e.last), 1) for e in expiries]} ms "
        "after the last heartbeat consumed"
    )


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("consumer_timeout_ms", 501),
        ("drive_heartbeat_timeout_ms", 1001),
        ("missed_cycles_fault", 501),
        ("imu.timeout", 1.5),
        ("mocap.fault_timeout", 2.0),
    ],
)
def test_a_safety_timeout_beyond_its_bound_is_rejected_naming_the_key(key: str, value: float) -> None:
    """Each safety timeout of the canopen backend has an upper bound; the error names the key."""
    with pytest.raises(ConfigError, match=rf"\$\.canopen\.{re.escape(key)}`"):
        load_canopen_config(overrides=[f"canopen.{key}={value}"])


def test_a_tpdo_wait_past_the_cycle_is_rejected_naming_the_key() -> None:
    with pytest.raises(ConfigError, match=r"tpdo_timeout_ms 2\.0 must be shorter than the cycle \(2 ms"):
        load_canopen_config(overrides=["canopen.tpdo_timeout_ms=2.0"])


def test_drive_telemetry_reaches_the_drive_statuses_and_follows_the_supply(robot: Robot, plant: PlantProcess) -> None:
    """TPDO4 (every ``telemetry_every`` SYNCs): current ≈ τ / k_t, DC link = the HIL's supply, the
    temperature rising above ambient under torque (and not without), a ``low_supply`` fault lowering the DC link."""
    backend = CanopenBackend(robot, config=canopen_config(plant, telemetry_every=5))
    configs = {c.node_id: c for c in drive_configs(robot)}
    ambient = configs[1].ambient_c
    try:
        backend.start()
        assert all(plant.od_get(n, 0x1803, 2) == 5 for n in configs)
        assert cycle_until(backend, lambda: set(backend.drive_states().values()) == {State402.SWITCH_ON_DISABLED})
        backend.set_enabled(True)
        torques, foot = np.array([0.5, -0.25, 0.0]), 100.0  # 100 N of cable = 1.25 N·m at the foot motor
        motor_nm = {1: 0.5, 2: -0.25, 3: 0.0, 4: 1.25}
        k_t = {n: c.rated_torque_mnm / c.rated_current_ma for n, c in configs.items()}  # N·m/A

        def settled() -> bool:
            statuses = {d.node: d for d in backend.drive_statuses()}
            return all(abs(statuses[n].current_a - motor_nm[n] / k_t[n]) < 0.05 for n in configs) and all(
                statuses[n].temperature_c > ambient for n in (1, 2, 4)
            )

        assert cycle_until(backend, settled, torques, foot)
        statuses = {d.node: d for d in backend.drive_statuses()}
        supply_v = plant.od_get(1, 0x6079) / 1000.0
        assert supply_v == 48.0 and {d.dc_bus_v for d in statuses.values()} == {supply_v}
        assert statuses[3].current_a == 0.0 and statuses[3].temperature_c == ambient  # no current, no heating
        assert all(d.temperature_c < ambient + 5.0 for d in statuses.values())  # ≤ 2 °C/s at rated current
        # The following error (TPDO3, counts): velocity × the drive's lag, with the sign of the wheel's spin.
        lag = {n: c.following_lag * c.counts_per_unit for n, c in configs.items()}  # counts per (rad/s or m/s)
        assert cycle_until(
            backend, lambda: _following_errors(backend)[1] > 0 > _following_errors(backend)[2], torques, foot
        )
        speeds = backend.read().wheel_speeds_rad_s
        errors = _following_errors(backend)
        assert errors[1] == pytest.approx(speeds[0] * lag[1], rel=0.5)
        assert abs(errors[3]) <= abs(errors[1]) / 10  # no torque on wheel 3
        plant.inject(FaultSpec(kind="low_supply", code=30000))
        assert cycle_until(backend, lambda: {d.dc_bus_v for d in backend.drive_statuses()} == {30.0}, torques, foot)
    finally:
        backend.close()


def _following_errors(backend: CanopenBackend) -> dict[int, int]:
    return {d.node: d.following_error for d in backend.drive_statuses()}
