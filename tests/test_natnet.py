"""The HIL's mocap on OptiTrack NatNet 3.1, read by the real ``motioncapture`` client.

Golden bytes for the encoders (written field by field from the NatNet layout, hil/natnet.py's
docstring), an independent decoder here, the stream's timing on simulated time, and the real
``motioncapture`` optitrack client (libmotioncapture 1.1) against a real plant on 127.0.0.1.
The client runs in a subprocess: its ``connect`` holds the GIL while it blocks on the server's
reply, so in this process it would starve the server's thread. No wall-clock thresholds: counts
with wide margins, waits bounded by a deadline.
"""

from __future__ import annotations

import json
import math
import queue
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from core.config import ConfigError
from core.messages import FaultSpec
from core.params import Robot
from hil.config import MocapSettings, load_hil_config
from hil.faults import FaultError, FaultInjector, validate_fault
from hil.natnet import (
    NAT_CONNECT,
    NAT_MODELDEF,
    NAT_REQUEST_MODELDEF,
    NAT_SERVERINFO,
    NatNetError,
    NatNetServer,
    NatNetStream,
    RigidBodyDef,
    RigidBodySample,
    encode_frame_of_data,
    encode_model_def,
    encode_server_info,
)
from hil.plant import Plant

DEADLINE = 20.0  # s: bound on waiting for the client (never asserted as a time)
SQRT_HALF = math.sqrt(0.5)

# --------------------------------------------------------------------------- golden bytes


def test_server_info_golden_bytes() -> None:
    packet = encode_server_info(data_port=1511, multicast=True, app_name="x", clock_hz=10_000_000)
    expected = bytes.fromhex(
        "0100"
        "1701"  # NAT_SERVERINFO, 279 payload bytes
        "78"
        + "00"
        * 255  # "x", NUL padded to 256
        + "00000000"  # application version
        "03010000"  # NatNet 3.1.0.0
        "8096980000000000"  # 10 000 000 ticks/s (uint64)
        "e705"  # data port 1511
        "01"  # multicast
        "efff2a63"  # 239.255.42.99
    )
    assert packet == expected


def test_model_def_golden_bytes() -> None:
    expected = bytes.fromhex(
        "0500"
        "2300"  # NAT_MODELDEF, 35 payload bytes
        "01000000"  # one dataset
        "01000000"  # type 1: rigid body
        "726200"  # "rb\0"
        "02000000"  # id 2
        "ffffffff"  # parent -1
        "00000000"
        "00000000"
        "00000000"  # offset 0, 0, 0
        "00000000"  # no markers
    )
    assert encode_model_def([RigidBodyDef("rb", 2)]) == expected


def test_frame_of_data_golden_bytes() -> None:
    body = RigidBodySample(3, (1.0, -2.0, 0.5), (1.0, 0.0, 0.0, 0.0))
    packet = encode_frame_of_data(5, [body], 0.25, latency_s=0.005, clock_hz=1000)
    expected = bytes.fromhex(
        "0700"
        "7400"  # NAT_FRAMEOFDATA, 116 payload bytes
        "05000000"  # frame 5
        "00000000"
        "00000000"  # marker sets, unlabeled markers
        "01000000"  # one rigid body:
        "03000000"  # id 3
        "0000803f"
        "000000c0"
        "0000003f"  # x 1, y -2, z 0.5
        "00000000"
        "00000000"
        "00000000"
        "0000803f"  # qx qy qz 0, qw 1
        "00000000"  # mean marker error
        "0100"  # tracked
        "00000000"
        "00000000"
        "00000000"
        "00000000"  # skeletons, labeled markers, force plates, devices
        "00000000"
        "00000000"  # timecode, sub-frame
        "000000000000d03f"  # timestamp 0.25 s (float64)
        "fa00000000000000"  # mid-exposure 250 ticks
        "ff00000000000000"
        "ff00000000000000"  # received, transmit 255 ticks (+5 ms at 1 kHz)
        "0000"  # frame params
        "00000000"  # end of data
    )
    assert packet == expected
    occluded = encode_frame_of_data(5, [RigidBodySample(3, body.position_m, body.quat_wxyz, tracked=False)], 0.25)
    assert occluded[4 + 16 + 36 : 4 + 16 + 38] == b"\0\0"


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: encode_model_def([RigidBodyDef("a" * 256, 1)]), "< 256 bytes"),
        (lambda: encode_model_def([RigidBodyDef("a\0b", 1)]), "without NUL"),
        (lambda: encode_server_info(data_port=0), "data_port 0"),
        (lambda: encode_server_info(data_port=1511, multicast_group="nope"), "not an IPv4"),
        (lambda: encode_frame_of_data(1, [], -1.0), "must be >= 0"),
    ],
)
def test_encoders_reject_what_natnet_cannot_carry(call: Any, message: str) -> None:
    with pytest.raises(NatNetError, match=message):
        call()


