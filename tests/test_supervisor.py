"""The lowlevel safety state machine: every legal and illegal transition, deadlines on an injected clock."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import numpy as np
import pytest

from core import trajectory
from core.messages import (
    FAULTS_MAX,
    NAME_MAX,
    PAYLOAD_BYTES_MAX,
    SUPERVISOR_STATES,
    TEXT_MAX,
    Fault,
    LowlevelStatus,
    Mode,
    Plan,
    Trajectory,
    decode,
    encode,
)
from core.params import Robot
from lowlevel.backends import open_backend
from lowlevel.config import load_lowlevel_config
from lowlevel.errors import LowlevelConfigError
from lowlevel.loop import LowlevelLoop
from lowlevel.supervisor import (
    ARMED,
    ESTOP_CODE,
    FAULT,
    IDLE,
    RUNNING,
    SAFE,
    TILT_CODE,
    Supervisor,
    SupervisorConfig,
    Transition,
    tilt_from_reference_rad,
)

DEADLINE = 0.03
TIMEOUT = 1.0


def make(state: str, *, auto_resume: bool = False, t: float = 0.0) -> Supervisor:
    """A supervisor driven into ``state`` through the nominal path, the last transition at ``t``."""
    sup = Supervisor(SupervisorConfig(plan_deadline=DEADLINE, safe_timeout=TIMEOUT, auto_resume=auto_resume), t0=t)
    if state == IDLE:
        return sup
    if state == FAULT:
        sup.fault(t, "drive", "node 1 over-current")
        return sup
    assert sup.arm(t).ok
    if state in (RUNNING, SAFE):
        assert sup.plan_received(t, plan_t=t, deadline=t + 1.0) is not None
    if state == SAFE:
        assert sup.service_lost(t) is not None
    assert sup.state == state
    return sup


def test_starts_idle_with_drives_disabled() -> None:
    sup = Supervisor()
    assert sup.state == IDLE
    assert not sup.output.torque_enabled
    assert sup.transitions == ()
    assert sup.faults == ()


# --------------------------------------------------------------------------- commands


@pytest.mark.parametrize(
    ("state", "ok", "after", "reason"),
    [
        (IDLE, True, ARMED, "armed"),
        (ARMED, False, ARMED, "cannot arm: already ARMED"),
        (RUNNING, False, RUNNING, "cannot arm: already RUNNING"),
        (SAFE, False, SAFE, "cannot arm from SAFE: disarm first (or wait for the safe timeout)"),
        (FAULT, False, FAULT, "cannot arm from FAULT: reset first"),
    ],
)
def test_arm(state: str, ok: bool, after: str, reason: str) -> None:
    sup = make(state)
    before = len(sup.transitions)
    result = sup.arm(1.0)
    assert (result.ok, result.state, result.reason) == (ok, after, reason)
    assert sup.state == after
    assert len(sup.transitions) == before + (1 if ok else 0)
    assert (result.transition is not None) == ok


@pytest.mark.parametrize(
    ("state", "ok", "after", "changed"),
    [
        (IDLE, True, IDLE, False),
        (ARMED, True, IDLE, True),
        (RUNNING, True, IDLE, True),
        (SAFE, True, IDLE, True),
        (FAULT, False, FAULT, False),
    ],
)
def test_disarm(state: str, ok: bool, after: str, changed: bool) -> None:
    sup = make(state)
    result = sup.disarm(1.0, "operator")
    assert (result.ok, result.state) == (ok, after)
    assert (result.transition is not None) == changed
    if changed:
        assert result.transition == Transition(1.0, state, IDLE, "disarmed: operator")  # type: ignore[arg-type]
    if not ok:
        assert result.reason == "cannot disarm from FAULT: it is latched, reset instead"


@pytest.mark.parametrize("state", SUPERVISOR_STATES)
def test_reset_only_from_fault(state: str) -> None:
    sup = make(state)
    result = sup.reset(1.0)
    if state == FAULT:
        assert result.ok
        assert sup.state == IDLE
        assert sup.transitions[-1] == Transition(1.0, FAULT, IDLE, "fault reset")
    else:
        assert not result.ok
        assert result.reason == f"cannot reset from {state}: reset only clears FAULT"
        assert sup.state == state


@pytest.mark.parametrize("state", SUPERVISOR_STATES)
def test_estop_from_every_state(state: str) -> None:
    sup = make(state)
    result = sup.estop(2.0, "button")
    assert result.ok
    assert sup.state == FAULT
    assert sup.output.quick_stop
    assert not sup.output.torque_enabled
    assert sup.faults[-1] == Fault(t=2.0, code=ESTOP_CODE, message="emergency stop: button")
    if state == FAULT:
        assert result.transition is None
        assert result.reason == "already FAULT (e-stop recorded)"
    else:
        assert result.transition == Transition(2.0, state, FAULT, "estop: emergency stop: button")  # type: ignore[arg-type]


def test_fault_is_latched_until_reset() -> None:
    sup = make(RUNNING)
    assert sup.fault(1.0, "imu", "no sample for 20 ms") == Transition(1.0, RUNNING, FAULT, "imu: no sample for 20 ms")
    # nothing but reset leaves FAULT: plans, ticks, timeouts, arm, disarm
    assert sup.plan_received(1.1, plan_t=1.1, deadline=2.0) is None
    assert sup.tick(100.0) is None
    assert not sup.arm(100.0).ok
    assert not sup.disarm(100.0).ok
    assert sup.state == FAULT
    assert sup.reset(101.0).ok
    assert sup.state == IDLE
    # arming again is a separate command, and the old plan does not count
    assert sup.arm(102.0).ok
    assert sup.plan_deadline is None
    assert sup.tick(103.0) is None
    assert sup.state == ARMED


@pytest.mark.parametrize("state", SUPERVISOR_STATES)
def test_fault_from_every_state(state: str) -> None:
    sup = make(state)
    transition = sup.fault(3.0, "limit", "wheel 2 speed")
    assert sup.state == FAULT
    assert (transition is None) == (state == FAULT)
    assert sup.faults[-1] == Fault(t=3.0, code="limit", message="wheel 2 speed")


# --------------------------------------------------------------------------- plans and deadlines


def test_running_plan_stale_safe_then_idle_chain() -> None:
    sup = make(ARMED, t=0.0)
    assert sup.plan_received(0.010, plan_t=0.005, deadline=0.100) == Transition(
        0.010, ARMED, RUNNING, "fresh plan: tracking"
    )
    # effective deadline: min(plan deadline, plan_t + plan_deadline)
    assert sup.plan_deadline == pytest.approx(0.005 + DEADLINE)
    assert sup.tick(0.020) is None
    assert sup.tick(0.005 + DEADLINE) is None  # at the deadline the plan is still usable
    stale = sup.tick(0.036)
    assert stale is not None
    assert (stale.from_state, stale.to_state) == (RUNNING, SAFE)
    assert stale.reason.startswith("plan stale:")
    assert sup.output.attitude_hold and not sup.output.track_plan and sup.output.torque_enabled
    assert sup.tick(0.036 + TIMEOUT) is None  # not more than the timeout yet
    assert sup.state == SAFE
    timeout = sup.tick(0.036 + TIMEOUT + 1e-6)
    assert timeout == Transition(0.036 + TIMEOUT + 1e-6, SAFE, IDLE, "safe timeout: disarmed after 1 s in SAFE")
    assert not sup.output.torque_enabled
    assert [(tr.from_state, tr.to_state) for tr in sup.transitions] == [
        (IDLE, ARMED),
        (ARMED, RUNNING),
        (RUNNING, SAFE),
        (SAFE, IDLE),
    ]


def test_plan_own_deadline_wins_when_earlier() -> None:
    sup = make(ARMED)
    sup.plan_received(0.0, plan_t=0.0, deadline=0.010)
    assert sup.plan_deadline == pytest.approx(0.010)
    assert sup.tick(0.011) is not None
    assert sup.state == SAFE


def test_fresh_plans_keep_running() -> None:
    sup = make(ARMED)
    for k in range(100):
        t = 0.01 * k
        sup.plan_received(t, plan_t=t, deadline=t + 0.02)
        assert sup.tick(t + 0.005) is None
    assert sup.state == RUNNING
    assert len(sup.transitions) == 2


def test_stale_plan_does_not_start_or_extend() -> None:
    sup = make(ARMED)
    assert sup.plan_received(1.0, plan_t=0.0, deadline=5.0) is None  # older than plan_deadline
    assert sup.plan_received(1.0, plan_t=0.99, deadline=0.999) is None  # past its own deadline
    assert sup.state == ARMED
    sup.plan_received(1.0, plan_t=1.0, deadline=2.0)
    assert sup.state == RUNNING
    deadline = sup.plan_deadline
    assert sup.plan_received(1.02, plan_t=0.5, deadline=2.0) is None
    assert sup.plan_deadline == deadline


@pytest.mark.parametrize("state", [IDLE, FAULT])
def test_plans_ignored_when_disarmed(state: str) -> None:
    sup = make(state)
    assert sup.plan_received(0.0, plan_t=0.0, deadline=1.0) is None
    assert sup.plan_deadline is None
    assert sup.state == state


def test_safe_without_auto_resume_stays_safe_and_disarms() -> None:
    sup = make(SAFE, t=0.0)
    assert sup.plan_received(0.5, plan_t=0.5, deadline=1.0) is None
    assert sup.state == SAFE
    assert sup.tick(0.5) is None
    assert sup.tick(TIMEOUT + 0.1) is not None
    assert sup.state == IDLE


def test_safe_with_auto_resume_resumes_on_fresh_plan() -> None:
    sup = make(SAFE, auto_resume=True, t=0.0)
    assert sup.plan_received(0.5, plan_t=0.0, deadline=1.0) is None  # stale: no resume
    resumed = sup.plan_received(0.5, plan_t=0.5, deadline=1.0)
    assert resumed is not None
    assert (resumed.from_state, resumed.to_state) == (SAFE, RUNNING)
    assert sup.output.track_plan


def test_invalid_plan_goes_safe_only_from_running() -> None:
    for state in SUPERVISOR_STATES:
        sup = make(state)
        transition = sup.plan_invalid(1.0, "non-finite input")
        if state == RUNNING:
            assert transition == Transition(1.0, RUNNING, SAFE, "invalid plan: non-finite input")
        else:
            assert transition is None
            assert sup.state == state


def test_service_lost_goes_safe_only_from_running() -> None:
    for state in SUPERVISOR_STATES:
        sup = make(state)
        transition = sup.service_lost(1.0)
        assert (transition is not None) == (state == RUNNING)
        assert sup.state == (SAFE if state == RUNNING else state)


@pytest.mark.parametrize("state", [IDLE, ARMED, FAULT])
def test_tick_changes_nothing_without_a_deadline(state: str) -> None:
    sup = make(state)
    assert sup.tick(1e6) is None
    assert sup.state == state


# --------------------------------------------------------------------------- outputs, history, publishing


def test_outputs_per_state() -> None:
    expected = {
        IDLE: (False, False, False, False),
        ARMED: (True, False, False, False),
        RUNNING: (True, True, False, False),
        SAFE: (True, False, True, False),
        FAULT: (False, False, False, True),
    }
    for state, flags in expected.items():
        out = make(state).output
        assert (out.torque_enabled, out.track_plan, out.attitude_hold, out.quick_stop) == flags


OPERATIONS: tuple[Callable[[Supervisor, float], object], ...] = (
    lambda sup, t: sup.arm(t),
    lambda sup, t: sup.disarm(t),
    lambda sup, t: sup.reset(t),
    lambda sup, t: sup.estop(t),
    lambda sup, t: sup.plan_received(t, plan_t=t, deadline=t + 0.01),
    lambda sup, t: sup.plan_invalid(t, "bad"),
    lambda sup, t: sup.tick(t),
    lambda sup, t: sup.service_lost(t),
    lambda sup, t: sup.fault(t, "drive"),
)


def test_torque_never_enabled_in_idle_or_fault_under_any_sequence() -> None:
    """Every sequence of 4 commands / events from IDLE: the outputs always match the state."""
    for sequence in itertools.product(OPERATIONS, repeat=4):
        sup = Supervisor(SupervisorConfig(plan_deadline=DEADLINE, safe_timeout=TIMEOUT))
        t = 0.0
        for operation in sequence:
            t += 0.6
            operation(sup, t)
            if sup.state in (IDLE, FAULT):
                assert not sup.output.torque_enabled
                assert not sup.output.track_plan and not sup.output.attitude_hold
            assert sup.output.quick_stop == (sup.state == FAULT)
        # the history is consistent: each transition starts where the previous one ended
        states = [IDLE] + [tr.to_state for tr in sup.transitions]
        assert all(tr.from_state == states[i] for i, tr in enumerate(sup.transitions))


def test_take_transitions_returns_each_once_and_status_accepts_them() -> None:
    sup = make(RUNNING)
    first = sup.take_transitions()
    assert [tr.to_state for tr in first] == [ARMED, RUNNING]
    assert sup.take_transitions() == ()
    sup.estop(1.0)
    (last,) = sup.take_transitions()
    status = LowlevelStatus(
        t=last.t,
        state=sup.state,
        reason=sup.reason,
        backend="twin",
        loop_period_ms_p50=1.0,
        loop_period_ms_p99=1.0,
        loop_period_ms_max=1.0,
        wheel_torques=(0.0, 0.0, 0.0),
        foot_force=0.0,
        faults=sup.faults,
    )
    assert status.state == FAULT
    assert status.reason == "estop: emergency stop"


def test_histories_are_bounded() -> None:
    """The newest ``max_faults`` faults are kept; ``reset`` clears them (it used to keep them: now cleared).
    Distinct codes: a repeat of the same code and message is counted in one entry (the next test)."""
    sup = Supervisor(SupervisorConfig(max_faults=3, max_transitions=4))
    for k in range(10):
        sup.fault(float(k), f"drive_{k}", f"#{k}")
    assert [f.message for f in sup.faults] == ["#7", "#8", "#9"]
    for k in range(10):
        sup.reset(float(k) + 0.5)
        sup.fault(float(k) + 0.6, f"drive_{k}", f"#{k}")
    assert [f.message for f in sup.faults] == ["#9"]
    assert len(sup.transitions) == 4
    assert sup.transitions[-1].to_state == FAULT


def test_a_fault_repeated_every_cycle_is_one_entry_with_its_count_and_times() -> None:
    """A 10 s tilt storm at 1 kHz (the message's numbers change as the robot falls) is one fault with
    count 10 000, its first and last robot times and the latest message; another fault in the storm is
    its own entry; a repeat makes its entry the newest; reset clears the count."""
    sup = Supervisor(SupervisorConfig(max_faults=4))
    upright, fallen = (1.0, 0.0, 0.0, 0.0), (math.cos(0.6), math.sin(0.6), 0.0, 0.0)
    sup.check_tilt(0.0, upright)
    for k in range(10_000):
        t = 1.0 + k * 1e-3
        angle = 0.6 + 0.4 * k / 10_000  # half-angle: the tilt grows from 69° to 115°
        sup.check_tilt(t, (math.cos(angle), math.sin(angle), 0.0, 0.0))
        if k == 5_000:
            sup.fault(t, "drive_emcy", "node 2: over-current 12.5 A")
    assert sup.state == FAULT
    tilt = [f for f in sup.faults if f.code == TILT_CODE]
    assert len(sup.faults) == 2 and len(tilt) == 1
    (fault,) = tilt
    assert fault.count == 10_000 and fault.t == fault.first_t == 1.0
    assert fault.last_t == pytest.approx(1.0 + 9_999e-3)
    assert fault.message.startswith("tilt 115°") and sup.faults[-1] is fault  # the latest message, the newest
    assert decode(encode(_status(sup)), LowlevelStatus).faults == sup.faults
    sup.fault(20.0, "drive_emcy", "node 2: over-current 13 A")
    assert [(f.code, f.count) for f in sup.faults] == [(TILT_CODE, 10_000), ("drive_emcy", 2)]
    sup.fault(21.0, "drive_emcy", "node 3 lost")  # another text: another entry
    assert len(sup.faults) == 3
    assert sup.reset(22.0).ok and sup.faults == ()
    sup.check_tilt(23.0, fallen)
    assert [(f.count, f.t) for f in sup.faults] == [(1, 23.0)]


def _status(sup: Supervisor) -> LowlevelStatus:
    return LowlevelStatus(
        state=sup.state,
        reason=sup.reason,
        backend="canopen",
        loop_period_ms_p50=1.0,
        loop_period_ms_p99=1.0,
        loop_period_ms_max=1.0,
        wheel_torques=(0.0, 0.0, 0.0),
        foot_force=0.0,
        faults=sup.faults,
    )


def test_a_fault_storm_keeps_the_status_bounded_and_reset_clears_it() -> None:
    """10 000 faults with huge codes and messages (a backend gone wild) give a status of bounded size that
    decodes within its payload limit; ``reset`` leaves no fault behind."""
    sup = Supervisor(SupervisorConfig(max_faults=FAULTS_MAX))
    huge = "x" * 1_000_000
    for k in range(10_000):
        sup.fault(float(k), f"emcy_{k}_{huge}", f"node {k % 4 + 1}: {huge}")
    faults = sup.faults
    assert len(faults) == FAULTS_MAX and faults[-1].t == 9999.0
    assert all(len(f.code) <= NAME_MAX and len(f.message) <= TEXT_MAX for f in faults)
    assert faults[-1].message.startswith("node 4: xxx") and faults[-1].message.endswith("…")
    assert len(sup.reason) <= TEXT_MAX and sup.reason.startswith("emcy_0_")  # the first fault's transition
    sup.estop(1e4, huge)
    assert len(sup.faults) == FAULTS_MAX and len(sup.faults[-1].message) <= TEXT_MAX
    payload = encode(_status(sup))
    assert len(payload) <= PAYLOAD_BYTES_MAX["LowlevelStatus"]
    assert decode(payload, LowlevelStatus).faults == sup.faults
    assert sup.reset(1e4 + 1.0).ok
    assert sup.faults == () and _status(sup).faults == ()
    assert sup.state == IDLE and len(sup.reason) <= TEXT_MAX
    with pytest.raises(LowlevelConfigError, match="max_faults"):
        SupervisorConfig(max_faults=FAULTS_MAX + 1)


# --------------------------------------------------------------------------- plans in the loop


def _loop_running(robot: Robot) -> tuple[LowlevelLoop, Plan]:
    """A twin loop (stepped, not real time) tracking a plan with a feed-forward, and that plan."""
    loop = LowlevelLoop(robot, load_lowlevel_config(), open_backend("twin", robot, realtime=False), autostart=True)
    loop.start()
    loop.cycle()
    while not loop.controller.estimator.position_valid(loop.t):  # the first mocap sample: no RUNNING before it
        assert loop.t < 0.1, "no mocap sample in 0.1 s of robot time"
        loop.cycle()
    tracked = _hover_plan(loop.t, feed_forward=(0.05, -0.05, 0.02))
    loop.submit_plan(tracked)
    assert loop.cycle().state == RUNNING
    return loop, tracked


def _hover_plan(t: float, *, feed_forward: tuple[float, float, float], **fields: object) -> Plan:
    n = 20
    knots = n + 1
    flight: tuple[Mode, ...] = ("flight",)
    zeros3 = ((0.0, 0.0, 0.0),) * knots
    defaults: dict[str, object] = {"status": "solved", "deadline": t + 0.03}
    return Plan(
        t=t,
        times=tuple(t + 0.01 * k for k in range(knots)),
        modes=flight * knots,
        positions=((0.0, 0.0, 0.55),) * knots,
        quats_wxyz=((1.0, 0.0, 0.0, 0.0),) * knots,
        velocities=zeros3,
        angular_velocities_body=zeros3,
        inputs=(feed_forward,) * n,
        **(defaults | fields),  # type: ignore[arg-type]
    )


def _tracking(loop: LowlevelLoop, plan: Plan) -> bool:
    """The loop's controller tracks ``plan``: its time and its feed-forward now."""
    sample = loop.controller.tracker.sample(loop.t)
    return (
        loop.controller.tracker.plan_t == plan.t
        and sample is not None
        and tuple(sample.wheel_torques_nm) == plan.inputs[0]
    )


def test_a_flagged_plan_never_replaces_the_tracked_plan(robot: Robot) -> None:
    """Flagged (a shifted plan after a failed solve): the tracked plan and its feed-forward stay; the supervisor
    treats it as an invalid plan, RUNNING → SAFE, as documented."""
    loop, tracked = _loop_running(robot)
    flagged = _hover_plan(loop.t, feed_forward=(1.0, 1.0, 1.0), flagged=True, status="shifted")
    loop.submit_plan(flagged)
    result = loop.cycle()
    assert loop.controller.tracker.plan_t == tracked.t and loop.plans_flagged == 1
    sample = loop.controller.tracker.sample(tracked.t + 0.005)
    assert sample is not None and tuple(sample.wheel_torques_nm) == tracked.inputs[0]
    assert result.state == SAFE and "flagged" in loop.supervisor.reason


@pytest.mark.parametrize("kind", ["deadline_past", "last_knot_past", "older_than_tracked"])
def test_a_stale_plan_never_replaces_the_tracked_plan(robot: Robot, kind: str) -> None:
    """Stale on arrival (deadline or last knot already past at robot time t) or older than the tracked plan:
    dropped and counted; tracking and the supervisor go on as before (still RUNNING)."""
    loop, tracked = _loop_running(robot)
    loop.cycle()
    t = loop.t
    stale = {
        "deadline_past": _hover_plan(t, feed_forward=(1.0, 1.0, 1.0), deadline=t - 1e-3),
        "last_knot_past": _hover_plan(t - 0.25, feed_forward=(1.0, 1.0, 1.0), deadline=t + 0.03),
        "older_than_tracked": _hover_plan(tracked.t - 0.001, feed_forward=(1.0, 1.0, 1.0), deadline=t + 0.5),
    }[kind]
    deadline = loop.supervisor.plan_deadline
    loop.submit_plan(stale)
    result = loop.cycle()
    assert result.state == RUNNING and loop.plans_stale == 1
    assert _tracking(loop, tracked)
    assert loop.supervisor.plan_deadline == deadline  # a stale plan extends nothing
    fresh = _hover_plan(loop.t, feed_forward=(0.01, 0.02, 0.03))
    loop.submit_plan(fresh)
    loop.cycle()
    assert _tracking(loop, fresh)  # a fresh one still does


def test_config_validation_and_lowlevel_toml() -> None:
    with pytest.raises(LowlevelConfigError, match="safe_timeout"):
        SupervisorConfig(safe_timeout=0.0)
    with pytest.raises(LowlevelConfigError, match="plan_deadline"):
        SupervisorConfig(plan_deadline=float("nan"))
    with pytest.raises(LowlevelConfigError, match="max_faults"):
        SupervisorConfig(max_faults=0)
    lowlevel = load_lowlevel_config()
    config = SupervisorConfig.from_lowlevel(lowlevel, auto_resume=True)
    assert (config.plan_deadline, config.safe_timeout, config.auto_resume) == (
        lowlevel.plan_deadline,
        lowlevel.safe_timeout,
        True,
    )


# --------------------------------------------------------------------------- tilt limit


def _pitch(angle: float) -> tuple[float, float, float, float]:
    return (math.cos(angle / 2), 0.0, math.sin(angle / 2), 0.0)


def test_tilt_from_reference_is_the_angle_between_the_z_axes() -> None:
    assert tilt_from_reference_rad(_pitch(0.5)) == pytest.approx(0.5)
    assert tilt_from_reference_rad(_pitch(0.5), _pitch(math.pi)) == pytest.approx(math.pi - 0.5)
    # q and −q are the same attitude; a yaw does not tilt
    assert tilt_from_reference_rad(tuple(-c for c in _pitch(2.0)), _pitch(2.0)) == pytest.approx(0.0, abs=1e-7)
    assert tilt_from_reference_rad((math.cos(0.5), 0.0, 0.0, math.sin(0.5))) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="rotation"):
        tilt_from_reference_rad((0.0, 0.0, 0.0, 0.0))


