"""The closed loop (twin + lowlevel + MPC) on the CI scenarios, the metrics contract, the CLI outputs.

Every run uses the fixed MPC delay (``--delay fixed:10``), so results do not
depend on this machine's speed; the timing keys are not asserted on.
"""

from __future__ import annotations

import contextlib
import io
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from core import messages, so3
from core.config import config_dir
from core.topics import TOPICS
from core.trajectory import FLIP_DURATION_S
from deploy.cli import main
from lowlevel.supervisor import RUNNING, Supervisor, tilt_from_reference_rad
from sim.harness import DelayModel, Harness, RunOptions, RunResult, run_scenario
from sim.metrics import (
    FLIP_KEYS,
    METRIC_KEYS,
    PlanTrace,
    RunSeries,
    compute_metrics,
    flight_runs,
    hop_apexes,
    rpy_rad,
    tilt_deg,
)
from sim.scenario import load_scenario, parse_scenario

SCENARIOS = config_dir() / "scenarios"
FIXED = RunOptions(controller="mpc", delay=DelayModel.parse("fixed:10"))
TIMING_KEYS = {"mpc_solve_ms_p50", "mpc_solve_ms_p99", "realtime_factor"}
FIGURES = (
    "overview.png",
    "positions.png",
    "xy.png",
    "velocities.png",
    "orientation.png",
    "torques.png",
    "plan_vs_executed.png",
)


@pytest.fixture(scope="module")
def hop_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, object], Path, str]:
    """``archer sim run ci_hop.toml --json --out DIR --delay fixed:10`` in-process: (metrics, DIR, stdout)."""
    out = tmp_path_factory.mktemp("ci_hop")
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        code = main(
            [
                "sim",
                "run",
                str(SCENARIOS / "ci_hop.toml"),
                "--json",
                "--out",
                str(out),
                "--delay",
                "fixed:10",
                "--quiet",
            ]
        )
    assert code == 0
    return json.loads(buffer.getvalue()), out, buffer.getvalue()


@pytest.fixture(scope="module")
def push_run() -> RunResult:
    return run_scenario(load_scenario(SCENARIOS / "ci_push.toml"), FIXED)


def test_ci_hop_with_the_mpc_hops_in_place(hop_run: tuple[dict[str, object], Path, str]) -> None:
    metrics, _, _ = hop_run
    assert metrics["fell"] is False and metrics["t_fell"] is None
    assert metrics["duration"] == pytest.approx(8.0, abs=2e-3)
    assert isinstance(metrics["hops"], int) and metrics["hops"] >= 15  # ≈ 0.42 s per hop
    assert metrics["apex_height_std"] is not None and float(metrics["apex_height_std"]) < 0.01  # type: ignore[arg-type]
    assert float(metrics["xy_rmse"]) < 0.05  # type: ignore[arg-type]
    assert float(metrics["max_tilt_deg"]) < 10.0  # type: ignore[arg-type]
    assert metrics["flip_completed"] is None
    assert metrics["qp_failures"] == 0
    assert metrics["mpc_solve_ms_p50"] is not None


def test_metrics_json_has_exactly_the_contract_keys(hop_run: tuple[dict[str, object], Path, str]) -> None:
    metrics, out, stdout = hop_run
    assert stdout.count("\n") == 1  # one JSON object on one line
    assert tuple(metrics) == METRIC_KEYS
    assert set(metrics) == {
        "fell",
        "t_fell",
        "duration",
        "hops",
        "apex_height_mean",
        "apex_height_std",
        "xy_rmse",
        "xy_final_error",
        "max_tilt_deg",
        "flip_completed",
        "mpc_solve_ms_p50",
        "mpc_solve_ms_p99",
        "qp_failures",
        "torque_saturation_fraction",
        "realtime_factor",
        "refused",  # DESIGN.md: a request that cannot fly is refused, the metrics say so
        "supervisor_transitions",  # from the real supervisor the loop ran
    }
    assert metrics["refused"] is None
    # armed at start as `archer up --profile sim` does, RUNNING with the first plan (10 ms), then nothing
    assert metrics["supervisor_transitions"] == [
        [0.0, "ARMED", "armed: autostart"],
        [0.01, "RUNNING", "fresh plan: tracking"],
    ]
    assert json.loads((out / "metrics.json").read_text()) == metrics