# --------------------------------------------------------------------------- an independent decoder


def decode_frame(packet: bytes) -> dict[str, Any]:
    """NAT_FRAMEOFDATA 3.1, read field by field (the rigid bodies, the times, the tags)."""
    message_id, size = struct.unpack_from("<HH", packet, 0)
    assert message_id == 7 and size == len(packet) - 4
    frame, marker_sets, unlabeled, n = struct.unpack_from("<iiii", packet, 4)
    assert marker_sets == unlabeled == 0
    at = 20
    bodies = []
    for _ in range(n):
        rb_id = struct.unpack_from("<i", packet, at)[0]
        x, y, z, qx, qy, qz, qw, _err = struct.unpack_from("<8f", packet, at + 4)
        params = struct.unpack_from("<h", packet, at + 36)[0]
        bodies.append({"id": rb_id, "p": (x, y, z), "q_wxyz": (qw, qx, qy, qz), "tracked": bool(params & 1)})
        at += 38
    assert struct.unpack_from("<iiii", packet, at) == (0, 0, 0, 0)
    at += 16
    _, _, timestamp = struct.unpack_from("<IId", packet, at)
    exposure, received, transmit, params, eod = struct.unpack_from("<QQQhi", packet, at + 16)
    assert at + 16 + 30 == len(packet) and eod == 0
    return {"frame": frame, "bodies": bodies, "t": timestamp, "ticks": (exposure, received, transmit)}


def test_frame_round_trips_through_the_decoder() -> None:
    bodies = [
        RigidBodySample(1, (0.125, 2.5, -3.0), (0.5, 0.5, -0.5, 0.5)),
        RigidBodySample(9, (4.0, 0.0, 1.0), (0.0, 1.0, 0.0, 0.0), tracked=False),
    ]
    out = decode_frame(encode_frame_of_data(77, bodies, 1.5, latency_s=0.01))
    assert out["frame"] == 77 and out["t"] == 1.5
    assert out["ticks"] == (15_000_000, 15_100_000, 15_100_000)
    assert [(b["id"], b["p"], b["q_wxyz"], b["tracked"]) for b in out["bodies"]] == [
        (1, (0.125, 2.5, -3.0), (0.5, 0.5, -0.5, 0.5), True),
        (9, (4.0, 0.0, 1.0), (0.0, 1.0, 0.0, 0.0), False),
    ]


# --------------------------------------------------------------------------- the stream on simulated time


def _run_stream(stream: NatNetStream, seconds: float, dt: float = 0.001) -> list[tuple[float, dict[str, Any]]]:
    """Step ``stream`` with the torso at rest at (1, 2, 3); the (step time, decoded frame) queued."""
    out = []
    for k in range(round(seconds / dt)):
        t = k * dt
        stream.sample(t, np.array([1.0, 2.0, 3.0]), np.array([1.0, 0.0, 0.0, 0.0]))
        while stream._outbox:
            out.append((t, decode_frame(stream._outbox.popleft())))
    return out


