"""End to end in a browser: `archer up --profile sim` (service, lowlevel on the twin, dashboard, recorder as
processes over real Zenoh) driven from Debian's headless Chromium through the dashboard's own page.

What it proves, every step waiting for an outcome (a message on the wire, a text in the page), never for a
duration:

- the page of the live stack loads with its 3D canvas and panels, and shows the lowlevel's state;
- a browser context without the token is a viewer: its arm / disarm buttons are disabled and clicking them
  sends no command to the lowlevel; its click on the floor is refused by the server and puts no setpoint on
  Zenoh;
- another context, the operator (token typed into the GUI), clicks on the floor about 0.3 m from the robot:
  that setpoint, and only that one, appears on Zenoh, and the twin's ground truth closes most of the distance;
- a screenshot of the live dashboard goes to ``docs/dashboard-live.png`` with
  ``ARCHER_UPDATE_SCREENSHOTS=1`` (else to the temporary directory);
- the E-STOP button puts the lowlevel in FAULT (``lowlevel/status`` over Zenoh), the released twin falls and
  the Operator tab says "the twin fell: Respawn to stand it up";
- Respawn (x, y typed into its fields) stands the twin up there (truth: upright at the start height, IDLE, no
  faults), arm in the browser and it hops again (touchdowns counted from the truth's contact edges after the
  arm, upright); Ctrl-C stops the stack cleanly.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support import CHROMIUM, CHROMIUM_ARGS, ArcherUp, Inbox, free_port, niced_chromium, screenshot_path

from core import messages
from core.so3 import tilt_angle_wxyz
from dashboard.fields import Workspace, operator_fields
from deploy.status import collect
from deploy.zenoh_session import open_session

TOKEN = "e2e-browser-operator-token"
OPERATOR = "e2e operator"
WAIT_MS = 120_000
#: Wide enough that the floor in front of the camera lies between the docked panels.
VIEWPORT = {"width": 1600, "height": 950}
#: The dashboard's initial camera (dashboard.app.CAMERA_POSITION / CAMERA_LOOK_AT) and Viser's default
#: vertical field of view: used to aim a click at a floor point.
CAMERA_POSITION = np.array([1.3, -1.6, 1.0])
CAMERA_LOOK_AT = np.array([0.0, 0.0, 0.3])
CAMERA_FOV = math.radians(75.0)
#: The operator's note (its markup is text, escaped when shown).
NOTE = "respawned <ok> & hopping"
#: Where Respawn stands the twin (world m).
RESPAWN_XY = np.array([0.2, -0.1])
#: Where the operator clicks, relative to the robot (m).
CLICK_OFFSET = np.array([0.3, 0.0])

pytestmark = pytest.mark.skipif(
    not CHROMIUM.exists(), reason="Debian chromium not installed (apt-get install chromium); CI installs it"
)


class Wire(Inbox):
    """What the test sees on Zenoh: ground truth, supervisor status, setpoints."""

    def __init__(self, up: ArcherUp) -> None:
        super().__init__()
        self.truth: list[messages.Truth] = []
        self.status: list[messages.LowlevelStatus] = []
        self.setpoints: list[messages.Setpoint] = []
        self._up = up

    def wait(self, predicate: Callable[[], bool], timeout: float, what: str) -> None:
        self._up.wait(predicate, timeout, what, self.lock, self.summary)

    def xy(self) -> np.ndarray:
        with self.lock:
            return np.array(self.truth[-1].position[:2])

    def summary(self) -> str:
        """The supervisor's transitions and the latest truth (for a failure; ArcherUp adds the log's tail)."""
        with self.lock:
            changes = [s for i, s in enumerate(self.status) if i == 0 or s.state != self.status[i - 1].state]
            last = self.truth[-1] if self.truth else None
        moves = " → ".join(f"{s.state} ({s.reason})" for s in changes[-8:])
        where = "none" if last is None else f"t = {last.t:.2f} s at {np.round(last.position, 3).tolist()}"
        return f"supervisor: {moves or 'no status'}; truth: {where}"


#: The page's camera position and look-at target in the viser world frame (+z up): three.js's world is the
#: viser world rotated by the scene root's quaternion (``set_up_direction``).
CAMERA_JS = """() => {
  const m = window.__viserMutable;
  const [w, x, y, z] = window.__viserSceneTree.getState()[""].wxyz;  // three.js world <- viser world
  const toWorld = (v) => {  // v rotated by the root's inverse rotation (w, -x, -y, -z)
    const qx = -x, qy = -y, qz = -z;
    const tx = 2 * (qy * v.z - qz * v.y), ty = 2 * (qz * v.x - qx * v.z), tz = 2 * (qx * v.y - qy * v.x);
    return [v.x + w * tx + (qy * tz - qz * ty), v.y + w * ty + (qz * tx - qx * tz), v.z + w * tz + (qx * ty - qy * tx)];
  };
  const target = m.camera.position.clone();
  m.cameraControl.getTarget(target);
  return [toWorld(m.camera.position), toWorld(target)];
}"""


def _browser_camera(page: Any) -> tuple[np.ndarray, np.ndarray]:
    """The page's camera now: (position, look-at target), world m (the follow camera moves it with the robot)."""
    position, target = page.evaluate(CAMERA_JS)
    return np.asarray(position, dtype=float), np.asarray(target, dtype=float)


