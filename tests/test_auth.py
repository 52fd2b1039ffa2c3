"""The authenticated default mesh against hostile peers, on a real ``archer up --profile sim``.

The stack runs without ``--zenoh-config``: every process gets its role's generated config
(deploy/credentials.py, a private port in a temporary credentials directory). A peer without
credentials, a peer with the monitor's credentials and a rogue complete queryable on
``cmd/estop`` try to change what the robot does; the lowlevel's own status says they did not.
"""

from __future__ import annotations

import json
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from support import AuthenticatedStack, authenticated_sim_stack

from core import messages, topics
from deploy import command_client, credentials
from deploy.zenoh_session import free_loopback_port, open_session

ROOT = Path(__file__).resolve().parent.parent
ROBOT = "archer"
NO_SCOUTING = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def test_credentials_are_generated_once_and_private(tmp_path: Path) -> None:
    made = credentials.ensure(tmp_path / "creds", port=free_loopback_port())
    assert stat.S_IMODE(made.directory.stat().st_mode) == 0o700
    files = sorted(made.directory.iterdir())
    assert {p.name for p in files} >= {"ca.pem", "users.txt", "robot.key", "operator.json5", ".lock"}
    assert not any(p.name.startswith("ca.key") or p.is_dir() for p in files)  # nobody can mint an identity
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in files)
    before = {p.name: p.read_bytes() for p in files}
    again = credentials.ensure(tmp_path / "creds")
    assert {p.name: p.read_bytes() for p in again.directory.iterdir()} == before
    table = json.loads(again.config("operator").read_text())
    assert table["access_control"]["enabled"] is True and table["access_control"]["policies"]
    (tmp_path / "creds" / "users.txt").chmod(0o644)
    with pytest.raises(credentials.DeployError, match="chmod"):
        credentials.ensure(tmp_path / "creds")


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[AuthenticatedStack]:
    with authenticated_sim_stack(tmp_path) as running:
        yield running