def test_stream_rate_latency_and_pose_on_simulated_time() -> None:
    settings = MocapSettings(rate_hz=120.0, latency_s=0.005, up_axis="z", marker_offset_m=(0.0, 0.0, 0.1))
    stream = NatNetStream(settings)
    frames = _run_stream(stream, 1.0)
    assert len(frames) in (119, 120)  # 120 samples in 1 s, the last still in its 5 ms delay line
    for t_sent, frame in frames:
        assert t_sent - frame["t"] == pytest.approx(0.005, abs=1.001e-3)  # the first step at or after
        assert frame["ticks"][1] - frame["ticks"][0] == 50_000
    body = frames[0][1]["bodies"][0]
    assert body["p"] == pytest.approx((1.0, 2.0, 3.1), abs=1e-6) and body["tracked"]
    stream.faults.extra_latency_s = 0.05
    late = _run_stream(stream, 0.5)
    assert all(t - f["t"] >= 0.05 for t, f in late if f["t"] > 0.0)
    assert all(f["ticks"][1] - f["ticks"][0] == 50_000 for _, f in late)  # a network delay: not stamped


def test_stream_noise_has_its_std() -> None:
    stream = NatNetStream(MocapSettings(position_noise_m=0.01, up_axis="z", marker_offset_m=(0.0, 0.0, 0.0)), seed=3)
    frames = _run_stream(stream, 5.0)
    p = np.array([f["bodies"][0]["p"] for _, f in frames]) - (1.0, 2.0, 3.0)
    assert 0.007 < float(p.std()) < 0.013 and abs(float(p.mean())) < 0.003


def test_mocap_settings_are_validated() -> None:
    assert load_hil_config().mocap.rate_hz == 120.0
    for bad, key in [
        ("hil.mocap.rate_hz=0", "rate_hz"),
        ('hil.mocap.up_axis="x"', "up_axis"),
        ('hil.mocap.transport="tcp"', "transport"),
        ("hil.mocap.data_port=1510", "data_port"),
        ('hil.mocap.rigid_body_name=""', "rigid_body_name"),
    ]:
        with pytest.raises(ConfigError, match=key):
            load_hil_config(overrides=[bad])


def test_natnet_faults_are_validated() -> None:
    with pytest.raises(FaultError, match="ms"):
        validate_fault(FaultSpec(kind="mocap_latency", code=5000), {1})
    with pytest.raises(FaultError, match="mm"):
        validate_fault(FaultSpec(kind="mocap_jump", code=20_000), {1})
    with pytest.raises(FaultError, match="duration"):
        validate_fault(FaultSpec(kind="mocap_dropout", probability=0.2), {1})


# --------------------------------------------------------------------------- the real client

CLIENT = """
import json, os, sys, threading, time
import motioncapture
host, port, interface, seconds = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
threading.Timer(seconds, lambda: os._exit(0)).start()
mc = motioncapture.connect("optitrack", {"hostname": host, "port_command": port, "interface_ip": interface})
print(json.dumps({"connected": True}), flush=True)
while True:
    mc.waitForNextFrame()
    bodies = {n: [list(map(float, b.position)), [b.rotation.w, b.rotation.x, b.rotation.y, b.rotation.z]]
              for n, b in mc.rigidBodies.items()}
    print(json.dumps({"t": time.monotonic(), "bodies": bodies}), flush=True)
"""


class Client:
    """The ``motioncapture`` optitrack client in a subprocess; its frames in :attr:`frames`."""

    def __init__(self, port: int, seconds: float, interface: str = "0.0.0.0") -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", CLIENT, "127.0.0.1", str(port), interface, str(seconds)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: queue.Queue[dict[str, Any]] = queue.Queue()
        self.frames: list[dict[str, Any]] = []
        self.connected = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if not line.startswith("{"):
                continue  # the library's own "Using unicast from server ..." line
            item = json.loads(line)
            if item.get("connected"):
                self.connected.set()
            else:
                self.lines.put(item)

    def collect(self, count: int) -> list[dict[str, Any]]:
        """The next ``count`` frames (fewer if the deadline passes first)."""
        got: list[dict[str, Any]] = []
        end = time.monotonic() + DEADLINE
        while len(got) < count and time.monotonic() < end:
            try:
                got.append(self.lines.get(timeout=0.1))
            except queue.Empty:
                continue
        self.frames += got
        return got

    def drain(self) -> list[dict[str, Any]]:
        got = []
        while True:
            try:
                got.append(self.lines.get_nowait())
            except queue.Empty:
                return got

    def close(self) -> None:
        self.proc.kill()
        self.proc.communicate()


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Rig:
    plant: Plant
    client: Client
    injector: FaultInjector


