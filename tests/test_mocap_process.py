"""The `archer mocap` process over Zenoh: the mock end to end, the IMU check against a `state`
publisher, a stopped reader, a system that never answers, `--check`, and the HIL's NatNet server.

Real parts: the `motioncapture` library (its `mock`, its `optitrack` client), Zenoh sessions on
private loopback ports, `python -m deploy.cli mocap` as a subprocess, hil/natnet.py's server.
The pure transforms and each check's reaction on its own: tests/test_mocap_bridge.py.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from core import messages, topics
from core.params import load_robot
from core.so3 import quat_from_rpy_wxyz
from deploy.zenoh_session import open_session
from lowlevel.mocap_config import MocapBridgeConfig, load_mocap_config
from lowlevel.mocap_frames import axis_angle_quat_wxyz, marker_point
from lowlevel.mocap_process import MocapBridge
from lowlevel.mocap_source import ZenohMocapSource
from tests.support import ROOT, free_port, zenoh_config_on_port

MARKER = np.asarray(load_robot("hardware").sensors.mocap_marker_offset, dtype=np.float64)
UPRIGHT = np.array([1.0, 0.0, 0.0, 0.0])
ROBOT = "archer"


def _wait(pred: Callable[[], bool], what: str, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def _config(*overrides: str) -> MocapBridgeConfig:
    return load_mocap_config(overrides=("mocap.system=mock", *overrides))


# --------------------------------------------------------------------------- helpers


class _Collected:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.mocap: list[messages.Mocap] = []
        self.status: list[messages.MocapStatus] = []

    def subscribe(self, session: Any) -> list[Any]:
        def on_mocap(sample: Any) -> None:
            msg = messages.decode(sample.payload.to_bytes(), messages.Mocap)
            with self.lock:
                self.mocap.append(msg)

        def on_status(sample: Any) -> None:
            msg = messages.decode(sample.payload.to_bytes(), messages.MocapStatus)
            with self.lock:
                self.status.append(msg)

        return [
            session.declare_subscriber(topics.key(ROBOT, "mocap"), on_mocap),
            session.declare_subscriber(topics.key(ROBOT, "mocap_status"), on_status),
        ]

    def last_status(self) -> messages.MocapStatus | None:
        with self.lock:
            return self.status[-1] if self.status else None

    def n_mocap(self) -> int:
        with self.lock:
            return len(self.mocap)


class _StatePublisher:
    """The lowlevel's ``state`` (only its orientation matters here) at 100 Hz from a thread."""

    def __init__(self, session: Any) -> None:
        self.pub = session.declare_publisher(topics.key(ROBOT, "state"))
        self.quat_wxyz = UPRIGHT
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq = 0
        while not self._stop.wait(0.01):
            seq += 1
            z3 = (0.0, 0.0, 0.0)
            state = messages.State(
                seq=seq,
                t=time.monotonic(),
                position=(0.0, 0.0, 0.5),
                quat_wxyz=messages.as_quat_wxyz(self.quat_wxyz),
                velocity=z3,
                angular_velocity_body=z3,
                contact=False,
                wheel_angles=z3,
                wheel_speeds=z3,
                foot_deflection=0.0,
                foot_velocity=0.0,
            )
            self.pub.put(messages.encode(state))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.pub.undeclare()


def _alive(session: Any) -> bool:
    replies = list(session.liveliness().get(topics.alive_key(ROBOT, "mocap"), timeout=1.0))
    return any(r.ok is not None for r in replies)