def test_out_writes_the_figures_and_a_valid_mcap(hop_run: tuple[dict[str, object], Path, str]) -> None:
    _, out, _ = hop_run
    for name in FIGURES:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name
    counts: dict[str, int] = {}
    with (out / "run.mcap").open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {s.name for s in summary.schemas.values()}
        assert {"archer.State", "archer.Truth", "archer.Plan", "archer.MpcStats"} <= schemas
        by_topic = {t.key(): t for t in TOPICS.values()}
        last_state_t = -1.0
        for _, channel, message in reader.iter_messages():
            topic = by_topic[channel.topic]
            decoded = messages.decode(message.data, topic.message_type)
            counts[topic.name] = counts.get(topic.name, 0) + 1
            if topic.name == "state":
                assert decoded.t > last_state_t
                last_state_t = decoded.t
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert counts["state"] == counts["truth"] == pytest.approx(8.0 * 200, abs=2)
    assert counts["plan"] == counts["mpc_stats"] == pytest.approx(8.0 * 100, abs=2)
    assert counts["setpoint"] == 1
    assert json.loads(metadata["archer.sim"]["metrics"])["hops"] > 0


def test_ci_push_survives_and_returns(push_run: RunResult) -> None:
    m = push_run.metrics
    assert m["fell"] is False, m
    assert m["hops"] >= 15  # type: ignore[operator]
    assert float(m["xy_final_error"]) < 0.25  # type: ignore[arg-type]
    disturbed = np.flatnonzero(np.linalg.norm(push_run.log.disturbance, axis=1) > 0.0)
    assert push_run.log.t[disturbed[0]] == pytest.approx(2.88, abs=1.5e-3)
    assert abs(len(disturbed) - 100) <= 1  # 100 N for 0.1 s


def test_a_20_ns_push_at_touchdown_on_a_diagonal_is_survived() -> None:
    """Issue 21 item 4: 20 N·s (3.4 m/s) at the touchdown, 45° (between two wheels), seed 0's model
    error. Before the saturated position error and the weights of 2026-12-24 it fell (tilt 60°)."""
    result = run_scenario(load_scenario(SCENARIOS / "diag_touchdown_20_45.toml"), FIXED)
    m = result.metrics
    assert m["fell"] is False and m["qp_failures"] == 0, m
    disturbed = np.flatnonzero(np.linalg.norm(result.log.disturbance, axis=1) > 0.0)
    impulse_ns = np.linalg.norm(result.log.disturbance[disturbed], axis=1).sum() * 1e-3
    assert impulse_ns == pytest.approx(20.0, rel=0.02)
    distance_m = np.linalg.norm(result.log.position[:, :2], axis=1)  # from the setpoint (0, 0)
    assert distance_m.max() > 0.5  # the push carried it away ...
    assert float(m["xy_final_error"]) < distance_m.max() - 0.2  # type: ignore[arg-type]  # ... and it is coming back


@pytest.fixture(scope="module")
def flip_run() -> tuple[RunResult, Harness]:
    harness = Harness(load_scenario(SCENARIOS / "ci_flip.toml"), FIXED)
    return harness.run(), harness


def test_ci_flip_turns_once_lands_upright_and_keeps_hopping(flip_run: tuple[RunResult, Harness]) -> None:
    result, _ = flip_run
    m = result.metrics
    assert m["fell"] is False and m["flip_completed"] is True, m
    assert tuple(m) == METRIC_KEYS + FLIP_KEYS
    assert 350.0 <= abs(m["flip_turned_deg"]) <= 370.0
    assert m["flip_landed_upright"] is True and m["flip_landing_tilt_deg"] < 10.0
    assert m["flip_hops_after"] >= 3 and result.series.t[-1] - m["flip_t_landing"] >= 5.0
    assert m["qp_failures"] == 0
    # it needs wheels faster than the hardware's 600 rad/s, and stays within the sim profile's limit
    assert 600.0 < m["flip_wheel_speed_max"] < result.robot.limits.wheel_speed_max
    # outside the turn the robot stays upright
    assert m["max_tilt_deg"] < 10.0


