"""The dashboard's pure parts: field parsing, the workspace check, verdict matching, attitude unwrapping,
the follow camera's step, the live legend and the escaping of wire text."""

from __future__ import annotations

import itertools
import math

import msgspec
import numpy as np
import pytest

from core.feasibility import TRAJECTORY_PERIOD_MIN_S
from core.messages import AuditEntry, DriveStatus, Fault, LowlevelStatus, MpcStats, ReplayStatus, Setpoint
from core.params import Robot
from core.so3 import quat_from_rpy_wxyz
from dashboard import panels
from dashboard.config import load_dashboard_config
from dashboard.decisions import WAITING, Decisions
from dashboard.fields import FieldSpec, Workspace, operator_fields, parse_fields
from dashboard.history import Window
from dashboard.plots import (
    HEADING_TILT_MAX_DEG,
    Attitude,
    PlotSpec,
    Series,
    Unwrapper,
    heading_rad,
    legend_text,
    tilt_deg,
)
from dashboard.replay_view import ReplayEvents, session_position
from dashboard.synthetic import Hopper
from dashboard.views import follow_step, workspace_segments
from service.settings import load_service_settings

BOX = Workspace(x=(-5.0, 5.0), y=(-4.0, 3.0))


def test_a_field_parses_what_it_shows_and_names_the_field_text_and_range() -> None:
    x = FieldSpec("x (m)", -5.0, 5.0)
    assert x.parse("1e0") == (1.0, None) and x.parse(" -2.5 ") == (-2.5, None)
    assert x.label == "x (m) [-5, 5]"
    assert x.parse("abc") == (None, "x (m): 'abc' is not a number; enter a number in [-5, 5]")
    assert x.parse("") == (None, "x (m): empty; enter a number in [-5, 5]")
    assert x.parse("1e3") == (None, "x (m) = 1000 is outside [-5, 5]")  # not 13
    assert x.parse("nan")[1] == "x (m): 'nan' is not finite; enter a number in [-5, 5]"
    size = FieldSpec("size (m)", 0.0, 10.0, lo_open=True)
    assert size.parse("0")[1] == "size (m) = 0 is outside (0, 10]" and size.parse("10") == (10.0, None)
    period = FieldSpec("period (s)", 1.64, math.inf)
    assert period.bounds == "≥ 1.64" and period.parse("0")[1] == "period (s) = 0 is outside ≥ 1.64"


def test_every_bad_field_is_reported_not_only_the_first() -> None:
    specs = operator_fields(BOX)
    values, errors = parse_fields(specs, {"x": "abc", "y": "1", "size": "-1", "period": "0", "at": "", "height": "x"})
    assert values == {"y": 1.0}
    assert set(errors) == {"x", "size", "period", "at", "height"}
    assert errors["size"] == "size (m) = -1 is outside (0, 10]"
    assert errors["period"].startswith("period (s) = 0 is outside ≥ ")


def test_field_bounds_are_the_services() -> None:
    sp = load_service_settings().setpoints
    specs = operator_fields(Workspace.from_service_settings())
    assert (specs["x"].lo, specs["x"].hi) == tuple(sp.workspace_x)
    assert (specs["y"].lo, specs["y"].hi) == tuple(sp.workspace_y)
    assert specs["period"].lo == pytest.approx(TRAJECTORY_PERIOD_MIN_S, abs=0.005)


def test_workspace_refuses_outside_the_box_with_the_reason() -> None:
    assert BOX.refusal(4.9, -3.9) is None
    assert BOX.refusal(50.0, -30.0) == "x = 50.00 m is outside the workspace [-5, 5] m (configs/service.toml)"
    assert BOX.refusal(0.0, 3.5) == "y = 3.50 m is outside the workspace [-4, 3] m (configs/service.toml)"
    assert BOX.refusal(4.0, 0.0, reach=1.5) is not None and BOX.refusal(3.0, 0.0, reach=1.5) is None
    segments = workspace_segments(BOX, 0.3)
    assert segments.shape == (12, 2, 3)
    assert segments[..., 0].min() == -5.0 and segments[..., 1].max() == 3.0 and segments[..., 2].max() == 0.3


