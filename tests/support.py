"""Helpers shared by the tests (not fixtures): free loopback ports, Zenoh configs, the browser."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core import messages, topics
from deploy.zenoh_session import free_loopback_port

ROOT = Path(__file__).resolve().parent.parent
#: Set to 1 to let the browser tests refresh the README's screenshots in docs/ (otherwise they
#: write them to the temporary directory, and ``make test`` leaves the tree as it found it).
UPDATE_SCREENSHOTS_ENV = "ARCHER_UPDATE_SCREENSHOTS"


def screenshot_path(name: str) -> Path:
    """Where a browser test saves its screenshot ``name``: ``docs/name`` when
    ``ARCHER_UPDATE_SCREENSHOTS=1``, else ``<tmp>/archer-screenshots/name``; the folder exists."""
    if os.environ.get(UPDATE_SCREENSHOTS_ENV) == "1":
        folder = ROOT / "docs"
    else:
        folder = Path(os.environ.get("TMPDIR", "/tmp")) / "archer-screenshots"
    folder.mkdir(parents=True, exist_ok=True)
    return folder / name


#: Debian's chromium (installed by .ci/run); browser tests skip without it.
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def documented_bench_keys(target: str) -> tuple[set[str], set[str]]:
    """(keys always emitted, optional keys) of ``target``'s section of docs/benchmarks.md, with the
    keys every target gets from ``archer bench`` itself (``cpus``, ``idle``)."""
    text = (ROOT / "docs" / "benchmarks.md").read_text(encoding="utf-8")
    common = re.search(r"added by `archer bench` itself:\n\n(.*?)\n\n", text, re.S)
    section = re.search(rf"### `{target}`.*?\n\n(\|.*?)(?:\n\n|\Z)", text, re.S)
    assert common and section, target
    rows = re.findall(r"^\| `([^`]+)` \| (.*) \|$", common.group(1) + "\n" + section.group(1), re.M)
    always = {k for k, meaning in rows if not meaning.startswith("(only with")}
    return always, {k for k, _ in rows} - always


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now (see :func:`deploy.zenoh_session.free_loopback_port`)."""
    return free_loopback_port()


def zenoh_config_on_port(tmp_path: Path, port: int) -> Path:
    """The shipped loopback config (configs/zenoh/local.json5) moved to a private port, on plain TCP
    without credentials (the template's TLS endpoints need the generated certificates)."""
    text = (ROOT / "configs" / "zenoh" / "local.json5").read_text()
    path = tmp_path / "zenoh.json5"
    path.write_text(re.sub(r"tls/127\.0\.0\.1:7447", f"tcp/127.0.0.1:{port}", text))
    return path


def niced_chromium(tmp_path: Path) -> Path:
    """A launcher running Chromium below the stack's CPU priority.

    Software WebGL takes whatever CPU it gets, and the robot must keep hopping on
    2 cores while a page renders. Run as root, Chromium raises its browser, GPU and
    compositor threads to nice −8 by itself (CAP_SYS_NICE), above every process of
    the stack: the launcher drops that capability (``setpriv``, util-linux) so all of
    Chromium stays at nice 10.
    """
    setpriv = shutil.which("setpriv")
    drop = f"{setpriv} --bounding-set -sys_nice --inh-caps -sys_nice " if setpriv else ""
    path = tmp_path / "chromium-niced"
    path.write_text(f'#!/bin/sh\nexec {drop}nice -n 10 {CHROMIUM} "$@"\n')
    path.chmod(0o755)
    return path


def random_unit_quat(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def random_z(rng: np.random.Generator, xi_max: float = 2.5) -> np.ndarray:
    """A random MPC chart state z ∈ R²⁰ with |ξ| ≤ xi_max, wheel angles in (−π, π), ℓ ∈ (0, 0.08)."""
    z = np.zeros(20)
    z[0:3] = rng.normal(size=3) + np.array([0.0, 0.0, 0.5])
    xi = rng.normal(size=3)
    z[3:6] = xi / np.linalg.norm(xi) * rng.uniform(0.0, xi_max)
    z[6:9] = rng.uniform(-3.0, 3.0, size=3)
    z[9] = rng.uniform(0.005, 0.08)
    z[10:13] = rng.normal(size=3)
    z[13:16] = rng.normal(size=3) * 2.0
    z[16:19] = rng.normal(size=3) * 30.0
    z[19] = rng.normal() * 0.5
    return z


@contextmanager
def browser_page(tmp_dir: Path, url: str, viewport: dict[str, int], timeout_ms: float) -> Iterator[Any]:
    """A headless Chromium page (niced, see :func:`niced_chromium`) open at ``url``."""
    from playwright.sync_api import expect, sync_playwright

    launcher = niced_chromium(tmp_dir)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(launcher), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport=viewport)
            page.set_default_timeout(timeout_ms)
            expect.set_options(timeout=timeout_ms)
            page.goto(url)
            yield page
        finally:
            browser.close()


