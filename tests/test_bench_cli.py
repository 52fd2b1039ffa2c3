"""`archer bench` prints one JSON object with the DESIGN's keys (numbers are measured, not asserted)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from support import ROOT

from deploy.errors import DeployError


def _bench(*args: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "bench", *args, "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=600, check=True,
    )  # fmt: skip
    lines = [line for line in out.stdout.splitlines() if line.strip()]
    assert len(lines) == 1, out.stdout
    target = args[0]
    assert f"archer bench {target}: " in out.stderr and f"archer bench {target}: done in " in out.stderr, out.stderr
    result: dict = json.loads(lines[0])
    return result


def test_bench_mpc_reports_update_stages_and_kernel_floor() -> None:
    result = _bench("mpc", "--updates", "20")
    assert {"update_ms", "stages_ms", "kernel_floor_ms", "ratio_to_floor", "N", "sqp_iterations"} <= set(result)
    assert result["N"] == 20 and result["sqp_iterations"] == 2
    assert result["rollout"] == result["osqp"] == "native"  # the defaults, the kernel built
    assert 0.0 < result["update_ms"]["p50"] <= result["update_ms"]["p99"]
    assert 0.0 < result["update_paced_ms"]["p50"] <= result["update_paced_ms"]["p99"]
    assert result["ratio_to_floor"] > 1.0  # the floor is part of the update
    assert {"linearize", "discretize", "qp_solve"} <= set(result["stages_ms"])


def test_bench_loop_reports_periods_and_overruns() -> None:
    result = _bench("loop", "--seconds", "1")
    assert set(result["period_ms"]) == {"p50", "p99", "max"}
    assert 0.0 < result["period_ms"]["p50"] <= result["period_ms"]["p99"] <= result["period_ms"]["max"]
    assert 0.0 <= result["overrun_fraction"] <= 1.0
    assert result["cycles"] > 100
    assert set(result["handoff_dropped"]) == {"state", "truth", "lowlevel_status"}
    assert all(isinstance(n, int) and n >= 0 for n in result["handoff_dropped"].values())


def test_bench_refuses_a_count_or_duration_that_measures_nothing() -> None:
    for args, message in (
        (("mpc", "--updates", "0"), "'0' must be at least 1"),
        (("mpc", "--updates", "ten"), "'ten' is not a whole number"),
        (("loop", "--seconds", "-1"), "must be a finite duration > 0 s"),
    ):
        out = subprocess.run(
            [sys.executable, "-m", "deploy.cli", "bench", *args, "--json"],
            cwd=ROOT, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert out.returncode == 2 and message in out.stderr, (args, out.stderr)
        assert out.stdout == ""


def test_bench_mpc_draws_its_figure(tmp_path: Path) -> None:
    figure = tmp_path / "mpc.png"
    result = _bench("mpc", "--updates", "20", "--plot", str(figure))
    assert result["plot"] == str(figure)
    data = figure.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000  # a drawn figure, not an empty canvas


def test_bench_refuses_a_figure_it_could_not_write(tmp_path: Path) -> None:
    for path, message in (
        (tmp_path / "missing" / "mpc.png", "does not exist"),
        (tmp_path / "mpc.txt", "must end in one of .png, .svg, .pdf"),
    ):
        out = subprocess.run(
            [sys.executable, "-m", "deploy.cli", "bench", "mpc", "--plot", str(path), "--json"],
            cwd=ROOT, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert out.returncode == 2 and message in out.stderr, (path, out.stderr)
        assert not path.exists()
    figure = tmp_path / "loop.png"
    out = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "bench", "loop", "--plot", str(figure), "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 2 and "--plot draws the mpc or envelope figure, not loop's" in out.stderr, out.stderr
    assert out.stdout == "" and not figure.exists()


def test_the_figure_draws_every_update_once_by_its_impacts() -> None:
    from matplotlib.collections import PathCollection

    from service.bench import run_mpc_bench
    from service.bench_plot import plot_mpc_bench

    run = run_mpc_bench(updates=40, warmup=2)
    series = plot_mpc_bench(run).axes[0]
    drawn = [c.get_offsets() for c in series.collections if isinstance(c, PathCollection)]
    assert sum(len(d) for d in drawn) == run.update_ms.size == 40
    points = {(float(x), float(y)) for d in drawn for x, y in d}
    assert points == {(float(t), float(u)) for t, u in zip(run.t_s, run.update_ms, strict=True)}
    assert run.summary["update_ms"]["p50"] == round(float(np.percentile(run.update_ms, 50)), 4)


def test_a_loop_that_completes_every_cycle_completes_all_of_them() -> None:
    from deploy.commands.bench import completed_fraction
    from lowlevel.backends.canopen_drives import CycleStats

    before = CycleStats(cycles=40, complete=39, skipped=1)
    # a window opened just after a late cycle: 502 cycles run in 1.0 s at 500 Hz, all complete
    assert completed_fraction(before, CycleStats(cycles=542, complete=541, skipped=1)) == 1.0
    # two periods skipped and one TPDO missing out of 500 scheduled periods
    assert completed_fraction(before, CycleStats(cycles=538, complete=536, skipped=3)) == 497 / 500
    with pytest.raises(DeployError, match="no cycle ran"):
        completed_fraction(before, before)


def test_bench_hil_reports_a_real_time_bus_within_its_bounds() -> None:
    result = _bench("hil", "--seconds", "1")
    assert result["supervisor"] == "ARMED"
    assert 0.0 < result["cycles_completed_fraction"] <= 1.0
    assert 0.0 < result["bus_load_fraction"] < 1.0
    assert 0.0 < result["sync_to_tpdo_ms"]["p50"] <= result["sync_to_tpdo_ms"]["p99"]
    assert result["rate_hz"] == 500.0 and result["realtime_factor"] > 0.0
    assert set(result["handoff_dropped"]) == {"state", "truth", "lowlevel_status", "lowlevel_can"}
    assert all(isinstance(n, int) and n >= 0 for n in result["handoff_dropped"].values())
    # mocap over NatNet through the bridge, as in the hil profile: what the lowlevel accepted the bridge published
    assert 0.0 < result["mocap_latency_ms"]["p50"] <= result["mocap_latency_ms"]["p99"]
    assert 0 < result["mocap_samples"] <= result["mocap_published"]
