"""Two hosts in two network namespaces: lowlevel on the "robot", service on the "desktop".

The namespaces are joined by a veth pair with addresses in a private /30
(:data:`ROBOT_ADDRESS` / :data:`DESKTOP_ADDRESS`); nothing else is reachable from
either. A deployment bundle (:mod:`deploy.certs`: CA, certificates, passwords, the
ACL of :mod:`deploy.acl`) configures Zenoh: the robot listens on
``tls/ROBOT_ADDRESS:7447`` with mutual TLS, user/password and access control; the
desktop processes connect with their role's certificate and password.

It shows that:
- a peer with a wrong password gets nothing (no state, no tokens, no command reply);
- an authenticated but unauthorized peer (role ``monitor``) reads telemetry but its
  ``cmd/arm`` finds no queryable (no reply) and its ``plan`` samples, valid or not,
  are never delivered (the supervisor stays ARMED, ``decode_errors`` stays 0);
- the operator's ``cmd/arm`` is answered and executed;
- the service's plans cross the link: the robot reaches RUNNING, and ``archer status``
  on the desktop sees both processes, states and plans.

Processes run as ``ip netns exec NS python -m deploy.cli ...``; the probes (small Zenoh
clients) are this module run as ``python -m tests.test_multihost probe ...``. Needs
root and ``ip netns``; skipped with the reason otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
ROBOT_ID = "mh"
#: The private /30 of the veth pair.
ROBOT_ADDRESS = "10.213.77.1"
DESKTOP_ADDRESS = "10.213.77.2"
PREFIX = 30
#: Two shared cores next to other jobs: the plan deadlines (30 ms) and the service's state
#: timeout (100 ms) are widened so RUNNING is reachable under load (see tests/test_status.py).
SERVICE_SETS = ["--set", "deadline_s=0.1", "--set", "service.state.timeout_s=0.5"]
LOWLEVEL_SETS = ["--set", "lowlevel.plan_deadline=0.1"]


# --------------------------------------------------------------------------- the probe (runs in a namespace)


def probe(argv: Sequence[str]) -> dict[str, Any]:
    """A Zenoh client for ``--seconds``: counts what it receives, optionally arms / publishes plans."""
    import zenoh

    from core import messages, topics
    from deploy.zenoh_session import open_session

    p = argparse.ArgumentParser(prog="probe")
    p.add_argument("--config", required=True)
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--arm", action="store_true", help="query cmd/arm once a state was seen (or at the end)")
    p.add_argument("--plans", action="store_true", help="publish valid plans at the robot's current time")
    p.add_argument("--garbage", action="store_true", help="publish garbage on plan")
    p.add_argument("--until", default=None, help="stop early once lowlevel/status has shown this state")
    p.add_argument("--min-plans", type=int, default=0, help="with --until: also wait for this many plans")
    args = p.parse_args(argv)
    seen: dict[str, Any] = {"states": 0, "plans": 0, "statuses": [], "alive": [], "arm_replies": [], "touchdowns": 0}
    last_state: list[messages.State] = []

    def on_state(sample: zenoh.Sample) -> None:
        seen["states"] += 1
        state = messages.decode(sample.payload.to_bytes(), messages.State)
        if state.contact and last_state and not last_state[0].contact:
            seen["touchdowns"] += 1
        last_state[:] = [state]

    def on_plan(sample: zenoh.Sample) -> None:
        seen["plans"] += 1

    def on_status(sample: zenoh.Sample) -> None:
        status = messages.decode(sample.payload.to_bytes(), messages.LowlevelStatus)
        entry = [status.state, status.reason, status.decode_errors]
        if not seen["statuses"] or seen["statuses"][-1] != entry:
            seen["statuses"].append(entry)

    def on_alive(sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT and name not in seen["alive"]:
            seen["alive"].append(name)

    with open_session(args.config) as session:
        entities: list[Any] = [
            session.declare_subscriber(topics.key(ROBOT_ID, "state"), on_state),
            session.declare_subscriber(topics.key(ROBOT_ID, "plan"), on_plan),
            session.declare_subscriber(topics.key(ROBOT_ID, "lowlevel_status"), on_status),
            session.liveliness().declare_subscriber(topics.alive_keyexpr(ROBOT_ID), on_alive, history=True),
        ]
        plan_pub = session.declare_publisher(
            topics.key(ROBOT_ID, "plan"), congestion_control=zenoh.CongestionControl.BLOCK
        )
        start = time.monotonic()
        armed_asked = False
        seq = 0
        while time.monotonic() - start < args.seconds:
            time.sleep(0.05)
            if args.until and any(s[0] == args.until for s in seen["statuses"]) and seen["plans"] >= args.min_plans:
                break
            have_state = bool(last_state)
            late = time.monotonic() - start > args.seconds / 2
            if args.arm and not armed_asked and (have_state or late):
                armed_asked = True
                payload = messages.encode(messages.CommandRequest(operator="probe", reason="multihost test"))
                for reply in session.get(topics.cmd_key(ROBOT_ID, "arm"), payload=payload, timeout=2.0):
                    if reply.ok is not None:
                        r = messages.decode(reply.ok.payload.to_bytes(), messages.CommandReply)
                        seen["arm_replies"].append({"ok": r.ok, "state": r.state, "error": r.error})
                    else:
                        seen["arm_replies"].append({"ok": False, "state": "", "error": "zenoh error reply"})
            if args.garbage:
                plan_pub.put(b'{"garbage": NaN')
            if args.plans and last_state:
                t = last_state[0].t
                n = 10
                zeros = tuple((0.0, 0.0, 0.0) for _ in range(n + 1))
                seq += 1
                plan = messages.Plan(
                    seq=seq,
                    t=t,
                    state_seq=last_state[0].seq,
                    times=tuple(t + 0.01 * k for k in range(n + 1)),
                    modes=tuple("flight" for _ in range(n + 1)),
                    positions=tuple((0.0, 0.0, 0.55) for _ in range(n + 1)),
                    quats_wxyz=tuple((1.0, 0.0, 0.0, 0.0) for _ in range(n + 1)),
                    velocities=zeros,
                    angular_velocities_body=zeros,
                    inputs=zeros[:n],
                    status="solved",
                    deadline=t + 0.5,
                )
                plan_pub.put(messages.encode(plan))
        time.sleep(0.3)  # let the last statuses in
        for entity in (*entities, plan_pub):
            entity.undeclare()
    return seen


# --------------------------------------------------------------------------- the namespaces


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


@dataclass
class Hosts:
    robot: str
    desktop: str
    tmp: Path
    procs: list[tuple[subprocess.Popen[bytes], IO[bytes]]]

    def start(self, ns: str, name: str, argv: Sequence[str]) -> subprocess.Popen[bytes]:
        log = (self.tmp / f"{name}.log").open("wb")
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
        proc = subprocess.Popen(
            ["ip", "netns", "exec", ns, sys.executable, *argv],
            cwd=ROOT,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
        self.procs.append((proc, log))
        return proc

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def probe(self, config: Path, *args: str, seconds: float = 3.0) -> dict[str, Any]:
        argv = ["ip", "netns", "exec", self.desktop, sys.executable, "-m", "tests.test_multihost", "probe"]
        argv += ["--config", str(config), "--seconds", str(seconds), *args]
        done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=seconds + 60)
        assert done.returncode == 0, done.stderr[-3000:]
        result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
        return result


def _namespaces_or_skip(robot: str, desktop: str) -> None:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and the ip command to create network namespaces")
    done = subprocess.run(["ip", "netns", "add", robot], capture_output=True, text=True, timeout=10)
    if done.returncode != 0:
        pytest.skip(f"cannot create a network namespace (ip netns add: {done.stderr.strip()})")
    _ip("netns", "add", desktop)


@pytest.fixture
def hosts(tmp_path: Path) -> Iterator[Hosts]:
    tag = str(os.getpid() % 100000)
    robot, desktop = f"archer-r{tag}", f"archer-d{tag}"
    _namespaces_or_skip(robot, desktop)
    h = Hosts(robot=robot, desktop=desktop, tmp=tmp_path, procs=[])
    try:
        veth_r, veth_d = f"arr{tag}", f"ard{tag}"
        _ip("link", "add", veth_r, "type", "veth", "peer", "name", veth_d)
        _ip("link", "set", veth_r, "netns", robot)
        _ip("link", "set", veth_d, "netns", desktop)
        for ns, dev, address in ((robot, veth_r, ROBOT_ADDRESS), (desktop, veth_d, DESKTOP_ADDRESS)):
            _ip("-n", ns, "addr", "add", f"{address}/{PREFIX}", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield h
    finally:
        for proc, log in reversed(h.procs):
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait(timeout=10)
            log.close()
        for ns in (robot, desktop):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)


def _wait_for_log(h: Hosts, name: str, text: str, proc: subprocess.Popen[bytes], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while text not in h.log(name):
        assert proc.poll() is None, f"{name} exited ({proc.returncode}):\n{h.log(name)[-3000:]}"
        assert time.monotonic() < deadline, f"{name}: no {text!r} within {timeout:g} s:\n{h.log(name)[-3000:]}"
        time.sleep(0.1)


def test_robot_and_desktop_over_tls_with_auth_and_acl(hosts: Hosts) -> None:
    from deploy.certs import make_bundle

    bundle = make_bundle(hosts.tmp / "bundle", ROBOT_ADDRESS)
    configs = bundle.role_configs
    wrong = bundle.write_role_config("operator", hosts.tmp / "wrong-password.json5", password="not-the-password")
    common = ["--robot", ROBOT_ID]
    robot_cfg = str(bundle.robot_config)

    lowlevel = hosts.start(
        hosts.robot,
        "lowlevel",
        [
            "-m",
            "deploy.cli",
            "lowlevel",
            "--backend",
            "twin",
            "--auto-resume",
            *LOWLEVEL_SETS,
            *common,
            "--zenoh-config",
            robot_cfg,
        ],
    )
    _wait_for_log(hosts, "lowlevel", "lowlevel: backend twin", lowlevel, timeout=60.0)

    # 1. Wrong password: the TLS link is refused at authentication; nothing arrives, nothing answers.
    bad = hosts.probe(wrong, "--arm", seconds=3.0)
    assert bad["states"] == 0 and bad["statuses"] == [] and bad["alive"] == []
    assert bad["arm_replies"] == []

    # 2. Authenticated but not authorized for plan or cmd/*: reads telemetry, nothing else.
    monitor = hosts.probe(configs["monitor"], "--arm", "--garbage", seconds=3.0)
    assert monitor["states"] > 0, "the monitor role may read state"
    assert "lowlevel" in monitor["alive"]
    assert monitor["arm_replies"] == [], "cmd/arm must find no queryable for the monitor role"
    assert {s[0] for s in monitor["statuses"]} == {"IDLE"}
    assert all(s[2] == 0 for s in monitor["statuses"]), "garbage plans reached the lowlevel"

    # 3. The operator arms.
    operator = hosts.probe(configs["operator"], "--arm", "--until", "ARMED", seconds=10.0)
    assert operator["arm_replies"] == [{"ok": True, "state": "ARMED", "error": ""}]
    assert "ARMED" in {s[0] for s in operator["statuses"]}

    # 4. Valid plans from the monitor are not delivered either: the robot stays ARMED.
    monitor = hosts.probe(configs["monitor"], "--plans", "--garbage", seconds=3.0)
    assert monitor["states"] > 0
    assert {s[0] for s in monitor["statuses"]} == {"ARMED"}
    assert all(s[2] == 0 for s in monitor["statuses"])

    # 5. The service's plans cross the link: RUNNING.
    service = hosts.start(
        hosts.desktop,
        "service",
        [
            "-m",
            "deploy.cli",
            "service",
            "--limits",
            "sim",
            *SERVICE_SETS,
            "--zenoh-config",
            str(configs["service"]),
            *common,
        ],
    )
    _wait_for_log(hosts, "service", "service: MPC", service, timeout=60.0)
    running = hosts.probe(configs["monitor"], "--until", "RUNNING", "--min-plans", "5", seconds=90.0)
    assert service.poll() is None, hosts.log("service")[-3000:]
    assert "RUNNING" in {s[0] for s in running["statuses"]}, (running["statuses"], hosts.log("service")[-2000:])
    assert running["states"] > 0 and running["plans"] >= 5, running
    assert {"service", "lowlevel"} <= set(running["alive"])
    # ... and the robot hops under them: touchdowns in the robot's state, seen on the desktop, no fault.
    hopping = hosts.probe(configs["monitor"], seconds=4.0)
    assert hopping["touchdowns"] >= 3, hopping
    assert "FAULT" not in {s[0] for s in hopping["statuses"]}, hopping["statuses"]

    # 6. archer status on the desktop (monitor role) sees the whole stack across the hosts.
    status_cmd = ["-m", "deploy.cli", "status", "--json", *common, "--zenoh-config", str(configs["monitor"])]
    status = subprocess.run(
        ["ip", "netns", "exec", hosts.desktop, sys.executable, *status_cmd],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert status.returncode == 0, status.stderr
    report = json.loads(status.stdout)
    assert {"lowlevel", "service"} <= set(report["alive"])
    assert report["rates_hz"]["state"] and report["rates_hz"]["plan"]
    assert report["state_to_plan_ms"]["n"] > 0
    assert report["decode_errors"].get("lowlevel") == 0
    latency, rates = report["state_to_plan_ms"], report["rates_hz"]
    print(
        f"multihost state→plan ms p50 {latency['p50']:.2f} p99 {latency['p99']:.2f}, "
        f"state {rates['state']:.0f} Hz, plan {rates['plan']:.0f} Hz"
    )


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "probe":
        sys.stdout.write(json.dumps(probe(sys.argv[2:])) + "\n")
        sys.exit(0)
    sys.exit(f"usage: python -m tests.test_multihost probe --config FILE [options]; got {sys.argv[1:]}")