def test_tilt_beyond_60_degrees_from_upright_is_a_fault() -> None:
    sup = make(RUNNING)
    assert sup.check_tilt(1.0, _pitch(math.radians(59.0))) is None and sup.state == RUNNING
    transition = sup.check_tilt(1.001, _pitch(math.radians(61.0)))
    assert transition is not None and transition.to_state == FAULT
    assert sup.faults[-1].code == TILT_CODE and "61°" in sup.faults[-1].message
    assert make(RUNNING).check_tilt(1.0, (float("nan"), 0.0, 0.0, 0.0)) is not None  # unknown tilt: stop


def test_a_planned_flip_does_not_trip_the_tilt_limit_but_leaving_its_reference_does() -> None:
    """Measured from the flip's reference, a robot following the turn (lagging by up to 45°) never
    faults; one that stays upright while the reference turns over faults within the turn."""
    timer = trajectory.FlipTimer(Trajectory(kind="flip", at=0.0))
    timer.observe(0.0, True)
    timer.observe(0.001, False)  # the lift-off: the turn starts here
    times = np.arange(0.0, 1.0, 0.001)
    ref = timer.quats_wxyz(times)
    lag = trajectory.trajectory_quats_wxyz(timer.traj, times - 0.03, timer.start)  # 30 ms behind: up to 45°
    follower, stayed = make(RUNNING), make(RUNNING)
    upright_check = make(RUNNING)
    for t, q_ref, q in zip(times, ref, lag, strict=True):
        assert tilt_from_reference_rad(q, q_ref) < math.radians(45.0)
        follower.check_tilt(float(t), q, q_ref)
        stayed.check_tilt(float(t), (1.0, 0.0, 0.0, 0.0), q_ref)
        upright_check.check_tilt(float(t), q)
    assert follower.state == RUNNING and follower.faults == ()
    assert stayed.state == FAULT and stayed.faults[0].t < timer.end
    assert upright_check.state == FAULT  # the old absolute test would have stopped the flip
