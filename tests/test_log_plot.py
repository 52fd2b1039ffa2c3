"""``archer log plot``: the Fig-6-style PNGs of ``sim.plots`` from a recorded session (``deploy.session_series``).

- a session written by the real recorder (real Zenoh publishers: the synthetic
  hopper with truth, lowlevel status and plans, plus a setpoint with a square
  trajectory): the series hold what the file holds (rows from ``truth``, the
  estimate from ``state``, the reference from the setpoint's arrival on,
  torques from the status), and ``archer log plot`` writes every figure;
- the same file cut short (a killed recorder): still plotted, reported unfinished;
- a ``sim/mcaplog`` file (``archer sim run --out``'s ``run.mcap``) of hardware
  limits: the limits profile comes from its metadata; ``plan_window`` selects plans;
- clear errors for an empty file, a non-MCAP file, and an MCAP without states.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader
from support import free_port

from core import topics
from core.messages import Setpoint, Trajectory, Truth, encode
from core.params import Robot, load_robot
from dashboard.synthetic import Feeder, Hopper
from deploy import cli
from deploy.errors import McapToolError
from deploy.recorder import Recorder, RecorderOptions
from deploy.session_series import load_session_series
from deploy.zenoh_session import open_session
from sim.mcaplog import McapLog

DEADLINE = 30.0
ROBOT_ID = "plotted"
STATES = 150
FIGURES = (
    "overview.png",
    "positions.png",
    "xy.png",
    "velocities.png",
    "orientation.png",
    "torques.png",
    "plan_vs_executed.png",
)


def wait_for(condition: Callable[[], bool], what: str) -> None:
    end = time.monotonic() + DEADLINE
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


@pytest.fixture(scope="module")
def session_file(tmp_path_factory: pytest.TempPathFactory, robot: Robot) -> Path:
    """The synthetic hopper recorded by the real recorder; a square setpoint once some states are in."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    tmp = tmp_path_factory.mktemp("sessions")
    with open_session(endpoint=endpoint) as rec_session, open_session(endpoint=endpoint) as pub_session:
        rec = Recorder(rec_session, RecorderOptions(robot_id=ROBOT_ID, sessions_dir=tmp, profile="sim"))
        rec.start()
        setpoints = pub_session.declare_publisher(
            topics.key(ROBOT_ID, "setpoint"), congestion_control=zenoh.CongestionControl.BLOCK
        )
        feeder = Feeder(pub_session, robot, ROBOT_ID, state_hz=100.0, plan_hz=25.0, status_hz=20.0).start()
        key = topics.key(ROBOT_ID, "state")
        wait_for(lambda: rec.counters()[key].received >= STATES // 3, "the first states recorded")
        square = Trajectory(kind="square", size=0.4, period=4.0, center=(0.1, 0.0))
        setpoints.put(encode(Setpoint(position=(0.1, 0.0), trajectory=square, seq=1, source="test")))
        wait_for(lambda: rec.counters()[key].received >= STATES, "a recorded session")
        feeder.stop()
        setpoints.undeclare()
        (path,) = rec.finish().files
    return path


def counts(path: Path) -> dict[str, int]:
    out: dict[str, int] = {}
    with path.open("rb") as f:
        for _, channel, _ in make_reader(f).iter_messages():
            name = channel.topic.split("/", 2)[2]
            out[name] = out.get(name, 0) + 1
    return out


def test_series_of_a_recorded_session(session_file: Path, robot: Robot) -> None:
    s = load_session_series(session_file)
    in_file = counts(session_file)
    assert s.robot_id == ROBOT_ID and s.finished and s.rows_from == "truth" and s.limits == "sim"
    series = s.series
    assert series.t.size == in_file["truth"] == s.counts["truth"]
    assert s.counts["state"] == in_file["state"] and s.counts["lowlevel_status"] == in_file["lowlevel/status"]
    assert np.all(np.diff(series.t) >= 0.0)
    assert series.est_position is not None and series.est_position.shape == (series.t.size, 3)
    assert series.torque_limit == robot.limits.wheel_torque_max
    # the reference starts when the setpoint arrived: none before, the square after
    has_ref = np.isfinite(series.ref_position[:, 0])
    assert 0 < np.count_nonzero(has_ref) < series.t.size and has_ref[-1] and not has_ref[0]
    assert np.all(np.abs(series.ref_position[has_ref] - (0.1, 0.0)) <= 0.4 + 1e-9)
    # torques held from the 20 Hz status, within the limit
    held = np.isfinite(series.wheel_torques[:, 0])
    assert held[-1] and np.all(np.abs(series.wheel_torques[held]) <= series.torque_limit)
    assert s.plans and all(series.t[-1] - 1.5 - 1e-9 <= p.t <= series.t[-1] for p in s.plans)
    assert np.any(series.contact) and not np.all(series.contact)  # hops


def test_archer_log_plot_writes_the_figures(
    session_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "plots"
    assert cli.main(["log", "plot", str(session_file), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"robot {ROBOT_ID}, finished" in text and "rows from truth" in text
    for name in FIGURES:
        png = out / name
        assert f"wrote {png}" in text
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000, name


def test_an_unfinished_session_is_read_up_to_its_cut(session_file: Path, tmp_path: Path) -> None:
    cut = tmp_path / "killed.mcap"
    data = session_file.read_bytes()
    cut.write_bytes(data[: len(data) * 3 // 4])
    s = load_session_series(cut, plan_window=(0.0, 1e9))
    assert not s.finished and 0 < s.series.t.size < counts(session_file)["truth"]
    full = load_session_series(session_file)
    assert np.array_equal(s.series.t, full.series.t[: s.series.t.size])  # the same rows, up to the cut
    assert s.plans and all(p.t <= s.series.t[-1] + 0.1 for p in s.plans)


def test_a_sim_log_takes_its_limits_from_the_metadata(tmp_path: Path) -> None:
    hw = load_robot("hardware")
    hopper = Hopper(hw)
    path = tmp_path / "run.mcap"
    with McapLog(path) as log:
        log.metadata("archer.sim", {"scenario": "synthetic", "limits": "hardware"})
        log.write("setpoint", Setpoint(position=(0.0, 0.0), t=0.0))
        for k in range(200):
            t = 0.005 * k
            log.write("state", hopper.state(t, k))
            log.write("truth", hopper.state(t, k, cls=Truth))
            if k % 10 == 0:
                log.write("plan", hopper.plan(t, k))
    s = load_session_series(path, plan_window=(0.2, 0.5))
    assert s.robot_id == topics.DEFAULT_ROBOT_ID and s.limits == "hardware"
    assert s.series.torque_limit == hw.limits.wheel_torque_max
    assert np.all(np.isnan(s.series.wheel_torques))  # a sim log has no lowlevel status
    assert [round(p.t, 3) for p in s.plans] == [0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5]
    assert np.allclose(s.series.ref_position, 0.0)  # the setpoint at t = 0 holds the origin throughout
    assert load_session_series(path, limits="sim").series.torque_limit == load_robot("sim").limits.wheel_torque_max


def test_clear_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    notes = tmp_path / "notes.mcap"
    notes.write_text("not a session")
    no_states = tmp_path / "setpoints.mcap"
    with McapLog(no_states) as log:
        log.write("setpoint", Setpoint(position=(1.0, 0.0)))
    for path, why in (
        (empty, "empty file (0 bytes)"),
        (notes, "not an MCAP file"),
        (no_states, "no state or truth messages"),
        (tmp_path / "missing.mcap", "cannot open"),
    ):
        assert cli.main(["log", "plot", str(path), "--out", str(tmp_path / "out")]) == 2
        assert why in capsys.readouterr().err, why
        with pytest.raises(McapToolError, match=why.replace("(", r"\(").replace(")", r"\)")):
            load_session_series(path)
    assert not (tmp_path / "out").exists()