def _floor_to_screen(
    point_xy: Sequence[float],
    box: dict[str, float],
    camera_position: np.ndarray = CAMERA_POSITION,
    look_at: np.ndarray = CAMERA_LOOK_AT,
) -> tuple[float, float]:
    """Page coordinates of the floor point ``point_xy`` seen by a camera at ``camera_position`` looking at
    ``look_at`` (pinhole, +z up, the dashboard's initial camera by default) in the canvas ``box``."""
    forward = look_at - camera_position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    d = np.array([point_xy[0], point_xy[1], 0.0]) - camera_position
    depth = float(d @ forward)
    half_h = math.tan(CAMERA_FOV / 2.0) * depth
    half_w = half_h * box["width"] / box["height"]
    ndc_x, ndc_y = float(d @ right) / half_w, float(d @ up) / half_h
    return box["x"] + (1.0 + ndc_x) * box["width"] / 2.0, box["y"] + (1.0 - ndc_y) * box["height"] / 2.0


def _click(page: Any, locator: Any) -> None:
    """A real mouse click at the centre of ``locator`` (software WebGL starves the animation frames that
    Playwright's "stable" check waits for)."""
    locator.wait_for()
    locator.evaluate("e => e.scrollIntoView({block: 'center'})")  # a control low in the panel (no stable check)
    box = locator.bounding_box()
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)


def _field(page: Any, label: str) -> Any:
    """The input next to a GUI label (Viser's labels do not point at their inputs)."""
    return page.locator(
        f"xpath=//label[normalize-space()='{label}']/ancestor::div[contains(@class,'mantine-Flex-root')][1]//input"
    )