def test_the_default_roll_flip_request_flies() -> None:
    """``ci_flip_roll.toml`` asks for a roll flip without ``height``: the stack fills in the boost the turn
    needs (core.feasibility.FLIP_HEIGHT_DEFAULT_M) and the flip flies (before, it fell at 1.6 s)."""
    result = run_scenario(load_scenario(SCENARIOS / "ci_flip_roll.toml"), FIXED)
    m = result.metrics
    assert m["refused"] is None and m["fell"] is False and m["flip_completed"] is True, m
    assert 350.0 <= abs(m["flip_turned_deg"]) <= 370.0 and m["flip_landed_upright"] is True


def test_a_flip_the_hardware_limits_cannot_fly_is_refused_not_attempted() -> None:
    """``ci_flip_hardware.toml``: a pitch flip on 600 rad/s wheels is refused with the numbers, the robot
    keeps hopping upright in place, and no turn starts (before, it was attempted)."""
    result = run_scenario(load_scenario(SCENARIOS / "ci_flip_hardware.toml"), FIXED)
    m = result.metrics
    assert result.refused == m["refused"]
    assert isinstance(m["refused"], str) and "the hardware limits allow 600" in m["refused"], m
    assert m["fell"] is False and m["flip_completed"] is False and m["flip_t_start"] is None, m
    assert tuple(m) == METRIC_KEYS + FLIP_KEYS
    assert m["hops"] >= 5 and m["max_tilt_deg"] < 10.0
    assert m["flip_wheel_speed_max"] is None
    assert m["xy_final_error"] < 0.1


def test_ci_flip_reads_as_one_continuous_turn_in_the_plotted_angles(flip_run: tuple[RunResult, Harness]) -> None:
    """The plots' roll, pitch, yaw (rpy_rad) of the flip run: pitch turns through a full turn
    continuously (no step above 5° between samples); roll and yaw stay near 0 instead of jumping
    by 180° where |pitch| passes 90° (away from that lock: there only roll − yaw or roll + yaw is
    defined, and the two swing for a sample or two)."""
    result, _ = flip_run
    rpy = np.degrees(rpy_rad(result.series.quat_wxyz))
    assert np.abs(np.diff(rpy[:, 1])).max() < 5.0
    assert 350.0 <= abs(rpy[-1, 1] - rpy[0, 1]) <= 370.0
    away = np.abs(np.cos(np.radians(rpy[:, 1]))) > 0.1
    assert np.abs(rpy[away][:, [0, 2]]).max() < 20.0
    assert np.count_nonzero(~away) < 0.01 * len(rpy)


def test_continuous_euler_angles_through_gimbal_lock_and_back_to_the_quaternion() -> None:
    """rpy_rad on rotations about y by 0 → 2π (pitch 0 → 360°, roll = yaw = 0), about x (roll
    0 → 360°) and a random smooth motion: continuous, and the ZYX angles rebuild each rotation;
    ``start`` picks the representation nearest to it."""
    angles = np.linspace(0.0, 2.0 * np.pi, 721)
    half = angles / 2.0
    zeros = np.zeros_like(half)
    pitch_flip = np.column_stack((np.cos(half), zeros, np.sin(half), zeros))
    roll_flip = np.column_stack((np.cos(half), np.sin(half), zeros, zeros))
    np.testing.assert_allclose(rpy_rad(pitch_flip), np.column_stack((zeros, angles, zeros)), atol=1e-6)
    np.testing.assert_allclose(rpy_rad(roll_flip), np.column_stack((angles, zeros, zeros)), atol=1e-6)
    rng = np.random.default_rng(3)
    rates = np.cumsum(rng.normal(size=(2000, 3)) * 0.02, axis=0)
    quats = [np.array([1.0, 0.0, 0.0, 0.0])]
    for omega in rates * 0.01:
        quats.append(so3.quat_mul_wxyz(quats[-1], so3.quat_exp_wxyz(omega)))
    rpy = rpy_rad(np.array(quats))
    assert np.abs(np.diff(rpy, axis=0)).max() < 0.2
    for q, (r, p, y) in zip(quats[::50], rpy[::50], strict=True):
        np.testing.assert_allclose(
            so3.quat_to_matrix_wxyz(so3.quat_from_rpy_wxyz(r, p, y)), so3.quat_to_matrix_wxyz(q), atol=1e-9
        )
    upside_down = pitch_flip[360:361]  # pitch 180°: principal (180°, 0, 180°)
    np.testing.assert_allclose(rpy_rad(upside_down, start=(0.0, 3.0, 0.0)), [[0.0, np.pi, 0.0]], atol=1e-9)
    assert rpy_rad(np.zeros((0, 4))).shape == (0, 3)


