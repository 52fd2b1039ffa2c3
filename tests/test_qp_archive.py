"""Flagged QPs saved where ``archer log qp`` finds them, reloaded and re-solved with OSQP to the same
status; the statuses on the wire are enum members (service.status)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest
import scipy.sparse as sp

from core import messages, so3
from core.messages import MpcStats, Plan
from core.params import load_robot
from service.config import OsqpConfig, load_mpc_config
from service.mpc import Mpc
from service.qp_archive import QP_DIR_ENV, QpArchive, QpArchiveError, list_saved, load_saved, qp_dir
from service.qp_problem import QpProblem
from service.reference import HoldReference
from service.status import PlanStatus, QpStatus, UpdateStatus, mpc_stats_status, update_error
from sim.metrics import FAILED_STATUSES

ROOT = Path(__file__).resolve().parents[1]
ROBOT = load_robot("sim")
CONFIG = load_mpc_config()


def _state(t: float = 0.0, roll: float = 0.1) -> messages.State:
    return messages.State(
        t=t,
        seq=1,
        position=(0.0, 0.0, 0.8),
        quat_wxyz=tuple(so3.quat_from_rpy_wxyz(roll, 0.0, 0.0)),
        velocity=(0.0, 0.0, 0.0),
        angular_velocity_body=(0.0, 0.0, 0.0),
        wheel_angles=(0.0, 0.0, 0.0),
        wheel_speeds=(0.0, 0.0, 0.0),
        foot_deflection=0.03,
        foot_velocity=0.0,
        contact=False,
    )


def _infeasible() -> QpProblem:
    """x ≥ 1 and x ≤ 0: primal infeasible (each bound alone is fine)."""
    A = sp.csc_matrix(np.array([[1.0], [1.0]]))
    return QpProblem.from_matrices(
        sp.csc_matrix(np.eye(1)), np.zeros(1), A, np.array([1.0, -np.inf]), np.array([np.inf, 0.0])
    )


def test_a_flagged_mpc_qp_is_saved_and_replays_to_the_same_status(tmp_path: Path) -> None:
    """An MPC whose OSQP may run one iteration: the QP fails, the plan is flagged, the QP is in the
    archive with its settings, warm start and state; reloaded, OSQP stops the same way."""
    archive = QpArchive(tmp_path / "qp")
    m = Mpc(ROBOT, msgspec.structs.replace(CONFIG, osqp=OsqpConfig(max_iter=1)), qp_archive=archive)
    res = m.update(_state(t=2.5), HoldReference((0.0, 0.0)))
    assert res.flagged and res.status == PlanStatus.FALLBACK and res.qp_status == QpStatus.MAX_ITER_REACHED
    files = list_saved(tmp_path / "qp")
    assert [str(f) for f in files] == [res.qp_file]
    saved = load_saved(files[0])
    assert saved.status == QpStatus.MAX_ITER_REACHED and saved.t == 2.5
    assert saved.settings["max_iter"] == 1 and saved.x0 is not None
    assert saved.state["quat_wxyz"] == pytest.approx(list(so3.quat_from_rpy_wxyz(0.1, 0.0, 0.0)))
    np.testing.assert_array_equal(saved.problem.q, m.last_qp_problems[0].q)
    again = saved.resolve()
    assert again.status == QpStatus.MAX_ITER_REACHED
    np.testing.assert_array_equal(again.x, m.last_qp_solutions[0].x)  # the same solve, bit for bit
    ok = Mpc(ROBOT, CONFIG, qp_archive=archive).update(_state(t=2.5), HoldReference((0.0, 0.0)))
    assert ok.status == PlanStatus.SOLVED and ok.qp_file == "" and len(list_saved(tmp_path / "qp")) == 1


def test_an_infeasible_qp_replays_infeasible_and_the_archive_keeps_the_newest(tmp_path: Path) -> None:
    archive = QpArchive(tmp_path, keep=3)
    settings = OsqpConfig().settings()
    paths = [archive.save(_infeasible(), settings, None, QpStatus.PRIMAL_INFEASIBLE, float(i), {}) for i in range(5)]
    assert all(p is not None for p in paths)
    assert list_saved(tmp_path) == paths[2:]  # the oldest two deleted
    saved = load_saved(paths[-1])  # type: ignore[arg-type]
    assert saved.x0 is None and saved.t == 4.0
    assert saved.resolve().status == QpStatus.PRIMAL_INFEASIBLE


def test_a_failed_write_is_counted_not_raised_and_a_bad_file_is_named(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    archive = QpArchive(blocker / "qp")
    assert archive.save(_infeasible(), {}, None, QpStatus.PRIMAL_INFEASIBLE, 0.0, {}) is None
    assert archive.failures == 1 and archive.saved == 0
    bad = tmp_path / "qp-bad.npz"
    bad.write_bytes(b"junk")
    with pytest.raises(QpArchiveError, match=r"qp-bad\.npz: not a saved QP"):
        load_saved(bad)
    with pytest.raises(QpArchiveError, match="not a directory of saved QPs"):
        list_saved(tmp_path / "missing")
    with pytest.raises(ValueError, match="keep must be >= 1"):
        QpArchive(tmp_path, keep=0)


def test_the_qp_directory_comes_from_the_option_then_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(QP_DIR_ENV, "/tmp/from-env")
    assert qp_dir("/tmp/opt") == Path("/tmp/opt") and qp_dir(None) == Path("/tmp/from-env")
    monkeypatch.delenv(QP_DIR_ENV)
    assert qp_dir(None) == Path("sessions") / "qp"


def test_archer_log_qp_lists_and_resolves_the_saved_qps(tmp_path: Path) -> None:
    archive = QpArchive(tmp_path)
    path = archive.save(_infeasible(), OsqpConfig().settings(), None, QpStatus.PRIMAL_INFEASIBLE, 1.25, {})
    cmd = [sys.executable, "-m", "deploy.cli", "log", "qp", str(tmp_path), "--resolve", "--json"]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120, check=True)
    rows = json.loads(out.stdout)
    assert [r["file"] for r in rows] == [str(path)]
    assert rows[0]["status"] == rows[0]["resolved_status"] == "primal infeasible" and rows[0]["t"] == 1.25
    text = subprocess.run([*cmd[:5], str(path)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert text.returncode == 0 and "primal infeasible" in text.stdout and str(path) in text.stdout
    missing = subprocess.run([*cmd[:5], str(tmp_path / "none")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert missing.returncode != 0 and "not a directory of saved QPs" in missing.stderr


def test_every_status_on_the_wire_is_an_enum_member(tmp_path: Path) -> None:
    """Plans and stats of solved, shifted and fallback updates carry enum values, and
    the encoded wire messages decode to members; an update error parses as UpdateStatus.ERROR."""
    m = Mpc(ROBOT, CONFIG)
    results = [m.update(_state(t=1.0), HoldReference((0.0, 0.0)))]
    m.config = msgspec.structs.replace(CONFIG, osqp=OsqpConfig(max_iter=1))
    results.append(m.update(_state(t=1.01), HoldReference((0.0, 0.0))))  # shifted
    results.append(Mpc(ROBOT, m.config).update(_state(t=1.0), HoldReference((0.0, 0.0))))  # fallback
    assert [r.status for r in results] == [PlanStatus.SOLVED, PlanStatus.SHIFTED, PlanStatus.FALLBACK]
    for r in results:
        plan = messages.decode(messages.encode(Plan(seq=1, state_seq=1, **r.plan_fields())), Plan)
        stats = messages.decode(messages.encode(MpcStats(t=r.t, seq=1, state_seq=1, **r.stats_fields())), MpcStats)
        assert type(plan.status) is str and PlanStatus(plan.status) is r.status
        assert mpc_stats_status(stats.status) is r.status and QpStatus(stats.qp_status) is r.qp_status
        assert PlanStatus(plan.status).flagged == plan.flagged
    assert mpc_stats_status(update_error(RuntimeError("boom"))) is UpdateStatus.ERROR
    with pytest.raises(ValueError, match="neither a plan status"):
        mpc_stats_status("bogus")
    assert {PlanStatus(s) for s in FAILED_STATUSES} == {PlanStatus.PARTIAL, PlanStatus.SHIFTED, PlanStatus.FALLBACK}
    with pytest.raises(ValueError, match="unknown OSQP status code 99"):
        QpStatus.of_osqp(99)
