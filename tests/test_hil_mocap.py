"""``archer up --profile hil`` with mocap over NatNet: every position sample through ``archer mocap``.

The real ``hil`` profile under the authenticated default mesh (deploy/credentials.py, a private
port in a temporary credentials directory), every fixed port of the profile moved to a private one
(socketcand, the VN-100 server, the NatNet command and data ports). The plant serves OptiTrack
NatNet and puts no ``mocap`` of its own (``hil.mocap.zenoh_topic = false``); the bridge
(``motioncapture``'s optitrack client) is the only ``mocap`` publisher, and the lowlevel's
``LowlevelStatus.mocap_samples`` counts the samples it accepted.

One stack, the mocap faults one after another through the hil's ``cmd/inject_fault`` with
``clear`` between: the tolerated ones first (the robot keeps RUNNING), then a stopped stream (FAULT
``mocap_lost``), then, with the robot faulted, the jump and the flipped up axis, whose samples the
bridge must not pass on (hil/faults.py's table, lowlevel/mocap_bridge.py's table).
"""

from __future__ import annotations

import itertools
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core import messages, topics
from core.params import Robot
from deploy import credentials
from deploy.zenoh_session import free_loopback_port, open_session
from hil.config import load_hil_config
from hil.plant import Plant
from lowlevel.backends.canopen_sensors import MocapWatch
from lowlevel.errors import LowlevelError
from lowlevel.mocap_source import MocapBuffer

ROOT = Path(__file__).resolve().parent.parent
ROBOT = "archer"
#: s of hopping whose every position sample is counted (the issue's 60 s, run once by hand: HOP_S env).
HOP_S = float(os.environ.get("ARCHER_TEST_HIL_MOCAP_HOP_S", "20"))


# --------------------------------------------------------------------------- the parts


@pytest.mark.parametrize("zenoh_topic", [True, False])
def test_the_plants_own_mocap_topic_is_a_switch(robot: Robot, zenoh_topic: bool) -> None:
    """``hil.mocap.zenoh_topic`` false: the sensor model's samples never reach ``on_mocap``, while the
    NatNet stream keeps sampling the pose (the bridge's path)."""
    got: list[float] = []
    config = load_hil_config(
        overrides=[
            f"hil.mocap.zenoh_topic={str(zenoh_topic).lower()}",
            "hil.mocap.command_port=0",
            'hil.plant.stand="always"',
        ]
    )
    plant = Plant(robot, config, port=0, imu_link="", on_mocap=lambda p, lat, t: got.append(t))
    with plant:
        assert plant.natnet is not None
        deadline = time.monotonic() + 30.0
        while plant.natnet.samples < 60:
            assert time.monotonic() < deadline, "the NatNet stream sampled nothing"
            time.sleep(0.01)
    assert (len(got) > 0) is zenoh_topic


def test_the_lowlevel_waits_for_a_first_mocap_sample_and_counts_what_it_accepts() -> None:
    faults: list[tuple[str, str]] = []
    steps: list[str] = []
    source = MocapBuffer()
    watch = MocapWatch(source, 0.25, lambda code, msg: faults.append((code, msg)))
    with pytest.raises(LowlevelError, match=r"no mocap sample within canopen.mocap.wait = 0.05 s.*archer mocap"):
        watch.wait_first(0.05, keep_alive=lambda: steps.append("beat"), wait_step=lambda: None)
    assert steps  # the master heartbeat kept going meanwhile
    watch.wait_first(0.0, keep_alive=lambda: None, wait_step=lambda: None)  # 0: no wait, no error
    source.push((0.0, 0.0, 0.6), 0.01)
    source.push((np.nan, 0.0, 0.6), 0.01)  # rejected: not counted
    watch.wait_first(5.0, keep_alive=lambda: None, wait_step=lambda: None)
    assert source.take() is None  # the sample seen while waiting predates robot time 0: discarded
    source.push((0.0, 0.0, 0.61), 0.01)
    watch.poll(0.1, t0=0.0, lockstep=True, enabled=False)
    assert watch.reading is not None and watch.samples == 2 and faults == []
    assert MocapWatch(None, 0.25, lambda c, m: None).samples == 0


