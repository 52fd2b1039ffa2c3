"""The sweep's figures (matplotlib Agg PNGs), each drawn when its columns vary in the rows.

- ``success_impulse_direction.png``: fraction of runs that did not fall per
  (``direction_deg``, ``impulse_ns``) cell, over every other parameter;
- ``success_model_error.png``: the same per (``model_error.torso_mass_scale``,
  ``model_error.spring_stiffness_scale``);
- ``largest_impulse.png``: per direction, the largest impulse (N·s) of the grid that
  every run at it and at every smaller impulse survived (polar bars);
- ``distributions.png``: histograms of ``apex_height_std`` (m) and ``xy_rmse`` (m, the
  tracking error) over the runs that did not fall.

A row with an ``error`` counts in no figure.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def _ok(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    return [r for r in rows if r.get("error") is None and r.get("fell") is not None]


def _values(rows: Sequence[dict[str, Any]], key: str) -> list[Any]:
    return sorted({r[key] for r in rows if r.get(key) is not None})


def success_grid(
    rows: Sequence[dict[str, Any]], x_key: str, y_key: str
) -> tuple[list[Any], list[Any], np.ndarray] | None:
    """``(xs, ys, fraction[y, x])`` of runs that did not fall per cell (NaN: no run), or ``None``."""
    ok = [r for r in _ok(rows) if r.get(x_key) is not None and r.get(y_key) is not None]
    xs, ys = _values(ok, x_key), _values(ok, y_key)
    if not ok or (len(xs) < 2 and len(ys) < 2):
        return None
    survived: dict[tuple[Any, Any], list[bool]] = defaultdict(list)
    for r in ok:
        survived[(r[x_key], r[y_key])].append(not r["fell"])
    grid = np.full((len(ys), len(xs)), np.nan)
    for (x, y), s in survived.items():
        grid[ys.index(y), xs.index(x)] = float(np.mean(s))
    return xs, ys, grid


def largest_survived(rows: Sequence[dict[str, Any]]) -> dict[float, float]:
    """Per ``direction_deg`` (0 without that axis): the largest ``impulse_ns`` with every run at it and below
    not fallen (0 if none)."""
    ok = _ok(rows)
    by: dict[float, dict[float, bool]] = defaultdict(dict)
    for r in ok:
        if r.get("impulse_ns") is None:
            continue
        cell = by[float(r.get("direction_deg") or 0.0)]  # no direction axis: the push is along +x
        j = float(r["impulse_ns"])
        cell[j] = cell.get(j, True) and not r["fell"]
    out: dict[float, float] = {}
    for direction, cells in sorted(by.items()):
        best = 0.0
        for j in sorted(cells):
            if not cells[j]:
                break
            best = j
        out[direction] = best
    return out


def _heatmap(path: Path, data: tuple[list[Any], list[Any], np.ndarray], x: str, y: str, title: str) -> Path:
    xs, ys, grid = data
    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    im = ax.imshow(grid, origin="lower", aspect="auto", vmin=0.0, vmax=1.0, cmap="RdYlGn")
    ax.set_xticks(range(len(xs)), [f"{v:g}" if isinstance(v, float) else str(v) for v in xs])
    ax.set_yticks(range(len(ys)), [f"{v:g}" if isinstance(v, float) else str(v) for v in ys])
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    ax.set_title(title)
    fig.colorbar(im, ax=ax, label="fraction not fallen")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_largest_impulse(by_direction: dict[float, float], path: Path, title: str) -> Path:
    """Polar bars of the largest survived impulse (N·s) per direction (deg)."""
    fig = plt.figure(figsize=(5.6, 5.6))
    ax = fig.add_subplot(projection="polar")
    angles = [math.radians(d) for d in by_direction]
    width = 2 * math.pi / max(len(by_direction), 1) * 0.8
    ax.bar(angles, list(by_direction.values()), width=width, color="tab:blue", alpha=0.7)
    for a, v in zip(angles, by_direction.values(), strict=True):
        ax.annotate(f"{v:.1f}", (a, v), ha="center", va="bottom", fontsize=8)
    ax.set_title(f"{title}\nlargest survived impulse (N·s) per push direction", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _distributions(rows: list[dict[str, Any]], path: Path, title: str) -> Path:
    fig, axes = plt.subplots(1, 2, figsize=(9.6, 3.6))
    for ax, key, label in zip(
        axes, ("apex_height_std", "xy_rmse"), ("apex height std (m)", "xy tracking RMSE (m)"), strict=True
    ):
        values = [float(r[key]) for r in rows if r.get(key) is not None]
        ax.hist(values, bins=max(5, min(30, len(values) // 2 or 1)), color="tab:gray")
        ax.set_xlabel(label)
        ax.set_ylabel("runs")
    fig.suptitle(f"{title}: runs that did not fall")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_sweep_figures(rows: Sequence[dict[str, Any]], out_dir: Path, *, title: str) -> list[Path]:
    """Draw the figures the rows support into ``out_dir``; their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    grid = success_grid(rows, "direction_deg", "impulse_ns")
    if grid is not None:
        paths.append(
            _heatmap(out_dir / "success_impulse_direction.png", grid, "direction_deg", "impulse_ns (N·s)", title)
        )
    mass, spring = "model_error.torso_mass_scale", "model_error.spring_stiffness_scale"
    grid = success_grid(rows, spring, mass)
    if grid is not None:
        paths.append(_heatmap(out_dir / "success_model_error.png", grid, spring, mass, title))
    largest = largest_survived(rows)
    if largest:
        paths.append(plot_largest_impulse(largest, out_dir / "largest_impulse.png", title))
    standing = [r for r in _ok(rows) if not r["fell"]]
    if standing:
        paths.append(_distributions(standing, out_dir / "distributions.png", title))
    return paths