@pytest.fixture(params=["unicast", "multicast"])
def rig(robot: Robot, request: pytest.FixtureRequest) -> Iterator[Rig]:
    transport = request.param
    overrides = [
        'hil.plant.stand="always"',
        f"hil.mocap.data_port={_free_udp_port()}",
        f'hil.mocap.transport="{transport}"',
        'hil.mocap.rigid_body_name="archer-hil"',
    ]
    plant = Plant(robot, load_hil_config(overrides=overrides), port=0, imu_link="", mocap_command_port=0)
    plant.start()
    assert plant.natnet is not None and plant.natnet.server is not None, plant.natnet and plant.natnet.server_error
    client = Client(plant.natnet.server.command_port, 120.0, "127.0.0.1" if transport == "multicast" else "0.0.0.0")
    try:
        assert client.connected.wait(DEADLINE), client.proc.stderr and client.proc.stderr.read()
        yield Rig(plant, client, FaultInjector(plant, seed=1))
    finally:
        client.close()
        plant.stop()


def _expected_y_up(plant: Plant) -> tuple[np.ndarray, np.ndarray]:
    """The held torso's marker-set pivot and orientation in OptiTrack's Y-up world, written out:
    p_m = (x, z, −y) of p + R r, q_m = (√½, −√½, 0, 0) ⊗ q."""
    truth = plant.truth()
    w, x, y, z = truth.quat_wxyz / np.linalg.norm(truth.quat_wxyz)
    rot = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    p = truth.position + rot @ np.array([0.0, 0.0, 0.1016])
    a, b = SQRT_HALF, -SQRT_HALF
    q = np.array([a * w - b * x, a * x + b * w, a * y - b * z, a * z + b * y])
    return np.array([p[0], p[2], -p[1]]), q