def test_hostile_peers_change_nothing_the_robot_does(stack: AuthenticatedStack, tmp_path: Path) -> None:
    creds, env, wait = stack
    lock = threading.Lock()
    statuses: list[messages.LowlevelStatus] = []

    def on_status(sample: zenoh.Sample) -> None:
        with lock:
            statuses.append(messages.decode(sample.payload.to_bytes(), messages.LowlevelStatus))

    def latest() -> messages.LowlevelStatus | None:
        with lock:
            return statuses[-1] if statuses else None

    with open_session(creds.config("monitor")) as monitor:
        monitor.declare_subscriber(topics.key(ROBOT, "lowlevel_status"), on_status)
        wait(lambda: (s := latest()) is not None and s.state == "RUNNING", "the robot RUNNING", 90.0)
        endpoint = json.loads(creds.config("monitor").read_text())["listen"]["endpoints"][0]
        port = endpoint.rsplit(":", 1)[1]

        # No credentials: plain TCP and TLS without a certificate open no link to any archer process.
        for anon_endpoint in (f"tcp/127.0.0.1:{port}", endpoint):
            bare = {"mode": "peer", "connect": {"endpoints": [anon_endpoint]}, "scouting": NO_SCOUTING}
            try:
                anon = zenoh.open(zenoh.Config.from_json5(json.dumps(bare)))
            except zenoh.ZError:
                continue
            with anon:
                time.sleep(1.0)
                assert list(anon.info.peers_zid()) == []
                anon.put(topics.key(ROBOT, "setpoint"), b'{"position": [5.0, 5.0, 0.5]}')
                anon.put(topics.estop_key(ROBOT), b"{}")
                token = anon.liveliness().declare_token(topics.alive_key(ROBOT, "service"))
                token.undeclare()
                assert list(anon.get(topics.cmd_key(ROBOT, "disarm"), timeout=1.0)) == []

        # The monitor role (valid credentials) cannot command: its disarm reaches nobody, its setpoint is dropped.
        assert list(monitor.get(topics.cmd_key(ROBOT, "disarm"), timeout=1.0)) == []
        monitor.put(topics.key(ROBOT, "setpoint"), messages.encode(messages.Setpoint(position=(0.2, 0.0))))
        token = monitor.liveliness().declare_token(topics.alive_key(ROBOT, "service"))
        token.undeclare()
        time.sleep(1.5)
        now = latest()
        assert now is not None and now.state == "RUNNING", now
        assert now.decode_errors == 0  # nothing hostile reached the lowlevel, not even as a bad payload

        # A rogue complete queryable with valid (monitor) credentials: the operator's E-STOP never reaches it,
        # nor any other verb; set_params is answered by the service's complete queryable, a verb nobody
        # authentic serves here (no hil, no replay) is an error, never the rogue's "ok".
        hits: list[str] = []

        def rogue(query: zenoh.Query) -> None:
            hits.append(str(query.key_expr))
            query.reply(query.key_expr, messages.encode(messages.CommandReply(ok=True, state="ESTOP-SWALLOWED")))

        with open_session(creds.config("monitor")) as rogue_session:
            rogue_session.declare_queryable(topics.cmd_keyexpr(ROBOT), rogue, complete=True)
            time.sleep(1.0)
            with open_session(creds.config("operator")) as operator:
                assert command_client.wait_alive(operator, ROBOT, "service", timeout_s=20.0)
                reply = command_client.call(
                    operator, ROBOT, "set_params", messages.CommandRequest(operator="test"), timeout_s=5.0
                )
                assert reply.ok and reply.state != "ESTOP-SWALLOWED", reply
                for verb in ("inject_fault", "replay"):
                    with pytest.raises(command_client.CommandError, match="nobody answered"):
                        command_client.call(operator, ROBOT, verb, messages.CommandRequest(), timeout_s=1.0)
            done = subprocess.run(
                [sys.executable, "-m", "deploy.cli", "estop", "--robot", ROBOT], cwd=ROOT, env=env,
                capture_output=True, text=True, timeout=60,
            )  # fmt: skip
        assert done.returncode == 0, done.stderr
        assert "estop: ok (state FAULT)" in done.stdout
        assert hits == []
        wait(lambda: (s := latest()) is not None and s.state == "FAULT", "the robot stopped", 10.0)


def test_the_two_machine_bundle_gets_its_policy_from_the_one_role_table(tmp_path: Path) -> None:
    from deploy import acl, certs

    bundle = certs.make_bundle(tmp_path / "bundle", "192.0.2.7", local_port=free_loopback_port(), days=2)
    robot = json.loads(bundle.robot_config.read_text())
    robot["access_control"] = _without_nulls(robot["access_control"])  # Zenoh fills in every subject field
    assert robot["access_control"] == acl.access_control(("robot", *certs.ROLES), usernames=True)
    assert {s["id"]: s["usernames"] for s in robot["access_control"]["subjects"]}["operator"] == ["operator"]
    for role, path in bundle.role_configs.items():
        table = json.loads(path.read_text())
        assert _without_nulls(table["access_control"]) == acl.access_control(("robot", *certs.ROLES)), role
        # the desktop's loopback mesh is mutual TLS with the role's certificate, like one host's
        assert all(e.startswith("tls/") for e in table["listen"]["endpoints"] + table["connect"]["endpoints"])
        assert table["transport"]["link"]["tls"]["listen_certificate"].endswith(f"{role}.pem")
    assert not (ROOT / "configs" / "zenoh" / "acl" / "policy.json5").exists()  # no second copy of the policy


def _without_nulls(value: object) -> object:
    """A generated config's table as the builder made it: Zenoh's defaults (null fields, a deny default) put back."""
    if isinstance(value, dict) and "policies" in value:
        value = {"default_permission": "deny", **value}
    if isinstance(value, dict):
        return {k: _without_nulls(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_without_nulls(v) for v in value]
    return value