def _take_control(page: Any, up: ArcherUp, attempts: int = 3) -> None:
    """Name and token into the GUI, then "Take control" once it is enabled (the dashboard enables it when
    the client's callbacks are registered), until the page says the operator holds it.

    Viser's client sends a text field's value and a button click as separate messages; on a loaded
    machine the click can reach the server first, which then checks an empty token ("wrong operator
    token", measured twice in CI). The server clears the field after every attempt, so a refusal of
    that kind is retried with the fields filled again; any other outcome fails the test, with the
    dashboard's log of the requests it saw."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeoutError
    from playwright.sync_api import expect

    held = page.get_by_text("you hold control")
    refused = page.get_by_text("refused: wrong operator token")
    button = page.get_by_role("button", name="Take control")
    for attempt in range(attempts):
        _field(page, "Your name").fill(OPERATOR)
        _field(page, "Operator token").fill(TOKEN)
        expect(button).to_be_enabled()
        _click(page, button)
        try:
            held.wait_for(timeout=WAIT_MS / 2)
            return
        except PlaywrightTimeoutError:
            if not refused.count() or attempt == attempts - 1:
                asked = [line for line in up.output().splitlines() if "asked for control" in line]
                pytest.fail(f"no control after attempt {attempt + 1}; the dashboard saw: {asked or 'no request'}")


def _scene_canvas_box(page: Any) -> dict[str, float]:
    """The bounding box of the 3D view: the largest canvas, once WebGL sized it (viser pages also hold a 0×0
    one)."""
    page.wait_for_function("() => [...document.querySelectorAll('canvas')].some(c => c.width > 0)")
    boxes = [b for b in (c.bounding_box() for c in page.locator("canvas").all()) if b is not None]
    return max(boxes, key=lambda b: b["width"] * b["height"])


def _open(browser: Any, url: str, viewport: dict[str, int]) -> tuple[Any, Any]:
    """A new browser context (its own client) on the dashboard, loaded and showing live data."""
    context = browser.new_context(viewport=viewport)
    page = context.new_page()
    page.set_default_timeout(WAIT_MS)
    page.goto(url)
    box = _scene_canvas_box(page)
    assert box["width"] > 100 and box["height"] > 100
    page.get_by_role("button", name="E-STOP").wait_for()
    page.get_by_role("button", name="Take control").wait_for()
    page.get_by_text("Tracking", exact=True).wait_for()
    # Panel data arrive over the websocket after load: the live supervisor state shows.
    page.get_by_text("RUNNING").first.wait_for()
    return context, page


def _respawn_and_hop_again(page: Any, wire: Wire) -> None:
    """After the E-STOP: the twin falls, the hint shows, Respawn at :data:`RESPAWN_XY` stands it up, arm, it hops."""
    from playwright.sync_api import expect

    wire.wait(lambda: tilt_angle_wxyz(np.asarray(wire.truth[-1].quat_wxyz)) > math.radians(60.0), 60.0, "a fall")
    page.get_by_text("the twin fell: Respawn to stand it up").first.wait_for()
    specs = operator_fields(Workspace.from_service_settings())
    for key, value in zip(("x", "y"), RESPAWN_XY, strict=True):
        _field(page, f"respawn {specs[key].label}").fill(f"{value:g}")
    button = page.get_by_role("button", name="Respawn", exact=True)
    expect(button).to_be_enabled()
    with wire.lock:
        seen = len(wire.truth)
    _click(page, button)
    page.get_by_text("respawn: ok (state IDLE)").first.wait_for()

    def stood_up() -> bool:
        last = wire.truth[-1]
        where = np.asarray(last.position)
        return (
            len(wire.truth) > seen + 50
            and float(np.linalg.norm(where[:2] - RESPAWN_XY)) < 1e-6
            and (tilt_angle_wxyz(np.asarray(last.quat_wxyz)) < 1e-6 and wire.status[-1].state == "IDLE")
        )

    wire.wait(stood_up, 60.0, f"the twin standing at {RESPAWN_XY} (held, IDLE)")
    assert wire.status[-1].faults == ()
    expect(page.get_by_text("the twin fell: Respawn to stand it up")).to_have_count(0)
    with wire.lock:
        armed_from = len(wire.truth)
    _click(page, page.get_by_role("button", name="arm", exact=True))
    page.get_by_text("arm: ok").first.wait_for()

    def touchdowns() -> int:
        contact = np.array([m.contact for m in wire.truth[armed_from:]])
        return int(np.count_nonzero(~contact[:-1] & contact[1:])) if contact.size > 1 else 0

    wire.wait(lambda: touchdowns() >= 3, 90.0, "three hops after the respawn and the arm")
    with wire.lock:
        after = list(wire.truth[armed_from:])
        states = {s.state for s in wire.status[-20:]}
    assert max(tilt_angle_wxyz(np.asarray(m.quat_wxyz)) for m in after) < math.radians(60.0)
    assert "RUNNING" in states, states


def _wait_alive(session: Any, processes: set[str], timeout_s: float = 120.0) -> None:
    """Until `archer status`'s collector lists ``processes`` alive (the recorder imports slowly on a loaded
    machine); fails naming the missing ones."""
    alive: set[str] = set()
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        alive = set(collect(session, "archer", window_s=0.2).alive)
        if processes <= alive:
            return
    pytest.fail(f"not alive after {timeout_s:g} s: {sorted(processes - alive)} (alive: {sorted(alive)})")


def _add_note(page: Any, attempts: int = 3) -> None:
    """A note typed into the Operator tab and added (recorded: the report lists it, checked after the run).

    Viser sends the field's text and the click as separate messages (see :func:`_take_control`): a click
    that reaches the server first finds the note empty, is refused ("empty note") and is tried again."""
    from playwright.sync_api import expect

    done = page.get_by_text("note #0 recorded at t =").or_(page.get_by_text("note #1 recorded at t ="))
    empty = page.get_by_text("empty note")
    button = page.get_by_role("button", name="Add note", exact=True)
    for _ in range(attempts):
        _field(page, "Note").fill(NOTE)
        expect(button).to_be_enabled()
        _click(page, button)
        done.or_(empty).first.wait_for()
        if done.count():
            return
    pytest.fail(f"the note was refused as empty {attempts} times")


@pytest.mark.slow
@pytest.mark.timeout(900)  # the stack's start, a fall, a respawn and hops again on a loaded machine
def test_dashboard_drives_the_live_stack(tmp_path: Path) -> None:
    from playwright.sync_api import expect, sync_playwright

    expect.set_options(timeout=WAIT_MS)
    dashboard_port = free_port()
    up = ArcherUp(
        tmp_path, "--set", f"dashboard.port={dashboard_port}", duration_s=600.0, env={"ARCHER_OPERATOR_TOKEN": TOKEN}
    )
    wire = Wire(up)
    url = f"http://127.0.0.1:{dashboard_port}"
    try:
        with open_session(up.zenoh_config) as session, sync_playwright() as pw:
            wire.subscribe(
                session,
                truth=("truth", messages.Truth),
                status=("lowlevel_status", messages.LowlevelStatus),
                setpoints=("setpoint", messages.Setpoint),
            )
            wire.wait(lambda: any(s.state == "RUNNING" for s in wire.status), 90.0, "the lowlevel to reach RUNNING")
            wire.wait(lambda: f"serving {url}" in up.output(), 60.0, f"the dashboard serving {url}")
            wire.wait(lambda: len(wire.truth) > 200, 30.0, "1 s of hopping")
            _wait_alive(session, {"service", "lowlevel", "dashboard", "recorder"})
            browser = pw.chromium.launch(executable_path=str(niced_chromium(tmp_path)), args=CHROMIUM_ARGS)
            try:
                # A viewer (no token), on its own: controls disabled, its click on the floor refused by the server.
                # (One page at a time: software WebGL is costly on 2 cores shared with the stack.)
                viewer_context, viewer = _open(browser, url, VIEWPORT)
                for verb in ("arm", "disarm"):
                    button = viewer.get_by_role("button", name=verb, exact=True)
                    expect(button).to_be_disabled()
                    _click(viewer, button)  # a click on a disabled control sends nothing
                box = _scene_canvas_box(viewer)
                viewer.mouse.click(*_floor_to_screen(wire.xy() + CLICK_OFFSET, box))
                viewer.get_by_text("is a viewer (no operator token)").first.wait_for()
                viewer_context.close()

                # The operator: token in the GUI, then a click on the floor ~0.3 m from the robot.
                _, operator = _open(browser, url, VIEWPORT)
                _take_control(operator, up)
                expect(operator.get_by_role("button", name="arm", exact=True)).to_be_enabled()

                def hopping() -> bool:  # upright and in the air lately (a starved machine can make it fall)
                    recent = wire.truth[-200:]
                    return wire.status[-1].state == "RUNNING" and max(m.position[2] for m in recent) > 0.3

                wire.wait(hopping, 30.0, "the twin hopping (RUNNING, torso above 0.3 m) before the click")
                start = wire.xy()
                box = _scene_canvas_box(operator)
                operator.mouse.click(*_floor_to_screen(start + CLICK_OFFSET, box, *_browser_camera(operator)))
                wire.wait(lambda: len(wire.setpoints) >= 1, 60.0, "the operator's setpoint on Zenoh")
                with wire.lock:
                    sent = list(wire.setpoints)
                # One publisher, in order: had the viewer's earlier click gone out, it would have come first.
                assert [sp.source for sp in sent] == [f"dashboard:{OPERATOR}"], sent
                goal = np.array(sent[0].position)
                assert np.linalg.norm(goal - (start + CLICK_OFFSET)) < 0.15, (goal, start)  # it went where clicked
                d0 = float(np.linalg.norm(goal - start))
                # The service's verdict on this setpoint (MpcStats.setpoint_seq), not the dashboard's intention.
                operator.get_by_text(f"#{sent[0].seq} accepted hold at").first.wait_for()

                def closer() -> bool:
                    return float(np.linalg.norm(np.array(wire.truth[-1].position[:2]) - goal)) < 0.4 * d0

                wire.wait(closer, 120.0, f"the twin to close 60 % of the {d0:.2f} m to {goal.round(3)}")

                # The live dashboard, scene data in: the robot's state in the panel, robot, plan and target drawn.
                operator.get_by_text("ground contact").or_(operator.get_by_text("flight")).first.wait_for()
                close_notice = operator.locator(".mantine-Notification-closeButton")
                if close_notice.count():
                    _click(operator, close_notice.first)
                operator.wait_for_timeout(1000)  # the scene's fade-in; nothing is asserted on time
                shot = screenshot_path("dashboard-live.png")
                operator.screenshot(path=str(shot), timeout=2 * WAIT_MS)
                assert shot.stat().st_size > 20_000
                with wire.lock:
                    hopped = list(wire.truth)

                # E-STOP in the browser: the lowlevel goes to FAULT.
                with wire.lock:
                    seen = len(wire.status)

                def estopped() -> bool:
                    return any(s.state == "FAULT" and "estop" in s.reason for s in wire.status[seen:])

                _click(operator, operator.get_by_role("button", name="E-STOP"))
                wire.wait(estopped, 60.0, "lowlevel/status FAULT (estop) after the E-STOP click")
                operator.get_by_text("estop: ok").first.wait_for()
                _respawn_and_hop_again(operator, wire)
                _add_note(operator)
            finally:
                browser.close()
        with wire.lock:
            reasons = [s.reason for s in wire.status]
        # Nothing the viewer did reached the lowlevel: no arm / disarm request (the lowlevel names each one's
        # reason and sender in its transition), and the robot never fell before the E-STOP.
        by_viewer = [r for r in reasons if ("dashboard arm" in r or "dashboard disarm" in r) and OPERATOR not in r]
        assert not by_viewer and not [r for r in reasons if "viewer" in r], reasons
        max_tilt = max(tilt_angle_wxyz(np.asarray(m.quat_wxyz)) for m in hopped)
        assert math.degrees(max_tilt) < 60.0
    finally:
        up.stop()
    assert up.proc.returncode == 0, up.tail()
    notes = []
    for session_file in sorted(up.sessions_dir.glob("*.mcap")):
        report = subprocess.run(
            [sys.executable, "-m", "deploy.cli", "log", "report", str(session_file), "--json"],
            cwd=Path(__file__).resolve().parents[1],
            capture_output=True,
            text=True,
            timeout=600,
            check=True,
        )
        notes += json.loads(report.stdout)["notes"]
    # (a retried click may have added it twice, never anything else)
    assert notes and {(n["kind"], n["text"], n["name"]) for n in notes} == {("note", NOTE, OPERATOR)}, notes
