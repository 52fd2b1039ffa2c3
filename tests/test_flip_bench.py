"""The flip benchmark (``archer bench flips``): the default request's runs, the verdict, the summary's keys.

The 5-seed bench is measured (docs/decisions.md), not run here: one seed with the ±10 % model error is.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from support import documented_bench_keys

from deploy.commands.bench import ALL_TARGETS, TARGETS
from sim.flip_bench import DEFAULT, FlipBenchSpec, flip_task, run_flip_bench, stayed_running
from sim.sweep_envelope import model_error

ROOT = Path(__file__).resolve().parents[1]


def test_the_bench_is_the_default_request_over_five_seeds_with_the_envelopes_model_error() -> None:
    assert DEFAULT.axes == ("pitch", "roll") and DEFAULT.seeds == (0, 1, 2, 3, 4)
    assert DEFAULT.model_error_fraction == 0.1 and DEFAULT.limits == "sim"
    task = flip_task(DEFAULT, 0, "roll", 3)
    trajectory = task.scenario.trajectory
    assert trajectory is not None and trajectory.kind == "flip" and trajectory.axis == "roll"
    assert trajectory.height == 0.0  # the default request (no height): the stack fills in the boost
    assert task.scenario.scenario.seed == 3 and task.delay == "fixed:10"
    scales = model_error(3, 0.1)
    assert task.scenario.model_error.torso_mass_scale == scales["torso_mass_scale"] != 1.0
    noise_only = flip_task(FlipBenchSpec(model_error_fraction=0.0), 0, "roll", 3)
    assert noise_only.scenario.model_error.torso_mass_scale == 1.0
    assert "flips" in TARGETS and "flips" not in ALL_TARGETS


def test_stayed_running_means_no_state_after_the_first_running() -> None:
    armed, running = [0.0, "ARMED", "armed: autostart"], [0.01, "RUNNING", "fresh plan: tracking"]
    assert stayed_running([armed, running])
    assert not stayed_running([armed, running, [2.0, "SAFE", "stale plan"], [2.1, "RUNNING", "fresh plan"]])
    assert not stayed_running([armed, running, [2.0, "FAULT", "tilt_limit"]])
    assert not stayed_running([armed]) and not stayed_running(None)


def test_a_default_roll_flip_with_a_seeds_model_error_flies_and_the_summary_is_documented() -> None:
    bench = run_flip_bench(FlipBenchSpec(axes=("roll",), seeds=(1,)), workers=1)
    summary = bench.summary()
    assert set(summary) | {"cpus", "idle"} == set().union(*documented_bench_keys("flips"))
    roll = summary["axes"]["roll"]
    assert (roll["flown"], roll["total"], summary["flown"], summary["total"]) == (1, 1, 1, 1), roll
    (seed,) = roll["seeds"]
    assert seed["seed"] == 1 and seed["stayed_running"] is True and seed["fell"] is False, seed
    assert 350.0 <= abs(seed["turned_deg"]) <= 370.0 and seed["landing_tilt_deg"] < 10.0, seed
    assert seed["max_tilt_deg"] < 10.0 and seed["error"] is None and seed["refused"] is None, seed


def test_a_bad_model_error_fraction_is_refused_naming_the_range() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "bench", "flips", "--model-error", "2", "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 2 and "must be in [0, 0.5]" in out.stderr, out.stderr
    assert out.stdout == ""