def test_archer_mocap_mock_publishes_in_archer_frame(tmp_path: Path) -> None:
    port = free_port()
    config = zenoh_config_on_port(tmp_path, port)
    log = (tmp_path / "mocap.log").open("w")
    seen = _Collected()
    with open_session(endpoint=f"tcp/127.0.0.1:{port}") as session:
        subs = seen.subscribe(session)
        lowlevel_source = ZenohMocapSource(session, ROBOT)  # what the canopen backend reads
        proc = subprocess.Popen(
            [
                *(sys.executable, "-m", "deploy.cli", "mocap", "--system", "mock", "--zenoh-config", str(config)),
                *("--set", "mocap.frame.yaw_offset_deg=90", "--set", "mocap.mock.position_m=[1.0, 0.0, 0.6016]"),
            ],
            cwd=ROOT,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        try:
            _wait(
                lambda: seen.n_mocap() >= 20 and (s := seen.last_status()) is not None and s.published >= 20,
                "mocap samples and a status from `archer mocap --system mock`",
            )
            assert _alive(session)
            taken = lowlevel_source.take()
            assert taken is not None and lowlevel_source.decode_errors == 0 and lowlevel_source.received >= 20
            np.testing.assert_allclose(taken[0], [0.0, 1.0, 0.6016], atol=1e-6)
            proc.send_signal(signal.SIGINT)
            assert proc.wait(timeout=20) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            log.close()
            lowlevel_source.close()
            for sub in subs:
                sub.undeclare()
        _wait(lambda: not _alive(session), "alive/mocap to go away")
    text = (tmp_path / "mocap.log").read_text()
    assert "mocap: mock" in text and "mocap: stopped" in text, text
    # The mock's pivot (1, 0, 0.6016) in the mocap world, turned 90° about z: archer's (0, 1, 0.6016),
    # the marker point 0.1016 m above the torso origin (0, 1, 0.5).
    for msg in seen.mocap:
        np.testing.assert_allclose(msg.position, [0.0, 1.0, 0.6016], atol=1e-6)
        assert msg.flags == messages.MOCAP_FLAG_ORIENTATION_UNCHECKED  # no lowlevel here
        assert msg.latency >= 0.0
    assert [m.seq for m in seen.mocap] == sorted(m.seq for m in seen.mocap)
    status = [s for s in seen.status if s.published > 0][-1]
    assert status.system == "mock" and status.rigid_body == "archer" and status.state == "streaming"
    assert status.rate_hz > 0.0 and status.imu_check == "no_state"
    assert status.dropped["jump"] == status.dropped["occluded"] == 0
    assert status.position is not None
    np.testing.assert_allclose(status.position, [0.0, 1.0, 0.5], atol=1e-6)


def test_bridge_against_the_lowlevel_state_and_a_stopped_stream() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    seen = _Collected()
    with open_session(endpoint=endpoint) as test_session, open_session(endpoint=endpoint) as bridge_session:
        subs = seen.subscribe(test_session)
        state = _StatePublisher(test_session)
        bridge = MocapBridge(_config("mocap.status_hz=20.0"), MARKER, bridge_session, robot_id=ROBOT).start()
        runner = threading.Thread(target=bridge.run, daemon=True)
        runner.start()
        try:
            # Upright IMU, upright body: published unflagged.
            _wait(lambda: any(m.flags == 0 for m in list(seen.mocap)), "an unflagged sample")
            _wait(lambda: (s := seen.last_status()) is not None and s.imu_check == "agrees", "imu_check agrees")
            # The IMU says the robot lies on its side: nothing more is published, the drops are counted.
            state.quat_wxyz = axis_angle_quat_wxyz((1.0, 0.0, 0.0), math.pi / 2)
            _wait(lambda: (s := seen.last_status()) is not None and s.imu_check == "disagrees", "disagreement")
            n_before = seen.n_mocap()
            first = seen.last_status()
            assert first is not None
            _wait(
                lambda: (
                    (s := seen.last_status()) is not None
                    and s.dropped["orientation"] >= first.dropped["orientation"] + 20
                ),
                "more orientation drops",
            )
            assert seen.n_mocap() <= n_before + 1  # at most one sample already on its way
            # The reader stops delivering frames: stalled, once; then it resumes.
            state.quat_wxyz = UPRIGHT
            assert bridge.reader is not None
            before = seen.last_status()
            assert before is not None
            os.kill(bridge.reader.pid, signal.SIGSTOP)
            try:
                _wait(lambda: (s := seen.last_status()) is not None and s.state == "stalled", "a stalled status")
            finally:
                os.kill(bridge.reader.pid, signal.SIGCONT)
            _wait(lambda: (s := seen.last_status()) is not None and s.state == "streaming", "streaming again")
            final = seen.last_status()
            assert final is not None and final.dropped["stall"] >= before.dropped["stall"] + 1
        finally:
            bridge.stop()
            runner.join(10.0)
            bridge.close()
            state.close()
            for sub in subs:
                sub.undeclare()
    assert bridge.reader is not None and bridge.reader.poll() is not None


def test_a_system_that_never_answers_never_blocks_the_shutdown() -> None:
    """OptiTrack's client waits in ``connect`` (holding its GIL) for a server: here none."""
    silent_port = free_port()
    cfg = load_mocap_config(
        overrides=(
            "mocap.system=optitrack",
            "mocap.hostname=127.0.0.1",
            f'mocap.options={{port_command = "{silent_port}"}}',
        )
    )
    with open_session(endpoint=f"tcp/127.0.0.1:{free_port()}") as session:
        bridge = MocapBridge(cfg, MARKER, session, robot_id=ROBOT).start()
        bridge.run(1.0)  # the status loop keeps going although the reader is stuck
        status = bridge.status()
        assert status.state == "connecting" and status.frames == 0
        assert bridge.reader is not None and bridge.reader.poll() is None  # still waiting in connect
        bridge.close()
    assert bridge.reader.poll() is not None


def _check(tmp_path: Path, port: int, *extra: str) -> subprocess.CompletedProcess[str]:
    config = zenoh_config_on_port(tmp_path, port)
    return subprocess.run(
        [
            *(sys.executable, "-m", "deploy.cli", "mocap", "--system", "mock", "--check", "--check-seconds", "1.5"),
            *("--zenoh-config", str(config), *extra),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_check_prints_the_pose_and_the_imu_agreement(tmp_path: Path) -> None:
    port = free_port()
    with open_session(endpoint=f"tcp/127.0.0.1:{port}") as session:
        alone = _check(tmp_path, port)
        assert alone.returncode == 0, alone.stdout + alone.stderr
        assert "z +0.500 m" in alone.stdout and "NOT CHECKED" in alone.stdout
        assert _check(tmp_path, port, "--require-imu").returncode == 1
        state = _StatePublisher(session)
        try:
            agrees = _check(tmp_path, port)
            flipped = _check(tmp_path, port, "--set", "mocap.frame.up_axis=y")
        finally:
            state.close()
    assert agrees.returncode == 0 and "orientation vs IMU gravity: agrees" in agrees.stdout, agrees.stdout
    assert flipped.returncode == 1 and "DISAGREES" in flipped.stdout, flipped.stdout
    assert "check frame.up_axis" in flipped.stdout


def test_a_body_the_system_does_not_see_is_never_published() -> None:
    """The reader's frames without the body (the mock streams another one) → occluded, nothing on ``mocap``."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    seen = _Collected()
    cfg = _config("mocap.status_hz=20.0", 'mocap.options={rigid_bodies = "other(0,0,0.6,1,0,0,0)"}')
    with open_session(endpoint=endpoint) as test_session, open_session(endpoint=endpoint) as bridge_session:
        subs = seen.subscribe(test_session)
        bridge = MocapBridge(cfg, MARKER, bridge_session, robot_id=ROBOT).start()
        runner = threading.Thread(target=bridge.run, daemon=True)
        runner.start()
        try:
            _wait(
                lambda: (s := seen.last_status()) is not None and s.state == "occluded" and s.dropped["occluded"] >= 20,
                "an occluded status",
            )
        finally:
            bridge.stop()
            runner.join(10.0)
            bridge.close()
            for sub in subs:
                sub.undeclare()
    assert seen.n_mocap() == 0
    last = seen.last_status()
    assert last is not None and last.published == 0 and last.position is None


# --------------------------------------------------------------------------- against the HIL's NatNet server


class _NatNetDriver:
    """The HIL's NatNet stream (hil/natnet.py) fed a fixed torso pose on wall-clock time from a thread."""

    def __init__(self, position_m: np.ndarray, quat_wxyz: np.ndarray) -> None:
        import socket

        from hil.config import MocapSettings
        from hil.natnet import NatNetStream

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            data_port = int(s.getsockname()[1])
        self.stream = NatNetStream(MocapSettings(command_port=0, data_port=data_port, up_axis="y")).start()
        assert self.stream.server is not None, self.stream.server_error
        self.command_port = self.stream.server.command_port
        self._pose = (position_m, quat_wxyz)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self._stop.wait(0.001):
            self.stream.sample(time.monotonic() - t0, *self._pose)
            self.stream.flush()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.stream.close()


def test_bridge_reads_the_hil_natnet_server_and_its_faults() -> None:
    """The real ``optitrack`` client against the HIL's NatNet 3.1 server (Y-up): the torso in archer's
    frame; a flipped up axis and an occlusion injected in the server have their documented reactions."""
    torso = np.array([0.3, -0.2, 0.5])
    q = quat_from_rpy_wxyz(0.1, -0.05, 0.4)
    driver = _NatNetDriver(torso, q)
    cfg = load_mocap_config(
        overrides=(
            "mocap.system=optitrack",
            "mocap.hostname=127.0.0.1",
            f'mocap.options={{port_command = "{driver.command_port}"}}',
            "mocap.frame.up_axis=y",
            "mocap.status_hz=20.0",
        )
    )
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    seen = _Collected()

    def status_where(pred: Callable[[messages.MocapStatus], bool]) -> Callable[[], bool]:
        return lambda: (s := seen.last_status()) is not None and pred(s)

    try:
        with open_session(endpoint=endpoint) as test_session, open_session(endpoint=endpoint) as bridge_session:
            subs = seen.subscribe(test_session)
            state = _StatePublisher(test_session)
            state.quat_wxyz = q
            bridge = MocapBridge(cfg, MARKER, bridge_session, robot_id=ROBOT).start()
            runner = threading.Thread(target=bridge.run, daemon=True)
            runner.start()
            try:
                _wait(lambda: any(m.flags == 0 for m in list(seen.mocap)), "unflagged samples from NatNet")
                _wait(status_where(lambda s: s.state == "streaming" and s.imu_check == "agrees"), "streaming")
                with seen.lock:
                    good = [m for m in seen.mocap if m.flags == 0]
                expected_marker = marker_point(torso, q, MARKER)
                for msg in good:
                    np.testing.assert_allclose(msg.position, expected_marker, atol=1e-5)
                status = seen.last_status()
                assert status is not None and status.position is not None
                np.testing.assert_allclose(status.position, torso, atol=1e-5)
                # The server publishes with the other up axis: orientation drops, nothing published.
                driver.stream.faults.up_axis_flipped = True
                _wait(status_where(lambda s: s.dropped["orientation"] >= 20), "orientation drops")
                n_flipped = seen.n_mocap()
                _wait(status_where(lambda s: s.dropped["orientation"] >= 40), "more orientation drops")
                assert seen.n_mocap() <= n_flipped + 1
                driver.stream.faults.up_axis_flipped = False
                # The body not tracked: the client leaves it out of its frames → occluded.
                driver.stream.faults.occluded = True
                _wait(status_where(lambda s: s.state == "occluded" and s.dropped["occluded"] >= 20), "occluded")
                driver.stream.faults.occluded = False
                _wait(status_where(lambda s: s.state == "streaming"), "streaming again")
                # A 0.5 m jump: held (dropped), then the new track is accepted once, flagged, after reacquire_s.
                driver.stream.faults.jump_m = (0.5, 0.0, 0.0)
                _wait(status_where(lambda s: s.state == "jump_hold" and s.dropped["jump"] >= 10), "a jump hold")
                _wait(status_where(lambda s: s.flagged["reacquired"] == 1 and s.state == "streaming"), "reacquired")
                with seen.lock:
                    reacquired = [m for m in seen.mocap if m.flags & messages.MOCAP_FLAG_REACQUIRED]
                assert len(reacquired) == 1
                np.testing.assert_allclose(
                    reacquired[0].position, expected_marker + np.array([0.5, 0.0, 0.0]), atol=1e-5
                )
            finally:
                bridge.stop()
                runner.join(10.0)
                bridge.close()
                state.close()
                for sub in subs:
                    sub.undeclare()
    finally:
        driver.close()


def _readers(pid: int) -> set[int]:
    """The children of ``pid`` running ``lowlevel.mocap_reader``."""
    out: set[int] = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        for child in (task / "children").read_text().split():
            try:
                if "lowlevel.mocap_reader" in Path(f"/proc/{child}/cmdline").read_text():
                    out.add(int(child))
            except FileNotFoundError:
                continue
    return out


def test_a_killed_bridge_leaves_no_reader_behind(tmp_path: Path) -> None:
    """SIGKILL of `archer mocap` while its reader waits in OptiTrack's connect (no frame, no pipe to
    break): the kernel ends the reader too (PR_SET_PDEATHSIG)."""
    port = free_port()
    config = zenoh_config_on_port(tmp_path, port)
    silent = free_port()
    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "deploy.cli", "mocap", "--system", "optitrack", "--zenoh-config", str(config)),
            *("--set", f'mocap.options={{port_command = "{silent}"}}'),
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        _wait(lambda: bool(_readers(proc.pid)), "the reader child")
        (reader,) = _readers(proc.pid)
        proc.kill()
        proc.wait(timeout=10)
        _wait(lambda: not Path(f"/proc/{reader}").exists() or "Z" in _proc_state(reader), "the reader to end")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _proc_state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, IndexError):
        return "Z"