def test_ci_flip_turns_in_one_boosted_flight_started_at_a_liftoff(flip_run: tuple[RunResult, Harness]) -> None:
    result, _ = flip_run
    log, t_start = result.log, float(result.metrics["flip_t_start"])  # type: ignore[arg-type]
    flights = [(log.t[s], log.t[e]) for s, e in flight_runs(log.t, log.contact)[1:] if e < log.n]
    lift_off, touchdown = next((a, b) for a, b in flights if a <= t_start < b)
    assert 0.0 <= t_start - lift_off <= 0.012  # seen at the first MPC update after the twin's lift-off
    assert touchdown - t_start >= FLIP_DURATION_S + 0.1  # the turn fits in the flight, with room to land
    normal = [b - a for a, b in flights if b < lift_off - 0.5]
    assert touchdown - lift_off > max(normal) + 0.2  # the boosted hop flew longer than the others


def test_the_supervisor_tilt_limit_lets_the_planned_flip_through(flip_run: tuple[RunResult, Harness]) -> None:
    """Measured from the lowlevel's reference (the plan's attitude during the turn the plans named) the tilt
    stays far inside the limit during the flip; the absolute 60° test (the reference held upright) would have
    stopped it. The lowlevel learnt of the flip only from the plans: it fired their boost at its touchdown."""
    result, harness = flip_run
    assert [name for name, _ in harness.lowlevel.flip.events] == ["prepare", "boost"]
    log = result.log
    reference = log.tilt_reference_quat_wxyz
    assert float(np.max(tilt_deg(reference))) > 170.0  # the reference turned with the plan
    relative = [tilt_from_reference_rad(q, r) for q, r in zip(log.est_quat_wxyz, reference, strict=True)]
    assert max(relative) < np.radians(45.0)
    assert float(np.max(tilt_deg(log.est_quat_wxyz))) > 170.0
    sup = Supervisor()
    sup.arm(0.0)
    sup.plan_received(0.0, plan_t=0.0, deadline=1e9)
    for t, q, r in zip(log.t, log.est_quat_wxyz, reference, strict=True):
        sup.check_tilt(float(t), q, r)
    assert sup.state == RUNNING and sup.faults == ()


def test_model_error_hops_with_a_contact_estimate_that_matches_the_twin() -> None:
    """``model_error.toml`` (torso +10 %, spring −10 %, IMU and mocap noise, 5 ms latency) for 5 s at
    ``fixed:5``. With the model's k in the contact test the 30 mm pre-load read as ≈ 3.3 mm of
    ground in mid-flight: ≈ 5 estimated touchdowns per real one, the pre-load dropped in the air
    (flight deflection ≈ 8 mm), and the 30 s run fell at 20–25 s. Now one estimated touchdown per
    real one, within a few ms of it, and the foot holds its pre-load in flight."""
    sc = load_scenario(SCENARIOS / "model_error.toml").with_overrides(duration=5.0)
    harness = Harness(sc, RunOptions(controller="mpc", delay=DelayModel.parse("fixed:5")))
    result = harness.run()
    m, log = result.metrics, result.log
    assert m["fell"] is False, m
    true_td = np.flatnonzero(~log.contact[:-1] & log.contact[1:]) + 1
    est_td = np.flatnonzero(~log.est_contact[:-1] & log.est_contact[1:]) + 1
    # Not in the initial drop (no real touchdown before ≈ 0.18 s): the loop starts ARMED with a slack
    # cable until the first plan (5 ms) while the foot's compression ramp runs, and the catch-up
    # compression reads as ground once (at 30 ms) before k̂ is learned.
    est_td = est_td[log.t[est_td] > 0.1]
    assert log.t[true_td[0]] > 0.1
    assert len(est_td) == len(true_td) >= 10
    lag = log.t[est_td] - log.t[true_td]
    assert np.all((lag >= 0.0) & (lag <= 0.008))  # measured 4–5 ms
    flight = ~log.contact & (log.t > 1.0)
    assert float(np.median(log.foot_deflection[flight])) > 0.025  # measured 33 mm (8 mm before)
    assert float(m["apex_height_std"]) < 0.01  # type: ignore[arg-type]
    assert float(m["xy_rmse"]) < 0.03  # type: ignore[arg-type]
    # the estimator learned the twin's spring (the controller's model has 1/0.9 of it)
    k_twin = harness.twin.robot.limits.spring_stiffness
    assert harness.lowlevel.estimate.spring_stiffness == pytest.approx(k_twin, rel=0.01)