def _stats(status: str, seq: int) -> MpcStats:
    return MpcStats(solve_ms=1.0, status="solved", setpoint_status=status, setpoint_seq=seq)


def test_verdicts_are_matched_to_their_setpoint_and_only_an_accepted_one_is_the_reference() -> None:
    decisions = Decisions(timeout_s=2.0)
    near = Setpoint(seq=7, position=(1.0, -0.5))
    decisions.sent(near, now=100.0)
    assert decisions.outcome(now=100.5) == ("waiting", f"#7 hold at (1.00, -0.50): {WAITING}")
    assert decisions.observe(_stats("accepted hold at (0.00, 0.00)", 3)) is None  # another setpoint's
    assert decisions.accepted is None
    decisions.observe(_stats("accepted hold at (1.00, -0.50)", 7))
    assert decisions.accepted == near and decisions.outcome()[0] == "accepted"
    far = Setpoint(seq=8, position=(50.0, -30.0))
    decisions.sent(far, now=101.0)
    decisions.observe(_stats("accepted hold at (1.00, -0.50)", 7))  # stats still about #7: #8 waits
    assert decisions.outcome(now=101.1)[0] == "waiting"
    decisions.observe(_stats("refused: x = 50.000 m outside the workspace [-5.0, 5.0] m", 8))
    kind, text = decisions.outcome()
    assert kind == "refused" and "x = 50.000 m outside the workspace" in text
    assert decisions.accepted == near  # the reference does not move
    assert decisions.outcome(7)[0] == "accepted"
    other = Setpoint(seq=900, position=(0.3, 0.3), source="dashboard:someone else")
    decisions.seen(other)
    decisions.observe(_stats("accepted hold at (0.30, 0.30)", 900))
    assert decisions.accepted == other


def test_no_verdict_within_the_timeout_says_the_service_did_not_answer() -> None:
    decisions = Decisions(timeout_s=2.0)
    decisions.sent(Setpoint(seq=1, position=(0.0, 0.0)), now=10.0)
    assert decisions.outcome(now=11.9)[0] == "waiting"
    kind, text = decisions.outcome(now=12.1)
    assert kind == "unanswered" and "did not answer within 2 s" in text and "archer status" in text


def test_tilt_and_heading_of_quaternions() -> None:
    assert tilt_deg((1.0, 0.0, 0.0, 0.0)) == 0.0
    assert tilt_deg(quat_from_rpy_wxyz(*np.radians([0.0, 30.0, 77.0]))) == pytest.approx(30.0)
    assert tilt_deg(quat_from_rpy_wxyz(*np.radians([180.0, 0.0, 0.0]))) == pytest.approx(180.0)
    assert math.degrees(heading_rad(quat_from_rpy_wxyz(*np.radians([0.0, 0.0, 170.0])))) == pytest.approx(170.0)


def test_unwrapping_removes_the_360_jumps() -> None:
    unwrap = Unwrapper()
    wrapped = [math.remainder(a, 2 * math.pi) for a in np.linspace(0.0, 3 * 2 * math.pi, 200)]
    assert max(abs(b - a) for a, b in itertools.pairwise(wrapped)) > math.pi  # it jumps
    out = [unwrap(a) for a in wrapped]
    assert out[-1] == pytest.approx(3 * 2 * math.pi) and max(np.diff(out)) < 0.2


