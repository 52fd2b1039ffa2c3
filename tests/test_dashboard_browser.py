"""The dashboard in a real headless Chromium (Debian's, driven by Playwright) against real Zenoh.

One page plays a viewer, then becomes the operator by entering the token in its
own GUI. Every check waits for an outcome (a query reaching a test queryable, a
setpoint on the wire, a text in the page), never for a duration. The last step
saves a screenshot of the running dashboard, fed with synthetic hopping
telemetry, to ``docs/dashboard.png`` with ``ARCHER_UPDATE_SCREENSHOTS=1`` (else to the temporary
directory: ``support.screenshot_path``).
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh
from playwright.sync_api import expect
from support import CHROMIUM, browser_page, free_port, screenshot_path

from core import topics
from core.messages import CommandReply, CommandRequest, Setpoint, decode, encode
from core.params import Robot
from dashboard.app import DashboardApp
from dashboard.config import load_dashboard_config, tuning_defaults
from dashboard.synthetic import Feeder
from deploy.zenoh_session import open_session
from service.settings import load_service_settings

TOKEN = "browser-operator-token"
ROBOT_ID = "browsertest"
WAIT_MS = 20_000

pytestmark = pytest.mark.skipif(
    not CHROMIUM.exists(), reason="Debian chromium not installed (apt-get install chromium); CI installs it"
)


class Queryable:
    """A real ``cmd/<verb>`` queryable: records requests (an event per request), answers ``reply``."""

    def __init__(self, session: zenoh.Session, verb: str, reply: CommandReply) -> None:
        self.requests: list[CommandRequest] = []
        self.got = threading.Event()
        self._reply = reply
        self.key = topics.cmd_key(ROBOT_ID, verb)
        self._q = session.declare_queryable(self.key, self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b"{}"
        self.requests.append(decode(payload, CommandRequest))
        query.reply(query.key_expr, encode(self._reply))
        self.got.set()

    def close(self) -> None:
        self._q.undeclare()


@pytest.fixture(scope="module")
def stack(robot: Robot) -> Iterator[dict[str, Any]]:
    """The dashboard (render thread on) fed by a synthetic hopper; the test side's queryables and subscriber."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    dash_session = open_session(endpoint=endpoint)
    test_session = open_session(endpoint=endpoint)
    cfg = load_dashboard_config(port=free_port(), robot_id=ROBOT_ID)
    app = DashboardApp(dash_session, cfg, robot, operator_token=TOKEN, tuning_values=tuning_defaults(cfg.tuning))
    app.start()
    feeder = Feeder(
        test_session, robot, ROBOT_ID, state_hz=60.0, plan_hz=20.0, status_hz=10.0,
        judge=load_service_settings().setpoints,  # the service's verdicts, by its own rules
    ).start()  # fmt: skip
    setpoints: list[Setpoint] = []
    got_setpoint = threading.Event()

    def on_setpoint(sample: zenoh.Sample) -> None:
        setpoints.append(decode(sample.payload.to_bytes(), Setpoint))
        got_setpoint.set()

    sub = test_session.declare_subscriber(topics.key(ROBOT_ID, "setpoint"), on_setpoint)
    arm = Queryable(test_session, "arm", CommandReply(ok=True, state="ARMED"))
    estop = Queryable(test_session, "estop", CommandReply(ok=True, state="FAULT"))
    # Declarations propagate asynchronously: wait until the dashboard's session routes to them. The queryables
    # by the queriers' matching status; the subscriber (the dashboard subscribes to setpoint itself, so matching
    # says nothing) by a probe subscriber declared after it: declarations travel in order over the one link.
    probes = [dash_session.declare_querier(q.key) for q in (arm, estop)]
    probe_key = f"{topics.robot_prefix(ROBOT_ID)}/test_probe"
    probed = threading.Event()
    probe_sub = test_session.declare_subscriber(probe_key, lambda _: probed.set())
    deadline = time.monotonic() + WAIT_MS / 1000
    while time.monotonic() < deadline and not (probed.is_set() and all(p.matching_status.matching for p in probes)):
        dash_session.put(probe_key, b"probe")
        time.sleep(0.01)
    probe_sub.undeclare()
    for probe in probes:
        probe.undeclare()
    try:
        yield {"app": app, "setpoints": setpoints, "got_setpoint": got_setpoint, "arm": arm, "estop": estop}
    finally:
        estop.close()
        arm.close()
        sub.undeclare()
        feeder.stop()
        app.stop()
        test_session.close()
        dash_session.close()


@pytest.fixture(scope="module")
def page(stack: dict[str, Any], tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    with browser_page(
        tmp_path_factory.mktemp("chromium"), stack["app"].url, {"width": 1600, "height": 950}, WAIT_MS
    ) as pg:
        yield pg


def field(page: Any, label: str) -> Any:
    """The input next to a GUI label (Viser's labels do not point at their inputs)."""
    return page.locator(
        f"xpath=//label[normalize-space()='{label}']/ancestor::div[contains(@class,'mantine-Flex-root')][1]//input"
    )


def click(page: Any, locator: Any) -> None:
    """A real mouse click at the centre of ``locator`` (software WebGL starves the animation frames that
    Playwright's "stable" check waits for, so its element click can time out on a busy page)."""
    locator.wait_for()
    box = locator.bounding_box()
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)


