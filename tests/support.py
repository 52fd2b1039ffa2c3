"""Helpers shared by the tests (not fixtures): free loopback ports, Zenoh configs, the browser."""

from __future__ import annotations

import re
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from deploy.zenoh_session import free_loopback_port

ROOT = Path(__file__).resolve().parent.parent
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


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now (see :func:`deploy.zenoh_session.free_loopback_port`)."""
    return free_loopback_port()


def zenoh_config_on_port(tmp_path: Path, port: int) -> Path:
    """The shipped loopback config (configs/zenoh/local.json5) moved to a private port."""
    text = (ROOT / "configs" / "zenoh" / "local.json5").read_text()
    path = tmp_path / "zenoh.json5"
    path.write_text(re.sub(r"127\.0\.0\.1:7447", f"127.0.0.1:{port}", text))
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
