"""Sweeps: phase-triggered pushes, model errors, sweep files, the table (resume, failures), a real Dask cluster.

Every run uses the fixed plan delay (deterministic per point); timing columns are never compared.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from core.config import config_dir
from core.errors import ConfigError
from core.params import load_robot
from deploy.cli import main
from deploy.zenoh_session import free_loopback_port
from sim.harness import DelayModel, RunOptions, run_scenario
from sim.phases import PHASES
from sim.scenario import parse_scenario
from sim.sweep import run_sweep
from sim.sweep_spec import SweepError, load_sweep
from sim.sweep_table import read_rows
from sim.sweep_worker import TIMING_COLUMNS
from sim.twin import ModelError, Twin

ROOT = Path(__file__).resolve().parents[1]
HOP = config_dir() / "scenarios" / "ci_hop.toml"
FIXED = RunOptions(delay=DelayModel.parse("fixed:10"))


def _hop(duration: float, disturbances: list[dict]) -> dict:
    return {
        "scenario": {"name": "p", "duration": duration},
        "setpoints": [{"t": 0.0, "position": [0.0, 0.0]}],
        "disturbances": disturbances,
    }


def test_a_phase_push_starts_at_its_hop_event_and_lasts_its_duration() -> None:
    for phase in PHASES:
        push = {"phase": phase, "after": 1.5, "duration": 0.1, "force": [20.0, 0.0, 0.0]}
        result = run_scenario(parse_scenario(_hop(2.4, [push])), FIXED)
        log = result.log
        on = np.flatnonzero(log.disturbance[:, 0] != 0.0)
        assert on.size == 100, phase  # exactly 0.1 s of 1 ms steps: the impulse is force × duration
        assert np.all(np.diff(on) == 1) and log.t[on[0]] >= 1.5, phase
        k = on[0]  # the first pushed step follows the event's step
        c, vz = log.contact[k - 1 : k + 1], log.velocity[k - 1 : k + 1, 2]
        event = {
            "liftoff": c[0] and not c[1],
            "touchdown": not c[0] and c[1],
            "apex": not c[0] and not c[1] and vz[0] > 0.0 >= vz[1],
            "mid_stance": c[0] and c[1] and vz[0] < 0.0 <= vz[1],
        }
        assert event[phase], (phase, c, vz)
        assert not np.any(log.disturbance[: on[0]]), phase


@pytest.mark.parametrize(
    ("entry", "needle"),
    [
        ({"phase": "apex", "force": [1.0, 0.0, 0.0]}, "needs duration"),
        ({"phase": "apex", "duration": 0.1, "t_start": 1.0, "force": [1.0, 0.0, 0.0]}, "not t_start"),
        ({"t_start": 1.0, "force": [1.0, 0.0, 0.0]}, "t_start and t_end"),
        ({"t_start": 1.0, "t_end": 1.1, "duration": 0.1, "force": [1.0, 0.0, 0.0]}, "go with phase"),
        ({"phase": "landing", "duration": 0.1, "force": [1.0, 0.0, 0.0]}, "phase"),
    ],
)
def test_bad_phase_disturbances_are_refused_naming_the_key(entry: dict, needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        parse_scenario(_hop(1.0, [entry]))


def test_model_error_scales_the_inertia_and_the_delivered_wheel_torque() -> None:
    robot = load_robot("sim")
    nominal = Twin(robot)
    twin = Twin(robot, model_error=ModelError(torso_inertia_scale=1.1, wheel_torque_scale=0.9))
    assert twin.robot.torso.inertia_diag == pytest.approx([1.1 * i for i in robot.torso.inertia_diag])
    tau = np.array([1.0, -2.0, 100.0])
    limit = robot.limits.wheel_torque_max
    assert nominal.limit_wheel_torques(tau) == pytest.approx([1.0, -2.0, limit])
    assert twin.limit_wheel_torques(tau) == pytest.approx([0.9, -1.8, 0.9 * limit])


def _write(tmp_path: Path, axes: str, name: str = "t", extra: str = "") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(
        f'[sweep]\nname = "{name}"\nscenario = "{HOP}"\nduration = 2.4\n{extra}\n'
        f'[push]\nafter = 1.5\nphase = "touchdown"\n\n[axes]\n{axes}\n'
    )
    return path


def test_grid_and_random_points_and_their_validation(tmp_path: Path) -> None:
    grid = load_sweep(_write(tmp_path, "impulse_ns = [1.0, 2.0, 3.0]\ndirection_deg = [0.0, 90.0]\nseed = [0, 1]"))
    assert len(grid.points) == 12 and grid.points[1] == {"impulse_ns": 1.0, "direction_deg": 0.0, "seed": 1}
    spec = 'mode = "random"\nsamples = 5\nseed = 3'
    axes = 'impulse_ns = {min = 0.0, max = 10.0}\nphase = ["apex", "touchdown"]\nseed = {min = 0, max = 9}'
    first, again = (load_sweep(_write(tmp_path, axes, extra=spec)).points for _ in range(2))
    assert first == again and len(first) == 5  # drawn from the sweep's seed
    assert all(0.0 <= p["impulse_ns"] <= 10.0 and isinstance(p["seed"], int) for p in first)
    with pytest.raises(SweepError, match="'speed'"):
        load_sweep(_write(tmp_path, "speed = [1.0]"))
    with pytest.raises(SweepError, match="impulse_ns axis"):
        run_sweep(load_sweep(_write(tmp_path, "direction_deg = [0.0]")), tmp_path / "o")
    with pytest.raises(SweepError, match="torso_mass_scale"):  # every point is validated before any runs
        run_sweep(load_sweep(_write(tmp_path, '"model_error.torso_mass_scale" = [1.0, -1.0]')), tmp_path / "o")


def _comparable(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in sorted(rows, key=lambda r: r["point"])]


# 40 N·s falls in both directions (30 N·s at 90° survives since issue 21 item 4's weights)
AXES = 'impulse_ns = [4.0, 40.0]\ndirection_deg = [0.0, 90.0]\n"mpc.rate_hz" = [100.0]'


def test_sweep_cli_writes_the_table_and_figures_resumes_and_keeps_a_failed_point(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _write(tmp_path, 'impulse_ns = [4.0, 30.0]\n"mpc.rate_hz" = [100.0, 300.0]')  # 300 Hz: not whole ms
    out = tmp_path / "out"
    assert main(["sim", "sweep", str(path), "--out", str(out), "--workers", "2", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert (summary["points"], summary["ran"], summary["skipped"]) == (4, 4, 0)
    assert summary["serial_s"] > 0 and summary["wall_s"] > 0
    rows = read_rows(out / "results.csv")
    assert sorted(r["point"] for r in rows) == [0, 1, 2, 3]
    failed = [r for r in rows if r["error"] is not None]
    assert {r["mpc.rate_hz"] for r in failed} == {300.0} and all("300" in r["error"] for r in failed)
    ok = {r["impulse_ns"]: r for r in rows if r["error"] is None}
    assert ok[4.0]["fell"] is False and ok[30.0]["fell"] is True and ok[30.0]["push_force_n"] == 300.0
    assert all(r["push_t_start"] >= 1.5 and r["hops"] > 0 for r in ok.values())
    assert {p.name for p in out.glob("*.png")} >= {"largest_impulse.png", "distributions.png"}
    # an interrupted sweep resumes: drop the last row, run again, only that point runs
    lines = (out / "results.csv").read_text().splitlines(keepends=True)
    (out / "results.csv").write_text("".join(lines[:-1]))
    assert main(["sim", "sweep", str(path), "--out", str(out), "--workers", "1", "--json", "--quiet"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert (again["ran"], again["skipped"]) == (1, 3)
    assert _comparable(read_rows(out / "results.csv")) == _comparable(rows)


def _start(argv: list[str], log: Path) -> subprocess.Popen[bytes]:
    with log.open("wb") as f:
        return subprocess.Popen([sys.executable, "-m", *argv], cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)


def test_a_sweep_on_a_real_dask_cluster_gives_the_rows_of_a_local_run(tmp_path: Path) -> None:
    port = free_loopback_port()
    address = f"tcp://127.0.0.1:{port}"
    scheduler = _start(
        ["distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
        tmp_path / "scheduler.log",
    )
    worker_argv = ["distributed.cli.dask_worker", address, "--nthreads", "1", "--nworkers", "2"]
    worker = _start([*worker_argv, "--host", "127.0.0.1", "--no-dashboard"], tmp_path / "worker.log")
    try:
        from distributed import Client

        with Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=120)
        sweep = load_sweep(_write(tmp_path, AXES))
        remote = run_sweep(sweep, tmp_path / "cluster", cluster=address, progress=False, figures=False)
        hosts = {r["host"] for r in remote.rows}
        local = run_sweep(sweep, tmp_path / "local", workers=2, progress=False, figures=False)
    finally:
        for p in (worker, scheduler):
            p.terminate()
        for p in (worker, scheduler):
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
    assert remote.ran == 4 and all(r["error"] is None for r in remote.rows), remote.rows
    assert hosts and _comparable(remote.rows) == _comparable(local.rows)
    assert _comparable(read_rows(tmp_path / "cluster" / "results.csv")) == _comparable(local.rows)
    assert [r["fell"] for r in _comparable(local.rows)] == [False, False, True, True]


def test_the_sweep_cli_refuses_a_bad_file_with_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = _write(tmp_path, "impulse_ns = 3.0")
    assert main(["sim", "sweep", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "impulse_ns" in capsys.readouterr().err


def test_a_table_of_other_columns_is_refused_and_cells_read_back_as_written(tmp_path: Path) -> None:
    from sim.sweep_table import Table, columns

    path = tmp_path / "results.csv"
    row = {"point": 0, "phase": "apex", "impulse_ns": 2.5, "fell": False, "error": None, "refused": "no: [1, 2]"}
    with Table(path, columns(["phase", "impulse_ns"]), "0123456789012345") as table:
        table.append(row)
    back = read_rows(path)[0]
    assert back["sweep_hash"] == "0123456789012345"  # text, not the number its digits spell
    assert {k: back[k] for k in row} == row
    with Table(path, columns(["phase", "impulse_ns"]), "0123456789012345") as again:
        assert set(again.done) == {0}  # resumed: the point is done
    with pytest.raises(SweepError, match="another --out"):
        Table(path, columns(["seed"]), "0123456789012345")


@pytest.mark.parametrize("path", sorted((config_dir() / "sweeps").glob("*.toml")), ids=lambda p: p.stem)
def test_every_published_sweep_file_validates_every_point(path: Path) -> None:
    from sim.sweep_spec import build_tasks

    sweep = load_sweep(path)
    tasks = build_tasks(sweep)
    assert len(tasks) == len(sweep.points) >= 1 and sweep.name == path.stem
    assert all(t.push_force_n is not None for t in tasks)