# --------------------------------------------------------------------------- the hil profile


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Seen:
    """The stack's lowlevel and bridge statuses and the ``mocap`` samples, as they arrive."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.lowlevel: list[messages.LowlevelStatus] = []
        self.bridge: list[messages.MocapStatus] = []
        self.mocap: list[messages.Mocap] = []
        self.contacts: list[bool] = []
        self.mocap_arrivals: list[float] = []  # time.monotonic() of each ``mocap`` sample (for failure messages)

    def subscribe(self, session: Any) -> None:
        for topic, kind, out in (
            ("lowlevel_status", messages.LowlevelStatus, self.lowlevel),
            ("mocap_status", messages.MocapStatus, self.bridge),
            ("mocap", messages.Mocap, self.mocap),
        ):

            def on_sample(sample: Any, kind: type = kind, out: list[Any] = out) -> None:
                msg = messages.decode(sample.payload.to_bytes(), kind)
                with self.lock:
                    out.append(msg)
                    if kind is messages.Mocap:
                        self.mocap_arrivals.append(time.monotonic())

            session.declare_subscriber(topics.key(ROBOT, topic), on_sample)

        def on_state(sample: Any) -> None:
            contact = messages.decode(sample.payload.to_bytes(), messages.State).contact
            with self.lock:
                self.contacts.append(contact)

        session.declare_subscriber(topics.key(ROBOT, "state"), on_state)

    def last_lowlevel(self) -> messages.LowlevelStatus | None:
        with self.lock:
            return self.lowlevel[-1] if self.lowlevel else None

    def last_bridge(self) -> messages.MocapStatus | None:
        with self.lock:
            return self.bridge[-1] if self.bridge else None


class _Stack:
    def __init__(self, proc: subprocess.Popen[str], log: Path, session: Any, seen: _Seen) -> None:
        self.proc, self.log, self.session, self.seen = proc, log, session, seen

    def wait(self, condition: Callable[[], bool], what: str, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return
            if self.proc.poll() is not None:
                pytest.fail(f"archer up exited waiting for {what}:\n{self.log.read_text()[-4000:]}")
            time.sleep(0.05)
        pytest.fail(
            f"timed out waiting for {what}: lowlevel {self.seen.last_lowlevel()}, bridge {self.seen.last_bridge()}"
            f"\n{self.log.read_text()[-4000:]}"
        )

    def inject(self, kind: str, **fields: Any) -> None:
        request = messages.CommandRequest(fault=messages.FaultSpec(kind=kind, **fields), operator="test")
        replies = list(
            self.session.get(topics.cmd_key(ROBOT, "inject_fault"), payload=messages.encode(request), timeout=5.0)
        )
        assert replies and replies[0].ok is not None, f"no reply to inject_fault {kind}"
        reply = messages.decode(replies[0].ok.payload.to_bytes(), messages.CommandReply)
        assert reply.ok, reply

    def bridge_where(self, pred: Callable[[messages.MocapStatus], bool], what: str, timeout: float = 30.0) -> None:
        def holds() -> bool:
            status = self.seen.last_bridge()
            return status is not None and pred(status)

        self.wait(holds, what, timeout)

    def lowlevel_where(self, pred: Callable[[messages.LowlevelStatus], bool], what: str, timeout: float = 30.0) -> None:
        def holds() -> bool:
            status = self.seen.last_lowlevel()
            return status is not None and pred(status)

        self.wait(holds, what, timeout)


@pytest.fixture
def hil_stack(tmp_path: Path) -> Iterator[_Stack]:
    creds = credentials.ensure(tmp_path / "creds", port=free_loopback_port())
    env = {k: v for k, v in os.environ.items() if k != topics.ZENOH_CONFIG_ENV}
    env |= {credentials.CREDENTIALS_ENV: str(creds.directory), "PYTHONUNBUFFERED": "1"}
    bus, imu, command, data = free_loopback_port(), free_loopback_port(), _free_udp_port(), _free_udp_port()
    while data == command:
        data = _free_udp_port()
    sets = [
        f"hil.hil.bus.port={bus}",
        f"hil.hil.imu.port={imu}",
        f"hil.hil.mocap.command_port={command}",
        f"hil.hil.mocap.data_port={data}",
        f"lowlevel.canopen.bus.port={bus}",
        f'lowlevel.canopen.imu.path="socket://127.0.0.1:{imu}"',
        f'mocap.mocap.options={{port_command = "{command}"}}',
        "mocap.mocap.status_hz=20.0",
    ]
    log = tmp_path / "up.log"
    cmd = [sys.executable, "-m", "deploy.cli", "up", "--profile", "hil", "--duration", "600", "--no-dashboard",
           "--no-record", "--sessions-dir", str(tmp_path / "sessions")]  # fmt: skip
    cmd += [arg for kv in sets for arg in ("--set", kv)]
    with log.open("w") as out:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, text=True)
    try:
        seen = _Seen()
        with open_session(creds.config("operator")) as session:
            seen.subscribe(session)
            yield _Stack(proc, log, session, seen)
    finally:
        proc.send_signal(2)
        try:
            proc.wait(timeout=40)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def _counters(status: messages.MocapStatus | None) -> str:
    """A bridge status's counters, short (for failure messages)."""
    if status is None:
        return "no bridge status"
    return (
        f"bridge {status.state} frames {status.frames} published {status.published} dropped "
        f"{ {k: v for k, v in status.dropped.items() if v} } rate {status.rate_hz:.0f} Hz"
    )


