"""Issue 17, "Done when": forged status strings from the wire show as text in a real browser.

A real ``archer dashboard`` process (``python -m deploy.cli dashboard`` on a private Zenoh port) and a real
headless Chromium (Playwright, as tests/test_dashboard_browser.py); a plain Zenoh peer publishes
``lowlevel/status`` whose ``reason`` and fault message are an ``<img onerror>`` payload and ``mpc/stats`` whose
``status`` is ``<b>x</b>``. The page must show them as text: no handler ran, no element was made of them.
"""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgspec
import pytest
from support import CHROMIUM, browser_page, free_port

from core import topics
from core.messages import Fault, encode
from core.params import Robot
from dashboard.synthetic import Hopper
from deploy.zenoh_session import open_session

ROBOT_ID = "xsstest"
WAIT_MS = 30_000
PAYLOAD = '<img src=x onerror="window.__pwned=1">'
BOLD = "<b>x</b>"
ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(
    not CHROMIUM.exists(), reason="Debian chromium not installed (apt-get install chromium); CI installs it"
)


def _dashboard(tmp_path: Path, endpoint: str, port: int) -> tuple[subprocess.Popen[bytes], str]:
    """``archer dashboard`` as a child process; returns it and its URL once it serves (fails the test if it exits)."""
    log_path = tmp_path / "dashboard.log"
    with log_path.open("wb") as log:
        cmd = [sys.executable, "-m", "deploy.cli", "dashboard", "--port", str(port), "--robot", ROBOT_ID]
        proc = subprocess.Popen([*cmd, "--endpoint", endpoint], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + WAIT_MS / 1000
    while time.monotonic() < deadline:
        served = re.search(r"serving (http://\S+)", log_path.read_text(errors="replace"))
        if served:
            return proc, served.group(1)
        if proc.poll() is not None:
            break
        time.sleep(0.1)
    proc.kill()
    proc.wait()
    pytest.fail(f"the dashboard did not serve:\n{log_path.read_text(errors='replace')[-3000:]}")


@pytest.fixture
def forged_page(robot: Robot, tmp_path: Path) -> Iterator[Any]:
    """A page of a dashboard process fed forged status strings (10 Hz) until the test ends."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    with open_session(endpoint=endpoint) as attacker:
        proc, url = _dashboard(tmp_path, endpoint, free_port())
        hopper = Hopper(robot)
        status_pub = attacker.declare_publisher(topics.key(ROBOT_ID, "lowlevel_status"))
        stats_pub = attacker.declare_publisher(topics.key(ROBOT_ID, "mpc_stats"))

        def feed() -> None:
            seq = 0
            while not stop.is_set():
                seq += 1
                t = 0.1 * seq
                fault = Fault(t=1.0, code="forged", message=PAYLOAD)
                status = msgspec.structs.replace(hopper.status(t, seq), state="FAULT", reason=PAYLOAD, faults=(fault,))
                status_pub.put(encode(status))
                stats_pub.put(encode(msgspec.structs.replace(hopper.stats(t, seq), status=BOLD)))
                stop.wait(0.1)

        feeder = threading.Thread(target=feed, name="forger", daemon=True)
        feeder.start()
        try:
            (tmp_path / "chromium").mkdir()
            with browser_page(tmp_path / "chromium", url, {"width": 1600, "height": 950}, WAIT_MS) as page:
                yield page
        finally:
            stop.set()
            feeder.join(timeout=5.0)
            proc.terminate()
            try:
                proc.wait(timeout=20.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def test_forged_status_strings_show_as_text_and_run_nothing(forged_page: Any) -> None:
    page = forged_page
    # The status panel: the supervisor's reason, literally.
    page.get_by_text("<img src=x", exact=False).first.wait_for(state="visible")
    page.get_by_text(BOLD, exact=False).first.wait_for(state="visible")  # mpc/stats status, literally
    # Health: the fault's message, literally, in the faults table.
    page.get_by_role("tab", name="Health").click()
    page.locator("td", has_text="<img src=x").first.wait_for(state="visible")
    assert page.evaluate("() => typeof window.__pwned") == "undefined"
    assert page.locator('img[src="x"]').count() == 0
    assert page.locator("b", has_text=re.compile(r"^x$")).count() == 0
