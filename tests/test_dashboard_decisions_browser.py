"""Issue 23 in a real headless Chromium: decisions not intentions, validated fields, views people expect.

The dashboard is fed by the synthetic hopper, whose ``mpc/stats`` carry the verdict of the
service's own setpoint rules (``Feeder(judge=...)``: ``service.settings`` of
``configs/service.toml``, the workspace ±5 m). The dashboard is given a wider workspace
(±60 m: a dashboard whose view of the box is not the service's), so the far target of the
issue, (50, −30), passes its fields and is refused by the service: the reason must show and
the reference must stay. It confirms motion as on the hardware profile (``confirm_motion``). Every check
waits for an outcome in the page, never for a duration.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from playwright.sync_api import expect
from support import CHROMIUM, browser_page, free_port

from core.params import Robot
from dashboard.app import DashboardApp
from dashboard.config import load_dashboard_config, tuning_defaults
from dashboard.fields import INVALID_MARK, Workspace
from dashboard.synthetic import Feeder
from deploy.zenoh_session import open_session
from service.settings import load_service_settings

TOKEN = "browser-operator-token"
ROBOT_ID = "decisionstest"
WAIT_MS = 20_000
WIDE = Workspace(x=(-60.0, 60.0), y=(-60.0, 60.0))

pytestmark = pytest.mark.skipif(
    not CHROMIUM.exists(), reason="Debian chromium not installed (apt-get install chromium); CI installs it"
)


@pytest.fixture(scope="module")
def stack(robot: Robot) -> Iterator[dict[str, Any]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    dash_session = open_session(endpoint=endpoint)
    feed_session = open_session(endpoint=endpoint)
    cfg = load_dashboard_config(port=free_port(), robot_id=ROBOT_ID, overrides=("confirm_motion=true",))
    app = DashboardApp(
        dash_session, cfg, robot, operator_token=TOKEN, tuning_values=tuning_defaults(cfg.tuning), workspace=WIDE
    )
    app.start()
    feeder = Feeder(
        feed_session, robot, ROBOT_ID, state_hz=60.0, plan_hz=20.0, status_hz=10.0,
        judge=load_service_settings().setpoints,
    ).start()  # fmt: skip
    try:
        yield {"app": app, "feeder": feeder}
    finally:
        feeder.stop()
        app.stop()
        feed_session.close()
        dash_session.close()


@pytest.fixture(scope="module")
def page(stack: dict[str, Any], tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    with browser_page(
        tmp_path_factory.mktemp("chromium"), stack["app"].url, {"width": 1600, "height": 950}, WAIT_MS
    ) as pg:
        pg.get_by_text("synthetic feed").first.wait_for()
        yield pg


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


def field(page: Any, label: str) -> Any:
    """The input next to the GUI label starting with ``label`` after the invalid mark if any (labels carry the
    field's range; "respawn x (m)" is another field than "x (m)")."""
    return page.locator(
        f"xpath=//label[starts-with(normalize-space(), '{label}')"
        f" or starts-with(normalize-space(), '{INVALID_MARK}{label}')]"
        "/ancestor::div[contains(@class,'mantine-Flex-root')][1]//input"
    )


def click(page: Any, locator: Any) -> None:
    """A real mouse click at the centre of ``locator`` (see tests/test_dashboard_browser.py)."""
    locator.wait_for()
    locator.scroll_into_view_if_needed()
    box = locator.bounding_box()
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)


def test_token_field_is_a_password_field(page: Any) -> None:
    token = field(page, "Operator token")
    expect(token).to_have_attribute("type", "password")
    token.fill(TOKEN)
    expect(token).to_have_attribute("type", "password")  # still masked with text in it
    unlock = page.get_by_role("button", name="Take control")
    expect(unlock).to_be_enabled()
    click(page, unlock)
    page.get_by_text("you hold control").wait_for()
    expect(field(page, "Operator token")).to_have_attribute("type", "password")  # re-rendered: still masked


def test_invalid_fields_are_marked_disable_send_and_are_all_reported(page: Any) -> None:
    send = page.get_by_role("button", name="Send target")
    expect(send).to_be_enabled()
    field(page, "x (m)").fill("abc")
    expect(send).to_be_disabled()
    page.get_by_text(f"{INVALID_MARK}x (m)").first.wait_for()  # the field is marked
    page.get_by_text("x (m): 'abc' is not a number").first.wait_for()
    field(page, "x (m)").fill("")
    page.get_by_text("x (m): empty").first.wait_for()
    expect(send).to_be_disabled()
    field(page, "x (m)").fill("1e3")  # a number input made this 13; here it is 1000, outside the box
    page.get_by_text("x (m) = 1000 is outside [-60, 60]").first.wait_for()
    expect(send).to_be_disabled()
    field(page, "x (m)").fill("0")
    expect(send).to_be_enabled()
    # Trajectory size −1 and period 0: both reported, the displayed text is what the error names.
    send_traj = page.get_by_role("button", name="Send trajectory")
    field(page, "size (m)").fill("-1")
    field(page, "period (s)").fill("0")
    page.get_by_text("size (m) = -1 is outside (0, 10]").first.wait_for()
    page.get_by_text("period (s) = 0 is outside ≥ 1.64").first.wait_for()
    expect(send_traj).to_be_disabled()
    expect(field(page, "size (m)")).to_have_value("-1")
    field(page, "size (m)").fill("0.5")
    field(page, "period (s)").fill("20")
    expect(send_traj).to_be_enabled()