def _assert_up(statuses: list[messages.LowlevelStatus], what: str) -> None:
    """The robot stayed up: no FAULT, never SAFE for its position (mocap), mostly RUNNING."""
    assert statuses, what
    bad = [(s.state, s.reason) for s in statuses if s.state not in ("RUNNING", "SAFE") or "position" in s.reason]
    assert not bad, f"{what}; first of {len(bad)} bad statuses: {bad[:3]}"
    running = sum(s.state == "RUNNING" for s in statuses)
    not_running = [(s.state, s.reason) for s in statuses if s.state != "RUNNING"]
    assert running > len(statuses) // 2, f"{what}; {len(not_running)} of {len(statuses)} not RUNNING: {not_running[:3]}"


def test_hil_profile_hops_on_natnet_mocap_and_each_mocap_fault_has_its_reaction(hil_stack: _Stack) -> None:
    stack, seen = hil_stack, hil_stack.seen
    stack.lowlevel_where(lambda s: s.state == "RUNNING" and s.mocap_samples > 0, "the robot RUNNING on mocap", 150.0)
    stack.bridge_where(lambda s: s.state == "streaming" and s.imu_check == "agrees", "the bridge streaming")
    # Every sample the lowlevel accepted so far was published by the bridge before this status of it.
    early = seen.last_bridge()
    assert early is not None and early.system == "optitrack" and early.rigid_body == "archer"

    # Hop: never a fault nor an invalid position (a late plan on the loaded machine may take it to SAFE and
    # back: auto-resume), on the bridge's samples only (no flag: checked against the IMU, not reacquired).
    with seen.lock:
        n_status, n_mocap, n_state = len(seen.lowlevel), len(seen.mocap), len(seen.contacts)
    hop_start = seen.last_lowlevel()
    assert hop_start is not None
    time.sleep(HOP_S)
    with seen.lock:
        hop = seen.lowlevel[n_status:]
        hop_mocap = seen.mocap[n_mocap:]
        contacts = seen.contacts[n_state:]
    _assert_up(hop, "hopping")
    touchdowns = sum(1 for a, b in itertools.pairwise(contacts) if b and not a)
    assert touchdowns >= 2, f"{touchdowns} touchdowns in {HOP_S:g} s: not hopping"
    assert hop[-1].mocap_samples - hop_start.mocap_samples >= 60 * HOP_S  # 120 Hz expected; nothing from the plant
    assert hop_mocap and all(m.flags == 0 for m in hop_mocap)
    assert [m.seq for m in hop_mocap] == list(range(hop_mocap[0].seq, hop_mocap[0].seq + len(hop_mocap)))

    # Tolerated: 20 % of the NatNet frames dropped, 50 ms more latency, a 50 ms occlusion (< mocap_timeout).
    for kind, fields in (
        ("mocap_dropout", {"probability": 0.2, "duration": 2.0}),
        ("mocap_latency", {"code": 50, "duration": 2.0}),
        ("mocap_occlusion", {"duration": 0.05}),
    ):
        before_bridge, before = seen.last_bridge(), seen.last_lowlevel()
        assert before_bridge is not None and before is not None
        with seen.lock:
            n_status, n_arrivals = len(seen.lowlevel), len(seen.mocap_arrivals)
        t_inject = time.monotonic()
        stack.inject(kind, **fields)
        time.sleep(2.5)
        stack.inject("clear")
        with seen.lock:
            during = seen.lowlevel[n_status:]
            arrivals = seen.mocap_arrivals[n_arrivals:]
        gaps = [(round(a - t_inject, 3), round(b - a, 3)) for a, b in itertools.pairwise(arrivals) if b - a > 0.04]
        _assert_up(during, f"{kind}; mocap gaps (s after the injection, s) {gaps}; {_counters(before_bridge)} -> "
                           f"{_counters(seen.last_bridge())}")  # fmt: skip
        after = seen.last_bridge()
        assert after is not None and after.published > before_bridge.published + 120, kind  # still streaming
        if kind == "mocap_occlusion":
            assert after.dropped["occluded"] > before_bridge.dropped["occluded"]
        else:
            assert after.dropped["occluded"] == before_bridge.dropped["occluded"], kind
        assert during[-1].mocap_samples > before.mocap_samples, kind

    # The stream stops: the bridge says stalled, the armed robot faults mocap_lost (cleanly: drives off).
    stack.inject("mocap_stop")
    stack.bridge_where(lambda s: s.state == "stalled" and s.dropped["stall"] >= 1, "the bridge stalled")
    stack.lowlevel_where(lambda s: s.state == "FAULT", "FAULT after the stream stopped")
    faulted = seen.last_lowlevel()
    assert faulted is not None and any(f.code == "mocap_lost" for f in faulted.faults), faulted.faults
    stack.wait(lambda: (s := seen.last_lowlevel()) is not None and s.drives and all(
        d.state != "OPERATION ENABLED" for d in s.drives), "drives off after the fault")  # fmt: skip
    # Nothing moves now: every sample the lowlevel ever accepted is one the bridge published, and
    # all the bridge published since `early` reached it (the only `mocap` publisher).
    time.sleep(1.0)
    end_bridge, end = seen.last_bridge(), seen.last_lowlevel()
    assert end_bridge is not None and end is not None
    assert end_bridge.published - early.published <= end.mocap_samples <= end_bridge.published, (
        early.published,
        end.mocap_samples,
        end_bridge.published,
    )
    print(
        f"hil mocap: hop {HOP_S:g} s, bridge published {end_bridge.published} (frames {end_bridge.frames}, "
        f"dropped {end_bridge.dropped}), lowlevel accepted {end.mocap_samples}, bridge at first RUNNING "
        f"{early.published}; latency p50 {end_bridge.latency_ms_p50:.2f} ms p99 {end_bridge.latency_ms_p99:.2f} ms"
    )

    # A 0.5 m jump: held and dropped (then reacquired after jump_reacquire_s), none of it reaching the lowlevel.
    stack.inject("clear")
    stack.bridge_where(lambda s: s.state == "streaming", "streaming again")
    jump_before = seen.last_bridge()
    assert jump_before is not None
    stack.inject("mocap_jump", code=500)
    stack.bridge_where(lambda s: s.dropped["jump"] >= jump_before.dropped["jump"] + 10, "jump drops")
    stack.bridge_where(lambda s: s.flagged["reacquired"] > jump_before.flagged["reacquired"], "the jump reacquired")

    # A flipped up axis: the orientation disagrees with the IMU, every sample dropped, the lowlevel gets none.
    stack.inject("clear")
    stack.bridge_where(lambda s: s.state == "streaming" and s.dropped["jump"] > 0, "streaming after the jump")
    flip_before = seen.last_bridge()
    assert flip_before is not None
    stack.inject("mocap_up_axis_flipped")
    stack.bridge_where(lambda s: s.imu_check == "disagrees", "orientation disagrees")
    stack.bridge_where(lambda s: s.dropped["orientation"] >= flip_before.dropped["orientation"] + 20, "drops")
    held = seen.last_lowlevel()
    published = seen.last_bridge()
    assert held is not None and published is not None
    stack.bridge_where(lambda s: s.dropped["orientation"] >= published.dropped["orientation"] + 60, "more drops")
    assert seen.last_bridge().published == published.published  # type: ignore[union-attr]
    stack.inject("clear")