def scene_canvas_box(page: Any) -> dict[str, float]:
    """The bounding box of the 3D view: the largest canvas (viser pages also hold a 0×0 one)."""
    page.wait_for_function("() => [...document.querySelectorAll('canvas')].some(c => c.width > 0)")
    boxes = [b for b in (c.bounding_box() for c in page.locator("canvas").all()) if b is not None]
    return max(boxes, key=lambda b: b["width"] * b["height"])


def test_page_loads_with_canvas_panels_and_live_data(page: Any) -> None:
    box = scene_canvas_box(page)
    assert box["width"] > 100 and box["height"] > 100
    page.get_by_role("button", name="E-STOP").wait_for()
    page.get_by_text("Tracking", exact=True).wait_for()
    page.get_by_role("button", name="Take control").wait_for()
    # Scene and panel data arrive over the websocket after load: the supervisor state of the feed shows.
    page.get_by_text("synthetic feed").first.wait_for()
    assert page.get_by_text("RUNNING").count() >= 1


def test_viewer_cannot_arm_but_can_estop(page: Any, stack: dict[str, Any]) -> None:
    arm_button = page.get_by_role("button", name="arm", exact=True)
    expect(arm_button).to_be_disabled()
    click(page, arm_button)  # a click on the disabled control sends nothing
    click(page, page.get_by_role("button", name="E-STOP"))
    assert stack["estop"].got.wait(WAIT_MS / 1000)
    page.get_by_text("estop: ok (state FAULT)").first.wait_for()
    # The E-STOP query was answered after the arm click: no arm query came before it, none came at all.
    assert stack["arm"].requests == []
    assert stack["estop"].requests[0].token == ""


def test_operator_click_on_the_floor_sends_a_setpoint(page: Any, stack: dict[str, Any]) -> None:
    field(page, "Operator token").fill(TOKEN)
    unlock = page.get_by_role("button", name="Take control")
    expect(unlock).to_be_enabled()  # once the dashboard registered this client's callbacks
    click(page, unlock)
    page.get_by_text("you hold control").wait_for()
    expect(page.get_by_role("button", name="arm", exact=True)).to_be_enabled()
    box = scene_canvas_box(page)
    # Low in the viewport, between the docked panels: the camera looks down, so the ray meets the floor.
    page.mouse.click(box["x"] + 0.5 * box["width"], box["y"] + 0.85 * box["height"])
    assert stack["got_setpoint"].wait(WAIT_MS / 1000)
    sp = stack["setpoints"][-1]
    assert sp.source.startswith("dashboard:") and sp.trajectory is None
    assert all(abs(c) < 20.0 for c in sp.position)
    page.get_by_text(f"#{sp.seq} accepted hold at").first.wait_for()  # the service's verdict on it
    click(page, page.get_by_role("button", name="arm", exact=True))
    assert stack["arm"].got.wait(WAIT_MS / 1000)
    assert stack["arm"].requests[0].token == ""  # the operator token never travels in payloads
    page.get_by_text("arm: ok (state ARMED)").first.wait_for()


def test_operator_flip_button_puts_a_flip_setpoint_on_zenoh(page: Any, stack: dict[str, Any]) -> None:
    """After the operator test took control: the Flip button sends a boosted pitch flip at the target."""
    expect(page.get_by_role("button", name="arm", exact=True)).to_be_enabled()  # still the operator
    stack["got_setpoint"].clear()
    before = len(stack["setpoints"])
    flip = page.get_by_role("button", name="Flip", exact=True)
    flip.scroll_into_view_if_needed()
    click(page, flip)
    assert stack["got_setpoint"].wait(WAIT_MS / 1000)
    sp = stack["setpoints"][before]
    traj = sp.trajectory
    assert traj is not None and (traj.kind, traj.axis, traj.at, traj.height) == ("flip", "pitch", 1.0, 0.3)
    assert sp.source.startswith("dashboard:") and traj.center == sp.position
    assert traj.t0 > 0.0  # the robot time of the feed's newest state: both processes start it there
    page.get_by_text(f"#{sp.seq} accepted flip at").first.wait_for()
    # The status panel follows the flip's phase (its own timer on the feed's contact flag).
    page.get_by_text(re.compile(r"Flip: (idle|waiting|prepare|boost|turn|done)")).first.wait_for()


def test_screenshot_of_the_running_dashboard(page: Any, stack: dict[str, Any]) -> None:
    # A square reference (from the GUI) so the floor shows the reference path as well as the horizon.
    stack["got_setpoint"].clear()
    click(page, page.get_by_role("button", name="Send trajectory"))
    assert stack["got_setpoint"].wait(WAIT_MS / 1000)
    assert stack["setpoints"][-1].trajectory is not None
    page.get_by_text("accepted square at").first.wait_for()  # accepted: the reference path is drawn
    close_notice = page.locator(".mantine-Notification-closeButton")
    if close_notice.count():
        click(page, close_notice.first)
    page.wait_for_function("() => document.querySelectorAll('canvas').length >= 2")
    page.wait_for_timeout(1500)  # let the scene settle (fade-in) before the picture; nothing is asserted on time
    shot = screenshot_path("dashboard.png")
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 20_000
