"""A replay in the dashboard, in a real headless Chromium (Debian's, driven by Playwright), over real Zenoh.

A short synthetic hopping session is recorded by the real recorder, replayed
(looping) under the robot id ``replay`` by :class:`deploy.replay.Replayer`, and a
dashboard on ``replay`` is opened by a page that stays a viewer. Checked: the
"REPLAY of <file>" badge and the timeline appear; the robot moves (its frame's
pose differs between scene reads, and two pictures of the 3D view differ); the
viewer's Pause stops the replay (the status says so and the robot stays put),
a click on the position slider seeks, Play resumes. Every wait is for an
outcome (a status, a text, a changed pose), never asserted as a duration.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from playwright.sync_api import expect
from support import CHROMIUM, browser_page, free_port

from core import topics
from core.messages import ReplayStatus, State, decode
from core.params import Robot
from dashboard.app import DashboardApp
from dashboard.config import load_dashboard_config
from dashboard.synthetic import Feeder
from deploy.recorder import Recorder, RecorderOptions
from deploy.replay import Replayer, ReplayOptions
from deploy.replay_session import SessionFile
from deploy.zenoh_session import open_session

RECORDED_ID = "hopper"
REPLAY_ID = "replay"
#: The machine is shared and can be very loaded: a generous bound on every wait (never asserted).
WAIT_MS = 45_000
DEADLINE = WAIT_MS / 1000
#: States recorded (60 Hz: a session of about 2 s).
STATES = 120

pytestmark = pytest.mark.skipif(
    not CHROMIUM.exists(), reason="Debian chromium not installed (apt-get install chromium); CI installs it"
)


def wait_for(condition: Callable[[], bool], what: str) -> None:
    end = time.monotonic() + DEADLINE
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def record(tmp: Path, robot: Robot, endpoint: str) -> Path:
    """The synthetic hopper recorded by the real recorder until :data:`STATES` states are in."""
    with open_session(endpoint=endpoint) as rec_session, open_session(endpoint=endpoint) as pub_session:
        rec = Recorder(rec_session, RecorderOptions(robot_id=RECORDED_ID, sessions_dir=tmp, profile="sim"))
        rec.start()
        feeder = Feeder(pub_session, robot, RECORDED_ID, state_hz=60.0, plan_hz=20.0, status_hz=10.0).start()
        key = topics.key(RECORDED_ID, "state")
        wait_for(lambda: rec.counters()[key].received >= STATES, "a recorded session")
        feeder.stop()
        (path,) = rec.finish().files
    return path


class Statuses:
    """Every :class:`ReplayStatus` under the replay id."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.items: list[ReplayStatus] = []
        self._sub = session.declare_subscriber(topics.key(REPLAY_ID, "replay_status"), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.items.append(decode(sample.payload.to_bytes(), ReplayStatus))

    def wait(self, predicate: Callable[[ReplayStatus], bool], what: str) -> ReplayStatus:
        found: list[ReplayStatus] = []

        def check() -> bool:
            with self.lock:
                found[:] = [s for s in self.items if predicate(s)]
            return bool(found)

        wait_for(check, what)
        return found[-1]

    def close(self) -> None:
        self._sub.undeclare()


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory, robot: Robot) -> Iterator[dict[str, Any]]:
    """A recorded session replayed in a loop under ``replay``; a dashboard on ``replay``; a status listener."""
    path = record(tmp_path_factory.mktemp("sessions"), robot, f"tcp/127.0.0.1:{free_port()}")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    dash_session = open_session(endpoint=endpoint)
    replay_session = open_session(endpoint=endpoint)
    cfg = load_dashboard_config(port=free_port(), robot_id=REPLAY_ID, overrides=("rates.scene_hz=15",))
    app = DashboardApp(dash_session, cfg, robot, operator_token=None)
    app.start()
    statuses = Statuses(dash_session)
    replayer = Replayer(replay_session, SessionFile.open(path), ReplayOptions(robot_id=REPLAY_ID, loop=True))
    replayer.start()
    try:
        yield {"app": app, "path": path, "statuses": statuses, "replayer": replayer}
    finally:
        replayer.stop()
        statuses.close()
        app.stop()
        replay_session.close()
        dash_session.close()


