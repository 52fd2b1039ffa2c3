"""The envelope benchmark's bisection and summary on a 2-point sweep (the full one is measured, not tested)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
from support import documented_bench_keys

from sim.sweep_envelope import (
    FULL,
    QUICK,
    Cell,
    EnvelopeSpec,
    model_error,
    replay_cached,
    run_envelope,
    spec_hash,
    write_envelope_figure,
)
from sim.sweep_table import read_rows

ROOT = Path(__file__).resolve().parents[1]


def test_the_published_sweep_is_the_issues() -> None:
    assert len(FULL.directions_deg) == 8 and len(FULL.phases) == 4 and len(FULL.seeds) == 5
    assert FULL.model_error_fraction == 0.1 and FULL.steps == 6 and QUICK.steps == 3
    scales = [model_error(s, 0.1) for s in FULL.seeds]
    assert all(0.9 <= v <= 1.1 for m in scales for v in m.values()) and len({tuple(m.values()) for m in scales}) == 5


def test_two_points_bisect_and_the_summary_has_the_documented_shape(tmp_path: Path) -> None:
    # one cell, two bisection steps on [0, 48] to 12 N·s: 24 N·s at 45° survives (since the saturated
    # position error of issue 21 item 4; it fell before), then 36 N·s falls (6 m/s)
    spec = EnvelopeSpec(
        directions_deg=(45.0,), phases=("apex",), seeds=(0,), impulse_max_ns=48.0, tolerance_ns=12.0,
        duration_s=3.5, push_after_s=1.5,
    )  # fmt: skip
    envelope = run_envelope(spec, workers=1)
    summary = envelope.summary()
    assert [(r["impulse_ns"], r["fell"]) for r in envelope.rows] == [(24.0, False), (36.0, True)]
    assert (envelope.cells[0].lo, envelope.cells[0].hi) == (24.0, 36.0)
    assert summary["points"] == 2 and summary["seeds"] == 1 and summary["limits"] == "sim" and summary["failed"] == 0
    largest = summary["largest_survived_impulse_ns"]
    assert largest == {"min": 24.0, "by_direction": {"45": 24.0}, "by_phase": {"apex": 24.0}}
    assert set(summary) | {"cpus", "idle"} == set().union(*documented_bench_keys("envelope")) - {"plot"}
    png = write_envelope_figure(envelope, tmp_path / "envelope.png")
    assert png.stat().st_size > 10_000


#: Two cells (45° and 135° at the apex, seed 0), two bisection steps on [0, 48] to 12 N·s, 3.5 s runs.
TINY = EnvelopeSpec(
    directions_deg=(45.0, 135.0), phases=("apex",), seeds=(0,), impulse_max_ns=48.0, tolerance_ns=12.0,
    duration_s=3.5, push_after_s=1.5,
)  # fmt: skip
#: What differs between an uninterrupted and a resumed run: the session's own timing and count.
_SESSION_KEYS = ("serial_s", "wall_s", "from_table")


def _same(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in _SESSION_KEYS}


def test_an_interrupted_envelope_resumes_from_its_table_and_gives_the_uninterrupted_summary(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert TINY.steps == 2
    full_table = tmp_path / "full.csv"
    uninterrupted = run_envelope(TINY, workers=2, table=full_table)
    assert uninterrupted.from_table == 0 and uninterrupted.summary()["points"] == 4
    written = read_rows(full_table)
    assert sorted(r["point"] for r in written) == [0, 1, 2, 3]  # cell × steps + step, each once
    # interrupted after the first round: the table holds both cells' first steps (what a killed run flushed)
    lines = full_table.read_text(encoding="utf-8").splitlines(keepends=True)
    first_round = [line for line, row in zip(lines[1:], written, strict=True) if row["point"] in (0, 2)]
    table = tmp_path / "interrupted.csv"
    table.write_text(lines[0] + "".join(first_round), encoding="utf-8")
    capsys.readouterr()
    resumed = run_envelope(TINY, workers=2, table=table, progress=True)
    assert "envelope: 2 of 4 runs from the table" in capsys.readouterr().err
    assert resumed.from_table == 2
    rows = read_rows(table)
    assert sorted(r["point"] for r in rows[:2]) == [0, 2]  # the rows kept, in completion order
    assert sorted(r["point"] for r in rows[2:]) == [1, 3]  # only the second steps ran
    assert resumed.serial_s == pytest.approx(sum(r["wall_s"] for r in rows[2:]))
    assert _same(resumed.summary()) == _same(uninterrupted.summary())
    assert [(c.lo, c.hi, c.runs) for c in resumed.cells] == [(c.lo, c.hi, c.runs) for c in uninterrupted.cells]
    assert [r["impulse_ns"] for r in resumed.rows] == [r["impulse_ns"] for r in uninterrupted.rows]
    # done: nothing runs again (no cluster is started), the table is unchanged
    again = run_envelope(TINY, table=table)
    assert again.from_table == 4 and again.serial_s == 0.0 and len(read_rows(table)) == 4
    assert _same(again.summary()) == _same(uninterrupted.summary())


def test_another_spec_does_not_reuse_the_rows() -> None:
    keys = {spec_hash(s) for s in (TINY, replace(TINY, seeds=(1,)), replace(TINY, limits="hardware"), FULL, QUICK)}
    assert len(keys) == 5 and spec_hash(TINY) == spec_hash(replace(TINY))


def test_a_cached_step_whose_worker_died_is_run_again_and_a_run_that_raised_is_not() -> None:
    def cell() -> Cell:
        return Cell(45.0, "apex", 0, 0.0, 48.0)

    survived = {"impulse_ns": 24.0, "fell": False, "error": None}
    lost = {"impulse_ns": 24.0, "fell": None, "error": "worker lost: KilledWorker: ..."}
    raised = {"impulse_ns": 24.0, "fell": None, "error": "SimError: the QP diverged"}
    ahead = cell()
    assert replay_cached(TINY, [ahead], {0: survived}) == [survived] and (ahead.lo, ahead.runs) == (24.0, 1)
    again = cell()
    assert replay_cached(TINY, [again], {0: lost}) == [] and (again.lo, again.hi, again.runs) == (0.0, 48.0, 0)
    fell = cell()
    assert replay_cached(TINY, [fell], {0: raised}) == [raised] and (fell.hi, fell.errors) == (24.0, [raised["error"]])
