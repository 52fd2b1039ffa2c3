"""The envelope benchmark's bisection and summary on a 2-point sweep (the full one is measured, not tested)."""

from __future__ import annotations

import re
from pathlib import Path

from sim.sweep_envelope import FULL, QUICK, EnvelopeSpec, model_error, run_envelope, write_envelope_figure

ROOT = Path(__file__).resolve().parents[1]


def _documented_envelope_keys() -> set[str]:
    text = (ROOT / "docs" / "benchmarks.md").read_text(encoding="utf-8")
    section = re.search(r"### `envelope`.*?\n\n(\|.*?)(?:\n\n|\Z)", text, re.S)
    assert section
    return set(re.findall(r"^\| `([^`]+)` \| .* \|$", section.group(1), re.M))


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
    assert set(summary) == _documented_envelope_keys() - {"plot"}  # cpus, idle: added by archer bench
    png = write_envelope_figure(envelope, tmp_path / "envelope.png")
    assert png.stat().st_size > 10_000