def test_state_fed_to_the_mpc_is_the_estimate(push_run: RunResult) -> None:
    record = push_run.log.mpc[300]
    k = round(record.state.t / 1e-3)
    np.testing.assert_allclose(record.state.position, push_run.log.est_position[k])
    assert record.t_delivered == pytest.approx(record.state.t + 0.010)


def test_fixed_delay_runs_are_deterministic() -> None:
    sc = load_scenario(SCENARIOS / "ci_hop.toml").with_overrides(duration=1.5, seed=7)
    first = run_scenario(sc, FIXED).metrics
    second = run_scenario(sc, FIXED).metrics
    assert {k: v for k, v in first.items() if k not in TIMING_KEYS} == {
        k: v for k, v in second.items() if k not in TIMING_KEYS
    }


def test_an_mpc_outage_goes_safe_on_the_plan_deadline_and_resumes(capsys: pytest.CaptureFixture[str]) -> None:
    """``ci_mpc_outage.toml`` through ``archer sim run --json``: no plan reaches the loop in
    [2.5, 2.7) s; the last one (delivered at 2.49 s) goes stale 30 ms later, the real supervisor
    holds the attitude in SAFE, and the first plan after the outage resumes RUNNING (auto-resume,
    well inside the 1 s safe timeout). The robot keeps hopping."""
    path = SCENARIOS / "ci_mpc_outage.toml"
    assert main(["sim", "run", str(path), "--json", "--delay", "fixed:10", "--quiet"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert tuple(m) == METRIC_KEYS
    states = [(state, reason.split(":")[0]) for _, state, reason in m["supervisor_transitions"]]
    assert states == [("ARMED", "armed"), ("RUNNING", "fresh plan"), ("SAFE", "plan stale"), ("RUNNING", "fresh plan")]
    t_safe, t_resume = m["supervisor_transitions"][2][0], m["supervisor_transitions"][3][0]
    assert t_safe == pytest.approx(2.49 + 0.03) and t_resume == pytest.approx(2.7)
    assert m["fell"] is False and m["hops"] >= 8, m


def test_a_mocap_dropout_makes_the_position_invalid_and_safe_until_samples_return() -> None:
    """Mocap gone for 0.3 s at 1.0 s: 100 ms later (``mocap_timeout``) the position is invalid →
    SAFE; plans keep coming but resume RUNNING only once a sample is fused again."""
    table = tomllib.loads((SCENARIOS / "ci_hop.toml").read_text())
    table["scenario"]["duration"] = 2.0
    table["faults"] = [{"kind": "mocap_dropout", "t_start": 1.0, "t_end": 1.3}]
    result = run_scenario(parse_scenario(table), FIXED)
    rows = result.metrics["supervisor_transitions"]
    assert [state for _, state, _ in rows] == ["ARMED", "RUNNING", "SAFE", "RUNNING"]
    (t_safe, _, reason), (t_resume, _, _) = rows[2], rows[3]
    # the last sample came within one 120 Hz mocap period before 1.0 s
    assert reason.startswith("position invalid") and 1.1 - 1 / 120 < t_safe <= 1.1 + 1e-9
    assert 1.3 <= t_resume < 1.33
    assert result.metrics["fell"] is False


def test_lowlevel_only_runs_without_an_mpc() -> None:
    sc = load_scenario(SCENARIOS / "ci_hop.toml").with_overrides(duration=1.5)
    result = run_scenario(sc, RunOptions(controller="lowlevel_only"))
    assert result.log.mpc == [] and result.plans == []
    assert result.metrics["mpc_solve_ms_p50"] is None and result.metrics["qp_failures"] == 0
    assert result.metrics["fell"] is False


def test_bad_scenario_exits_2_naming_the_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[scenario]\nname = "x"\nduration = 1.0\nspeed = 3\n')
    assert main(["sim", "run", str(bad), "--json"]) == 2
    captured = capsys.readouterr()
    assert "speed" in captured.err and captured.out == ""
    assert main(["sim", "run", str(tmp_path / "missing.toml"), "--json"]) == 2
    assert main(["sim", "run", str(SCENARIOS / "ci_hop.toml"), "--delay", "soon"]) == 2
    assert "delay" in capsys.readouterr().err


def test_delay_model_rounds_up_to_the_physics_step() -> None:
    assert DelayModel.parse("fixed:10").steps(3.0, 1e-3) == 10
    assert DelayModel.parse("fixed:2.5").steps(0.0, 1e-3) == 3
    assert DelayModel.parse("measured").steps(7.2, 1e-3) == 8
    assert DelayModel.parse("measured").steps(0.0, 1e-3) == 0


def _series(t: np.ndarray, z: np.ndarray, contact: np.ndarray, quat: np.ndarray) -> RunSeries:
    n = t.size
    position = np.column_stack((np.zeros(n), np.zeros(n), z))
    return RunSeries(
        t=t,
        position=position,
        quat_wxyz=quat,
        velocity=np.zeros((n, 3)),
        angular_velocity_body=np.zeros((n, 3)),
        contact=contact,
        ref_position=np.zeros((n, 2)),
        ref_quat_wxyz=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
        wheel_torques=np.zeros((n, 3)),
        saturated=np.zeros(n, dtype=bool),
        wheel_speeds=np.zeros((n, 3)),
        foot_deflection=np.zeros(n),
        torque_limit=15.0,
        wheel_speed_limit=600.0,
    )


def test_hops_ignore_the_initial_drop_and_touchdown_chatter() -> None:
    t = np.arange(0.0, 3.0, 1e-3)
    phase = np.mod(t, 0.5)
    contact = (phase >= 0.2) & (phase < 0.27)
    contact[(phase >= 0.2) & (phase < 0.202)] = True
    contact[(phase >= 0.202) & (phase < 0.205)] = False  # a 3 ms bounce: not a flight
    z = 0.5 - 2.0 * (phase - 0.1) ** 2
    assert len(flight_runs(t, contact)) == 7
    _, apex, _ = hop_apexes(t, z, contact)
    assert len(apex) == 5  # seven flights: the first is the drop, the last is cut by the end
    upright = np.tile([1.0, 0.0, 0.0, 0.0], (t.size, 1))
    m = compute_metrics(_series(t, z, contact, upright), wall_s=1.0)
    assert m["hops"] == 5 and m["fell"] is False and m["flip_completed"] is None
    assert m["mpc_solve_ms_p50"] is None


def test_fall_by_tilt_or_height() -> None:
    t = np.arange(0.0, 1.0, 1e-3)
    angle = np.radians(np.linspace(0.0, 90.0, t.size))
    tilted = np.column_stack((np.cos(angle / 2), np.zeros(t.size), np.sin(angle / 2), np.zeros(t.size)))
    m = compute_metrics(_series(t, np.full(t.size, 0.5), np.zeros(t.size, dtype=bool), tilted), wall_s=1.0)
    assert m["fell"] is True and m["t_fell"] == pytest.approx(60.0 / 90.0 * t[-1], abs=2e-3)
    upright = np.tile([1.0, 0.0, 0.0, 0.0], (t.size, 1))
    low = np.where(t > 0.5, 0.1, 0.5)
    m = compute_metrics(_series(t, low, np.zeros(t.size, dtype=bool), upright), wall_s=1.0)
    assert m["fell"] is True and m["t_fell"] == pytest.approx(0.501, abs=2e-3)


def test_setpoint_step_is_followed() -> None:
    sc = parse_scenario(
        {
            "scenario": {"name": "step", "duration": 4.0},
            "setpoints": [{"t": 0.0, "position": [0.0, 0.0]}, {"t": 0.5, "position": [0.2, 0.0]}],
        }
    )
    result = run_scenario(sc, FIXED)
    assert result.metrics["fell"] is False
    last = result.log.t > 3.0
    x_end = float(np.mean(result.log.position[last, 0]))
    # Moves toward the target without overshoot (slowly with the paper's weights: ≈ 2.5 cm/s).
    assert 0.025 < x_end < 0.2
    assert float(np.max(np.abs(result.log.position[:, 1]))) < 0.02
    assert isinstance(result.plans[0], PlanTrace)