def test_attitude_through_a_flip_has_no_jumps_and_holds_the_heading_upside_down() -> None:
    """A full pitch flip: Euler roll / yaw jump by 180° at pitch 90°; tilt goes 0 → 180 → 0 smoothly, the
    heading stays put (held while tilted past HEADING_TILT_MAX_DEG)."""
    attitude = Attitude()
    rows = [attitude(quat_from_rpy_wxyz(0.0, p, 0.3)) for p in np.linspace(0.0, 2 * math.pi, 181)]
    tilts = np.array([r[0] for r in rows])
    headings = np.array([r[1] for r in rows])
    assert tilts.max() == pytest.approx(180.0, abs=1.5) and np.abs(np.diff(tilts)).max() < 3.0
    assert np.abs(headings - math.degrees(0.3)).max() < 1e-6
    assert HEADING_TILT_MAX_DEG < 180.0


def test_follow_step_is_a_first_order_lag() -> None:
    assert follow_step((0.0, 0.0), (1.0, -2.0), 0.0) == (0.0, 0.0)
    x, y = follow_step((0.0, 0.0), (1.0, -2.0), 0.4)
    assert x == pytest.approx(1.0 - math.exp(-1.0)) and y == pytest.approx(-2.0 * (1.0 - math.exp(-1.0)))
    assert follow_step((0.0, 0.0), (1.0, -2.0), 100.0) == pytest.approx((1.0, -2.0))


def test_live_legend_shows_the_newest_values_not_dashes() -> None:
    spec = PlotSpec("w", "wheels", (Series("ω1", "#f00"), Series("ω2", "#0f0"), Series("+max", "#888", True, False)))
    window = Window(3, 8, 10.0)
    assert "—" in legend_text(spec, window)
    window.append(0.0, (1.0, 2.0, 9.0))
    window.append(0.1, (-31.0, 2.5, 9.0))
    text = legend_text(spec, window)
    assert "ω1 **-31.00**" in text and "ω2 **2.50**" in text and "+max" not in text


def test_wire_text_is_escaped_before_markdown(robot: Robot) -> None:
    status = msgspec.structs.replace(Hopper(robot).status(1.0), reason="<img src=x onerror=alert(1)> `x`")
    text = panels.supervisor_text(status)
    assert "<img" not in text and "&lt;img" in text and "`x`" not in text
    assert "<b>" not in panels.mpc_text(MpcStats(solve_ms=1.0, status="<b>solved</b>"))
    # inline code of a wire string is HTML <code> (a markdown code span would show "&lt;b&gt;" as typed)
    assert "<code>&lt;b&gt;solved&lt;/b&gt;</code>" in panels.mpc_text(MpcStats(solve_ms=1.0, status="<b>solved</b>"))


def test_motion_is_confirmed_on_the_hardware_limits_or_when_configured() -> None:
    assert not load_dashboard_config().confirms_motion  # sim, as configs/dashboard.toml ships
    assert load_dashboard_config(overrides=("limits=hardware",)).confirms_motion
    assert load_dashboard_config(overrides=("confirm_motion=true",)).confirms_motion


def _status(**fields: object) -> LowlevelStatus:
    base = {"t": 12.0, "state": "FAULT", "backend": "twin", "loop_period_ms_p50": 1.0, "loop_period_ms_p99": 1.0}
    return LowlevelStatus(
        **{**base, "loop_period_ms_max": 1.0, "wheel_torques": (0.0, 0.0, 0.0), "foot_force": 0.0, **fields}
    )


def test_health_shows_a_row_per_drive_with_its_telemetry() -> None:
    drives = (
        DriveStatus(
            node=1,
            state="OPERATION_ENABLED",
            statusword=0x0637,
            current_a=6.024,
            dc_bus_v=48.0,
            temperature_c=25.3,
            following_error=-102,
        ),
        DriveStatus(
            node=4,
            state="<b>FAULT</b>",
            statusword=0x0008,
            last_emcy=0x3120,
            last_emcy_t=2.5,
            dc_bus_v=30.0,
            temperature_c=41.25,
        ),
    )
    rows = [line for line in panels.drives_text(_status(drives=drives)).splitlines() if line.startswith("| ")]
    assert rows[0].startswith("| node | state | statusword | current (A) | temperature (°C) | DC bus (V) |")
    assert rows[1] == "| 1 | OPERATION_ENABLED | 0x0637 | 6.02 | 25.3 | 48.0 | -102 | — |"
    assert rows[2] == "| 4 | &lt;b&gt;FAULT&lt;/b&gt; | 0x0008 | 0.00 | 41.2 | 30.0 | 0 | 0x3120 at 2.500 s |"