@pytest.fixture(scope="module")
def page(stack: dict[str, Any], tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    with browser_page(
        tmp_path_factory.mktemp("chromium"), stack["app"].url, {"width": 1200, "height": 800}, WAIT_MS
    ) as pg:
        yield pg


def click(page: Any, locator: Any, fraction: float = 0.5) -> None:
    """A real mouse click at ``fraction`` of the width of ``locator`` (see tests/test_dashboard_browser.py)."""
    locator.wait_for()
    box = locator.bounding_box()
    page.mouse.click(box["x"] + fraction * box["width"], box["y"] + box["height"] / 2)


def recorded_state_at(path: Path, position_s: float) -> State:
    """The newest recorded state at or before ``position_s`` s into the session (what a seek there shows)."""
    source = SessionFile.open(path)
    found = [m for m in source.messages(0.0) if m.channel.topic.name == "state" and m.offset <= position_s]
    return decode(found[-1].payload, State)


def robot_position(app: DashboardApp) -> np.ndarray:
    return np.array(app.robot_visual.frame.position, dtype=float)


def view(page: Any) -> bytes:
    """A picture of the middle of the 3D view (between the docked panels), where the robot hops."""
    boxes = [b for b in (c.bounding_box() for c in page.locator("canvas").all()) if b is not None]
    box = max(boxes, key=lambda b: b["width"] * b["height"])  # the 3D view, not a plot
    clip = {
        "x": box["x"] + 0.35 * box["width"],
        "y": box["y"] + 0.2 * box["height"],
        "width": 0.3 * box["width"],
        "height": 0.6 * box["height"],
    }
    shot: bytes = page.screenshot(clip=clip)
    return shot


def test_badge_and_timeline_appear(page: Any, stack: dict[str, Any]) -> None:
    page.get_by_text(f"REPLAY of {stack['path'].name}").wait_for()
    page.get_by_text(f"recorded as robot {RECORDED_ID}").first.wait_for()
    page.get_by_text("Replay timeline").wait_for()
    page.get_by_role("button", name="Pause").wait_for()
    page.get_by_text("playing").first.wait_for()
    # A replay has no robot to stop or command: E-STOP and the operator controls are hidden.
    expect(page.get_by_role("button", name="E-STOP")).to_be_hidden()
    expect(page.get_by_role("button", name="Take control")).to_be_hidden()
    expect(page.get_by_role("button", name="arm", exact=True)).to_be_hidden()


def test_the_sessions_events_are_listed_and_a_click_jumps_there(page: Any, stack: dict[str, Any]) -> None:
    """The replayed supervisor state (the synthetic hopper is RUNNING) is an event button; a click seeks there."""
    statuses: Statuses = stack["statuses"]
    button = page.get_by_role("button", name=re.compile(r"^\d+\.\d s · RUNNING"))
    button.first.wait_for()
    position_s = float(button.first.inner_text().split(" s ·")[0])
    replayer: Replayer = stack["replayer"]
    seeks = replayer.counters.seeks
    click(page, button.first)
    wait_for(lambda: replayer.counters.seeks > seeks, "the seek of the event button")
    statuses.wait(lambda s: abs(s.position - position_s) < 0.5, f"the replay near {position_s} s")


def test_the_robot_moves_during_the_replay(page: Any, stack: dict[str, Any]) -> None:
    app: DashboardApp = stack["app"]
    wait_for(lambda: app.last_poses is not None, "the first replayed state in the scene")
    first = robot_position(app)
    wait_for(lambda: not np.allclose(robot_position(app), first), "the robot frame moving")
    page.wait_for_function("() => [...document.querySelectorAll('canvas')].some(c => c.width > 0)")
    before = view(page)
    pictures = [before]
    end = time.monotonic() + DEADLINE
    while pictures[-1] == before and time.monotonic() < end:
        pictures.append(view(page))
    assert pictures[-1] != before, "the 3D view did not change while replaying"


def test_viewer_pauses_seeks_and_resumes(page: Any, stack: dict[str, Any]) -> None:
    app: DashboardApp = stack["app"]
    statuses: Statuses = stack["statuses"]
    click(page, page.get_by_role("button", name="Pause"))
    paused = statuses.wait(lambda s: not s.playing, "a paused status")
    page.get_by_role("button", name="Play").wait_for()
    page.get_by_text("paused").first.wait_for()
    with statuses.lock:
        seen = len(statuses.items)
    wait_for(lambda: len(statuses.items) >= seen + 3, "statuses while paused")
    held = robot_position(app)
    with statuses.lock:
        seen = len(statuses.items)
    wait_for(lambda: len(statuses.items) >= seen + 3, "more statuses while paused")
    assert np.allclose(robot_position(app), held)  # nothing replayed while paused

    slider = page.locator(".mantine-Slider-root").first
    target = 0.25 * paused.duration
    click(page, slider, 0.25)
    sought = statuses.wait(
        lambda s: not s.playing and abs(s.position - target) < 0.15 * s.duration and s.position != paused.position,
        "the position the slider was clicked at",
    )
    page.get_by_text(f"{sought.position:.2f} / {sought.duration:.2f} s").first.wait_for()
    # Scrubbed while paused, the robot is drawn where the recording has it at that position.
    recorded = recorded_state_at(stack["path"], sought.position)
    wait_for(
        lambda: np.allclose(robot_position(app), recorded.position, atol=1e-9),
        f"the robot drawn at the recorded {recorded.position} (t = {recorded.t:.3f} s)",
    )
    assert not np.allclose(recorded.position, held)

    click(page, page.get_by_role("button", name="Play"))
    statuses.wait(lambda s: s.playing and s.seq > sought.seq, "playing again")
    page.get_by_role("button", name="Pause").wait_for()
    assert stack["replayer"].counters.seeks >= 2