class ArcherUp:
    """``archer up --profile sim`` as a child process on its own Zenoh port, its output in
    ``tmp_path/up.log``; :meth:`wait` polls a condition and fails the test, with the log's tail
    (and ``context()``), when the stack exits or the time runs out; :meth:`stop` ends it with
    Ctrl-C, then SIGTERM, then SIGKILL (each child leads its own session: a SIGKILL of
    ``archer up`` alone would leave them running)."""

    def __init__(
        self, tmp_path: Path, *args: str, duration_s: float = 120.0, env: dict[str, str] | None = None
    ) -> None:
        self.zenoh_config = zenoh_config_on_port(tmp_path, free_port())
        self.log_path = tmp_path / "up.log"
        self.sessions_dir = tmp_path / "sessions"
        cmd = [sys.executable, "-m", "deploy.cli", "up", "--profile", "sim", "--duration", str(duration_s),
               "--zenoh-config", str(self.zenoh_config), "--sessions-dir", str(self.sessions_dir), *args]  # fmt: skip
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        with self.log_path.open("w") as log:
            self.proc = subprocess.Popen(cmd, cwd=ROOT, env=full_env, stdout=log, stderr=subprocess.STDOUT, text=True)

    def output(self) -> str:
        return self.log_path.read_text()

    def tail(self, chars: int = 3000) -> str:
        return self.output()[-chars:]

    def wait(
        self,
        predicate: Callable[[], bool],
        timeout: float,
        what: str,
        lock: threading.Lock,
        context: Callable[[], str] = lambda: "",
    ) -> None:
        """Poll ``predicate`` (under ``lock``) every 50 ms until it holds."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with lock:
                if predicate():
                    return
            if self.proc.poll() is not None:
                pytest.fail(f"archer up exited ({self.proc.returncode}) waiting for {what}: {context()}\n{self.tail()}")
            time.sleep(0.05)
        pytest.fail(f"timed out after {timeout} s waiting for {what}: {context()}\n{self.tail()}")

    def stop(self) -> int | None:
        """Ctrl-C (30 s), SIGTERM (15 s), SIGKILL (10 s): the exit code."""
        for sig, timeout in ((signal.SIGINT, 30.0), (signal.SIGTERM, 15.0), (signal.SIGKILL, 10.0)):
            if self.proc.poll() is not None:
                break
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                continue
        return self.proc.returncode


class Inbox:
    """Messages of robot ``archer``'s topics, decoded as they arrive and appended to list
    attributes the subclass declares (read them under ``lock``)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()

    def subscribe(self, session: Any, **topics_by_attr: tuple[str, type]) -> None:
        """For each ``attr=(topic, message type)``: append every sample of ``topic`` to ``self.attr``."""
        for attr, (topic, kind) in topics_by_attr.items():
            out: list[Any] = getattr(self, attr)

            def on_sample(sample: Any, out: list[Any] = out, kind: type = kind) -> None:
                msg: Any = messages.decode(sample.payload.to_bytes(), kind)
                with self.lock:
                    out.append(msg)

            session.declare_subscriber(topics.key("archer", topic), on_sample)


#: A running authenticated ``archer up --profile sim``: its credentials, the environment of its children,
#: and ``wait(condition, what, timeout=60)`` that fails with the stack's log when it exits or times out.
AuthenticatedStack = tuple[Any, dict[str, str], Callable[..., None]]


@contextmanager
def authenticated_sim_stack(tmp_path: Path) -> Iterator[AuthenticatedStack]:
    """``archer up --profile sim`` (120 s, no dashboard) on the authenticated default: credentials made in
    ``tmp_path`` on a private port, the children's ``$ARCHER_ZENOH_CONFIG`` removed; stopped with SIGINT."""
    from deploy import credentials

    creds = credentials.ensure(tmp_path / "creds", port=free_loopback_port())
    env = {k: v for k, v in os.environ.items() if k != topics.ZENOH_CONFIG_ENV}
    env |= {credentials.CREDENTIALS_ENV: str(creds.directory), "PYTHONUNBUFFERED": "1"}
    log = tmp_path / "up.log"
    cmd = [sys.executable, "-m", "deploy.cli", "up", "--profile", "sim", "--duration", "120", "--no-dashboard",
           "--sessions-dir", str(tmp_path / "sessions")]  # fmt: skip
    with log.open("w") as out:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, text=True)

    def wait(condition: Callable[[], bool], what: str, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return
            if proc.poll() is not None:
                pytest.fail(f"archer up exited waiting for {what}:\n{log.read_text()[-3000:]}")
            time.sleep(0.05)
        pytest.fail(f"timed out waiting for {what}:\n{log.read_text()[-3000:]}")

    try:
        yield creds, env, wait
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=40)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def still_state(
    t: float,
    seq: int = 0,
    *,
    position: tuple[float, float, float] = (0.0, 0.0, 0.55),
    foot_deflection: float = 0.03,
) -> messages.State:
    """A ``State`` of the torso at rest at ``position`` (upright, in flight, wheels still), robot time ``t``."""
    zero = (0.0, 0.0, 0.0)
    return messages.State(
        seq=seq,
        t=t,
        position=position,
        quat_wxyz=(1.0, 0.0, 0.0, 0.0),
        velocity=zero,
        angular_velocity_body=zero,
        contact=False,
        wheel_angles=zero,
        wheel_speeds=zero,
        foot_deflection=foot_deflection,
        foot_velocity=0.0,
    )


def reading_at(t: float, **fields: object) -> Any:
    """A :class:`~lowlevel.backends.base.SensorReading` of a robot at rest, upright, at robot time ``t``
    (s), without mocap, with ``fields`` replaced."""
    from dataclasses import replace

    from lowlevel.backends.mock import still_reading

    return replace(still_reading(t), **{"mocap": None, **fields})  # type: ignore[arg-type]


def assert_close_to_scale(got: np.ndarray, want: np.ndarray, what: str, rtol: float = 1e-12) -> None:
    """``got`` equal to ``want`` within ``rtol`` of ``want``'s largest entry (native kernels sum in
    another order than NumPy)."""
    scale = max(float(np.max(np.abs(want))), 1e-300)
    np.testing.assert_allclose(got, want, rtol=0.0, atol=rtol * scale, err_msg=what)
