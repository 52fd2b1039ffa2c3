"""One stack per robot id (deploy/stack_guard.py): a second lowlevel of a robot id refuses to start.

Real processes (``python -m deploy.cli lowlevel``, twin backend) and real Zenoh sessions on a private
loopback port, with the shipped config moved there (listen-or-connect, gossip): the first process
holds ``alive/lowlevel``, the second asks the mesh before declaring its own.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from support import ROOT, free_port, zenoh_config_on_port

from core import topics
from deploy.stack_guard import RobotIdInUseError, ensure_robot_id_free, live_processes
from deploy.zenoh_session import open_session

ROBOT_ID = "guarded"
STARTUP_S = 60.0  # bound on a process's start on the loaded machine (never asserted as a time)


def _lowlevel_argv(config: Path, robot_id: str, duration_s: float) -> list[str]:
    return [sys.executable, "-m", "deploy.cli", "lowlevel", "--backend", "twin", "--zenoh-config", str(config),
            "--robot", robot_id, "--duration", str(duration_s)]  # fmt: skip


@pytest.fixture
def first_lowlevel(tmp_path: Path) -> Iterator[Path]:
    """``archer lowlevel`` (twin) for ``ROBOT_ID`` running on a private port; yields the Zenoh config."""
    config = zenoh_config_on_port(tmp_path, free_port())
    log = tmp_path / "first.log"
    with log.open("w") as out:
        proc = subprocess.Popen(
            _lowlevel_argv(config, ROBOT_ID, 120.0),
            cwd=ROOT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        deadline = time.monotonic() + STARTUP_S
        while "lowlevel: backend twin" not in log.read_text():
            assert proc.poll() is None, log.read_text()
            assert time.monotonic() < deadline, log.read_text()
            time.sleep(0.05)
        yield config
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_a_second_lowlevel_of_the_same_robot_id_refuses_and_another_id_starts(first_lowlevel: Path) -> None:
    second = subprocess.run(
        _lowlevel_argv(first_lowlevel, ROBOT_ID, 2.0), cwd=ROOT, capture_output=True, text=True, timeout=STARTUP_S
    )
    assert second.returncode != 0, second.stdout + second.stderr
    assert "already has live processes on the mesh: lowlevel" in second.stderr, second.stderr
    assert "--robot ID" in second.stderr
    assert "lowlevel: backend" not in second.stdout  # it never ran
    other = subprocess.run(
        _lowlevel_argv(first_lowlevel, "other", 0.5), cwd=ROOT, capture_output=True, text=True, timeout=STARTUP_S
    )
    assert other.returncode == 0, other.stderr
    assert "lowlevel: backend twin, robot other" in other.stdout


def _seen(session: object, names: set[str]) -> None:
    """Wait until ``session`` sees the tokens ``names`` under ``ROBOT_ID`` (propagation, bounded)."""
    deadline = time.monotonic() + 10.0
    while not names <= live_processes(session, ROBOT_ID):
        assert time.monotonic() < deadline, f"tokens {names} never seen"
        time.sleep(0.02)


def test_watchers_never_conflict_and_a_replay_always_does() -> None:
    """In-process sessions: a dashboard's or recorder's token leaves the id free for a lowlevel;
    another service's blocks a service only; a replay's blocks a lowlevel too."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(endpoint=endpoint) as holder, open_session(endpoint=endpoint) as starter:
        liveliness = holder.liveliness()
        tokens = [liveliness.declare_token(topics.alive_key(ROBOT_ID, name)) for name in ("dashboard", "recorder")]
        tokens.append(liveliness.declare_token(topics.alive_key(ROBOT_ID, "service")))
        try:
            _seen(starter, {"dashboard", "recorder", "service"})
            ensure_robot_id_free(starter, ROBOT_ID, ("lowlevel",), recheck_s=0.0)
            with pytest.raises(RobotIdInUseError, match=r"archer service: robot id 'guarded' .*: service \("):
                ensure_robot_id_free(starter, ROBOT_ID, ("service",), recheck_s=0.0)
            tokens.append(liveliness.declare_token(topics.alive_key(ROBOT_ID, "replay")))
            _seen(starter, {"replay"})
            with pytest.raises(RobotIdInUseError, match=r"live processes on the mesh: replay \("):
                ensure_robot_id_free(starter, ROBOT_ID, ("lowlevel",), recheck_s=0.0)
            ensure_robot_id_free(starter, "elsewhere", ("lowlevel", "service"), recheck_s=0.0)
        finally:
            for token in tokens:
                token.undeclare()


def test_archer_up_refuses_before_starting_any_child(first_lowlevel: Path) -> None:
    argv = ["up", "--profile", "sim", "--zenoh-config", str(first_lowlevel), "--robot", ROBOT_ID]
    argv += ["--no-dashboard", "--no-record", "--duration", "5"]
    done = subprocess.run(
        [sys.executable, "-m", "deploy.cli", *argv], cwd=ROOT, capture_output=True, text=True, timeout=STARTUP_S
    )
    assert done.returncode != 0, done.stdout + done.stderr
    assert f"archer up: robot id {ROBOT_ID!r} already has live processes on the mesh: lowlevel" in done.stderr
    assert "service:" not in done.stdout and "lowlevel:" not in done.stdout  # no child ran