def test_health_lists_a_repeated_fault_once_with_its_count_and_first_and_last_time() -> None:
    """A fault storm (the supervisor's one entry counting 1200 repeats) is one row of Health, not 1200."""
    storm = Fault(t=3.5, code="tilt_limit", message="tilt 90° | beyond 60°", count=1200, first_t=3.5, last_t=9.75)
    text = panels.faults_text(_status(faults=(storm, Fault(t=1.0, code="estop", message="<b>e</b>"))))
    rows = [line for line in text.splitlines() if line.startswith("| <code>")]
    assert len(rows) == 2
    assert rows[0] == "| <code>tilt_limit</code> | 1200 | 3.500 | 9.750 | tilt 90° &#124; beyond 60° |"
    assert "&lt;b&gt;e&lt;/b&gt;" in rows[1] and "<b>" not in text


def test_the_audit_list_says_who_did_what_when_and_the_result_newest_first() -> None:
    audit = (
        AuditEntry(t=1.25, verb="arm", operator="ana", ok=True, reason="armed"),
        AuditEntry(t=2.5, verb="respawn", operator="<script>", ok=False, reason="respawn moves a simulated robot"),
    )
    text = panels.audit_text(_status(audit=audit))
    rows = [line for line in text.splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert rows == [
        "| 2.500 | <code>respawn</code> | &lt;script&gt; | **refused**: respawn moves a simulated robot |",
        "| 1.250 | <code>arm</code> | ana | ok: armed |",
    ]
    assert panels.audit_text(None).endswith("none yet")


def test_the_fall_hint_shows_only_after_a_tilt_fault_of_the_twin() -> None:
    tilt = (Fault(t=3.0, code="tilt_limit", message="tilt 90°"),)
    assert panels.fall_hint(_status(faults=tilt)) == f"**{panels.FALL_HINT}**"
    assert panels.fall_hint(_status(faults=tilt, backend="canopen")) == ""
    assert panels.fall_hint(_status(faults=(Fault(t=3.0, code="estop"),))) == ""
    assert panels.fall_hint(_status(faults=tilt, state="IDLE")) == ""
    assert panels.fall_hint(None) == ""


def test_replay_events_are_state_changes_and_new_setpoints_once_each_at_their_position() -> None:
    events = ReplayEvents()
    assert events.observe_status(_status(state="RUNNING", reason="fresh plan"), 1.0) is not None
    assert events.observe_status(_status(state="RUNNING", reason="fresh plan"), 1.1) is None  # no change
    assert events.observe_status(_status(state="FAULT", reason="estop: dashboard estop"), 7.25) is not None
    sp = Setpoint(position=(0.5, -0.25), seq=3)
    assert events.observe_setpoint(sp, 3.0) is not None and events.observe_setpoint(sp, 3.1) is None
    # the loop comes round: the same events at the same positions are not listed twice
    assert events.observe_status(_status(state="RUNNING", reason="fresh plan"), 1.05) is None
    assert [(e.position_s, e.label) for e in events.newest()] == [
        (1.0, "RUNNING — fresh plan"),
        (3.0, "setpoint #3 hold (0.50, -0.25)"),
        (7.25, "FAULT — estop: dashboard estop"),
    ]


def test_the_replay_position_advances_with_the_status_age_at_its_speed_and_stays_in_the_session() -> None:
    playing = ReplayStatus(source="a.mcap", robot_id="r", position=2.0, duration=10.0, playing=True, speed=2.0)
    assert session_position(playing, 0.5) == 3.0
    assert session_position(playing, 100.0) == 10.0
    paused = msgspec.structs.replace(playing, playing=False)
    assert session_position(paused, 5.0) == 2.0