def test_far_target_is_refused_with_the_reason_and_the_reference_stays(page: Any, stack: dict[str, Any]) -> None:
    app: DashboardApp = stack["app"]
    field(page, "x (m)").fill("1")
    field(page, "y (m)").fill("-0.5")
    click(page, page.get_by_role("button", name="Send target"))
    page.get_by_text("accepted hold at (1.00, -0.50)").first.wait_for()
    accepted = app.decisions.accepted
    assert accepted is not None and accepted.position == (1.0, -0.5)
    np.testing.assert_allclose(app.reference_visual.target.position[:2], (1.0, -0.5))
    field(page, "x (m)").fill("50")
    field(page, "y (m)").fill("-30")
    click(page, page.get_by_role("button", name="Send target"))
    page.get_by_text("refused: x = 50.000 m outside the workspace").first.wait_for()
    far = app.decisions.last
    assert far is not None and far.position == (50.0, -30.0)
    assert app.decisions.outcome(far.seq)[0] == "refused"
    # The reference is still the accepted target: the marker did not move, the plotted reference neither.
    assert app.decisions.accepted == accepted
    page.get_by_text(f"follows: #{accepted.seq} hold at (1.00, -0.50)").first.wait_for()
    np.testing.assert_allclose(app.reference_visual.target.position[:2], (1.0, -0.5))
    x_ref = app.windows["position"].columns()[2]
    assert x_ref[-1] == pytest.approx(1.0)


def test_negative_wheel_speed_ticks_keep_their_minus_sign(page: Any) -> None:
    click(page, page.get_by_text("Wheels", exact=True))
    # Every y tick label of the wheel-speed plot fits in its axis (uPlot right-aligns it to the ticks: a label
    # wider than the room left of them loses its minus sign), and some are negative (the speeds are scaled).
    page.wait_for_function(
        """() => Object.values(window.__viserTestpoints?.uplots ?? {}).some(tp =>
             (tp.chart.root.querySelector('.u-title')?.textContent ?? '').startsWith('wheel speeds')
             && (tp.chart.axes[1]._values ?? []).some(v => v.startsWith('-')))"""
    )
    fits = page.evaluate(
        """() => {
          const tp = Object.values(window.__viserTestpoints.uplots).find(tp =>
            (tp.chart.root.querySelector('.u-title')?.textContent ?? '').startsWith('wheel speeds'));
          const axis = tp.chart.axes[1];
          const ctx = document.createElement('canvas').getContext('2d');
          ctx.font = axis.font[0];
          const room = axis._size - axis.ticks.size - axis.gap;
          return axis._values.map(v => [v, ctx.measureText(v).width <= room]);
        }"""
    )
    assert any(v.startswith("-") for v, _ in fits)
    assert all(ok for _, ok in fits), fits
    legend = page.get_by_text("ω1").first  # live legend: the newest value, not uPlot's "--"
    expect(legend).not_to_contain_text("--")
    click(page, page.get_by_text("Tracking", exact=True))


def test_camera_follows_the_robot(page: Any, stack: dict[str, Any]) -> None:
    """The browser's own camera target (three.js camera-controls) moves with the torso's xy."""
    app: DashboardApp = stack["app"]

    def target_xy() -> tuple[float, float]:
        _, (x, y, _z) = page.evaluate(CAMERA_JS)
        return float(x), float(y)

    def robot_xy() -> np.ndarray:
        state = app.telemetry.message("state")
        return np.asarray(state.position[:2])

    # The synthetic torso drifts on a 0.3 m circle about the origin; the camera starts looking at the origin.
    page.wait_for_function("() => window.__viserMutable?.cameraControl != null")
    _position, target = page.evaluate(CAMERA_JS)
    assert target[2] == pytest.approx(0.3, abs=0.05)  # world frame (+z up): it looks at hop height
    deadline_checks = 0
    while True:
        t = np.asarray(target_xy())
        if np.linalg.norm(t) > 0.2 and np.linalg.norm(t - robot_xy()) < 0.12:
            break
        deadline_checks += 1
        assert deadline_checks < 400, f"camera target {t} never followed the robot at {robot_xy()}"
        page.wait_for_timeout(50)


def test_flip_asks_for_a_confirmation_when_the_dashboard_confirms_motion(page: Any, stack: dict[str, Any]) -> None:
    app: DashboardApp = stack["app"]
    assert app.confirm_motion
    field(page, "x (m)").fill("0.5")
    field(page, "y (m)").fill("0")
    before = app.decisions.last
    flip = page.get_by_role("button", name="Flip", exact=True)
    click(page, flip)
    page.get_by_text("pitch flip at (0.5, 0) in 1 s").first.wait_for()  # what will move, before it is sent
    click(page, page.get_by_role("button", name="Cancel"))
    page.get_by_text("not sent: cancelled").first.wait_for()
    assert app.decisions.last == before  # nothing was published
    click(page, flip)
    click(page, page.get_by_role("button", name="Confirm"))
    page.get_by_text("accepted flip at (0.50, 0.00)").first.wait_for()
    sent = app.decisions.last
    assert sent is not None and sent != before and sent.trajectory is not None and sent.trajectory.kind == "flip"