def _pose(frame: dict[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
    body = frame["bodies"].get("archer-hil")
    return None if body is None else (np.array(body[0]), np.array(body[1]))


def test_motioncapture_reads_the_pose_at_the_rate(rig: Rig) -> None:
    stream = rig.plant.natnet
    assert stream is not None and stream.server is not None
    frames = rig.client.collect(10)
    assert len(frames) == 10
    p_expected, q_expected = _expected_y_up(rig.plant)
    for frame in frames:
        pose = _pose(frame)
        assert pose is not None, frame
        assert pose[0] == pytest.approx(p_expected, abs=1e-5)  # float32 on the wire, noise 0
        assert pose[1] == pytest.approx(q_expected, abs=1e-6)
    # Rate: frames are sampled on simulated time (120 per simulated second); the client reads at
    # most what was sent and, unless it was descheduled for long, most of it.
    rig.client.drain()
    sim0, samples0, sent0 = rig.plant.stats().sim_s, stream.samples, stream.server.frames_sent
    got = rig.client.collect(120)
    sim1, samples1, sent1 = rig.plant.stats().sim_s, stream.samples, stream.server.frames_sent
    got += rig.client.drain()
    assert abs((samples1 - samples0) - 120.0 * (sim1 - sim0)) <= 3
    assert sent1 - sent0 >= samples1 - samples0 - 3
    assert 0.5 * (sent1 - sent0) <= len(got) <= sent1 - sent0 + 3


def test_each_fault_changes_what_the_client_sees(rig: Rig) -> None:
    stream, plant, client, injector = rig.plant.natnet, rig.plant, rig.client, rig.injector
    assert stream is not None and stream.server is not None
    assert len(client.collect(5)) == 5
    p0, q0 = _expected_y_up(plant)

    def after_fault(spec: FaultSpec, count: int = 8) -> list[dict[str, Any]]:
        injector.apply(spec)
        time.sleep(0.1)  # frames in flight (sampled before the fault) arrive
        client.drain()
        return client.collect(count)

    jumped = after_fault(FaultSpec(kind="mocap_jump"))
    assert jumped and all(_pose(f) is not None for f in jumped)
    for frame in jumped:
        p, _ = _pose(frame)  # type: ignore[misc]
        assert p == pytest.approx(p0 + np.array([0.5, 0.0, 0.0]), abs=1e-5)
    injector.clear()

    flipped = after_fault(FaultSpec(kind="mocap_up_axis_flipped"))
    assert flipped
    for frame in flipped:
        p, q = _pose(frame)  # type: ignore[misc]
        assert p == pytest.approx((p0[0], -p0[2], p0[1]), abs=1e-5)  # Z up: (x, y, z) again
        assert abs(float(np.dot(q, q0))) == pytest.approx(SQRT_HALF, abs=1e-5)  # 90° from the Y-up pose
    injector.clear()

    occluded = after_fault(FaultSpec(kind="mocap_occlusion"))
    assert occluded and all(_pose(f) is None for f in occluded)  # frames arrive, the body is absent
    injector.clear()
    assert all(_pose(f) is not None for f in after_fault(FaultSpec(kind="clear")))

    dropped0, sent0 = stream.dropped, stream.server.frames_sent
    injector.apply(FaultSpec(kind="mocap_dropout", probability=0.5, duration=3.0))
    client.drain()
    got = client.collect(60)
    dropped, sent = stream.dropped - dropped0, stream.server.frames_sent - sent0
    got += client.drain()
    assert 0.25 < dropped / (dropped + sent) < 0.75
    assert len(got) <= sent + 3
    injector.clear()
    plant.mocap_dropout(0.0)

    stopped0 = stream.stopped
    injector.apply(FaultSpec(kind="mocap_stop"))
    time.sleep(0.1)
    client.drain()
    sent_at_stop = stream.server.frames_sent
    end = time.monotonic() + 1.0
    while stream.stopped - stopped0 < 30 and time.monotonic() < end + DEADLINE:
        time.sleep(0.05)
    assert stream.stopped - stopped0 >= 30
    assert stream.server.frames_sent == sent_at_stop and client.drain() == []
    injector.clear()
    assert len(client.collect(5)) == 5  # the stream resumes


def test_natnet_faults_need_the_stream(robot: Robot) -> None:
    plant = Plant(robot, load_hil_config(overrides=["hil.mocap.enabled=false"]), port=0, imu_link="")
    assert plant.natnet is None
    with pytest.raises(FaultError, match=r"hil\.mocap\.enabled"):
        FaultInjector(plant).apply(FaultSpec(kind="mocap_occlusion"))
    plant.server.close()
    plant.imu.close()


def test_command_port_in_use_leaves_the_plant_running(robot: Robot) -> None:
    taken = NatNetServer([RigidBodyDef("x", 1)], command_port=0).start()
    try:
        config = load_hil_config(overrides=['hil.plant.stand="always"'])
        plant = Plant(robot, config, port=0, imu_link="", mocap_command_port=taken.command_port)
        with plant:
            assert plant.natnet is not None and plant.natnet.server is None
            assert "cannot be bound" in plant.natnet.server_error
            end = time.monotonic() + DEADLINE
            while plant.natnet.samples < 5 and time.monotonic() < end:
                time.sleep(0.02)
            assert plant.natnet.samples >= 5
    finally:
        taken.close()


def test_server_answers_connect_and_modeldef_on_its_socket() -> None:
    server = NatNetServer([RigidBodyDef("rb", 2)], command_port=0, data_port=_free_udp_port()).start()
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(DEADLINE)
            s.sendto(struct.pack("<HH", NAT_CONNECT, 0), ("127.0.0.1", server.command_port))
            info = s.recv(1024)
            assert struct.unpack_from("<HH", info) == (NAT_SERVERINFO, 279) and info[264:266] == b"\x03\x01"
            s.sendto(struct.pack("<HH", NAT_REQUEST_MODELDEF, 0), ("127.0.0.1", server.command_port))
            assert s.recv(1024) == encode_model_def([RigidBodyDef("rb", 2)])
            assert encode_model_def([RigidBodyDef("rb", 2)])[:2] == struct.pack("<H", NAT_MODELDEF)
            s.sendto(struct.pack("<HH", 42, 0), ("127.0.0.1", server.command_port))
            assert struct.unpack_from("<H", s.recv(1024))[0] == 100
        assert server.clients == ("127.0.0.1",) and server.unrecognized == 1
    finally:
        server.close()
