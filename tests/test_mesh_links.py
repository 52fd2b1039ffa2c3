"""The one-machine mesh links every pair of processes, also when they start together.

Zenoh peers do not forward between two other peers, and the ACL judges every sample by the
role of the link it came on (deploy/acl.py), so each pair of archer processes needs its own
link, made by gossip. With both ends of a pair dialling at once (Zenoh's default ``always``)
the two opens could close each other and leave that pair unlinked for good: on a loaded
machine the lowlevel once never received the mocap bridge's samples (3546 published). The
shipped configs let only the greater Zenoh id dial. These tests open the real role configs
(mutual TLS, user/password, the ACL) the way ``archer up`` starts its children: a hub, then
five processes at once.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack

import pytest
import zenoh

from core import topics
from deploy import credentials
from deploy.zenoh_session import free_loopback_port, open_session

#: The processes that start together after the hub (the monitor: `archer up`'s own session).
ROLES = ("robot", "service", "mocap", "hil", "operator")
#: How long a pair may take to link on a loaded machine (a link forms in ~0.5 s when idle).
LINK_TIMEOUT_S = 30.0


@pytest.fixture(scope="module")
def creds(tmp_path_factory: pytest.TempPathFactory) -> credentials.Credentials:
    return credentials.ensure(tmp_path_factory.mktemp("mesh") / "creds", port=free_loopback_port())


def test_the_shipped_configs_let_one_side_of_a_pair_dial(creds: credentials.Credentials) -> None:
    for role in (*ROLES, "monitor"):
        gossip = json.loads(creds.config(role).read_text())["scouting"]["gossip"]
        assert gossip["enabled"] is True and gossip["multihop"] is False
        assert gossip["autoconnect_strategy"] == {"peer": {"to_router": "always", "to_peer": "greater-zid"}}


def _opened_together(creds: credentials.Credentials, stack: ExitStack) -> dict[str, zenoh.Session]:
    """The hub (monitor) first, then every role of :data:`ROLES` opened at the same time."""
    sessions = {"monitor": stack.enter_context(open_session(creds.config("monitor")))}
    errors: list[BaseException] = []

    def open_role(role: str) -> None:
        try:
            sessions[role] = open_session(creds.config(role))
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=open_role, args=(role,)) for role in ROLES]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60.0)
    for role in ROLES:
        if role in sessions:
            stack.callback(sessions[role].close)
    assert not errors, errors
    assert set(sessions) == {"monitor", *ROLES}
    return sessions


def _links(sessions: dict[str, zenoh.Session]) -> dict[str, set[str]]:
    """Role → the roles it has a direct link to (by Zenoh id)."""
    by_zid = {str(s.info.zid()): role for role, s in sessions.items()}
    return {role: {by_zid.get(str(z), str(z)) for z in s.info.peers_zid()} for role, s in sessions.items()}


def _wait_full_mesh(sessions: dict[str, zenoh.Session]) -> None:
    everyone = set(sessions)
    deadline = time.monotonic() + LINK_TIMEOUT_S
    while time.monotonic() < deadline:
        links = _links(sessions)
        if all(links[role] == everyone - {role} for role in everyone):
            return
        time.sleep(0.1)
    missing = {role: sorted(everyone - {role} - linked) for role, linked in _links(sessions).items()}
    pytest.fail(f"no full mesh after {LINK_TIMEOUT_S:g} s; missing links: {missing}")


@pytest.mark.parametrize("round_", range(3))
def test_processes_started_together_link_every_pair(creds: credentials.Credentials, round_: int) -> None:
    with ExitStack() as stack:
        _wait_full_mesh(_opened_together(creds, stack))


def test_the_lowlevel_hears_the_mocap_bridge_started_beside_it(creds: credentials.Credentials) -> None:
    """The pair of the CI failure: two non-hub processes, samples only on their own link."""
    with ExitStack() as stack:
        sessions = _opened_together(creds, stack)
        _wait_full_mesh(sessions)
        got: list[bytes] = []
        sessions["robot"].declare_subscriber(topics.key("archer", "mocap"), lambda s: got.append(s.payload.to_bytes()))
        publisher = sessions["mocap"].declare_publisher(topics.key("archer", "mocap"))
        deadline = time.monotonic() + LINK_TIMEOUT_S
        sent = 0
        while len(got) < 10 and time.monotonic() < deadline:
            publisher.put(b"%d" % sent)
            sent += 1
            time.sleep(0.01)
        assert len(got) >= 10, f"the robot got {len(got)} of {sent} mocap samples"


@pytest.fixture(autouse=True)
def _no_zenoh_config_env(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.delenv(topics.ZENOH_CONFIG_ENV, raising=False)
    yield
