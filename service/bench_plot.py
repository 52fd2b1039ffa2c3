"""The figure of one ``archer bench mpc`` run (``--plot FILE``; matplotlib, Agg).

Three panels of a :class:`service.bench.MpcBenchRun`:

- every update's time over the plant's time, coloured by the impacts in its horizon, its
  kernel floor below it, stance shaded: a slow stretch where the floor rises too is the
  machine running the same work slower; a slow update alone, with an impact, is the code's path;
- the histogram of update times (unpaced and paced) with their p50 and p99, and the 5 ms line
  (2× headroom on the 100 Hz period, issue 3's target);
- the stages' p50 (ms) of the summary.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from service.bench import MpcBenchRun

#: Update time with 2× headroom on a 100 Hz period (ms).
TARGET_MS = 5.0
#: Marker colour per number of impacts in the horizon (0, 1, 2+).
IMPACT_COLORS = ("#1f77b4", "#ff7f0e", "#d62728")


def plot_mpc_bench(run: MpcBenchRun, title: str = "") -> Figure:
    """The run's figure (see the module docstring)."""
    s = run.summary
    fig = plt.figure(figsize=(12, 7.5), layout="constrained")
    grid = fig.add_gridspec(2, 3)
    series = fig.add_subplot(grid[0, :])
    hist = fig.add_subplot(grid[1, :2])
    stages = fig.add_subplot(grid[1, 2])

    t = run.t_s
    if t.size:
        edges = np.flatnonzero(np.diff(np.r_[0, run.contact.astype(int), 0]))
        for start, stop in zip(edges[::2], edges[1::2], strict=True):
            series.axvspan(t[start], t[min(stop, t.size - 1)], color="0.9", lw=0)
    for n_impacts, (color, label) in enumerate(
        zip(IMPACT_COLORS, ("0 impacts", "1 impact", "2+ impacts"), strict=True)
    ):
        sel = run.impacts == n_impacts if n_impacts < len(IMPACT_COLORS) - 1 else run.impacts >= n_impacts
        series.scatter(
            t[sel], run.update_ms[sel], s=6, color=color, label=f"update, {label} in the horizon ({sel.sum()})"
        )
    series.plot(t, run.floor_ms, color="0.3", lw=0.8, label="kernel floor (Pinocchio + OSQP)")
    series.axhline(TARGET_MS, color="k", ls="--", lw=0.8, label=f"{TARGET_MS:g} ms")
    series.set_xlabel("plant time (s); stance shaded")
    series.set_ylabel("ms")
    series.set_ylim(0.0, 1.35 * max(TARGET_MS, float(np.max(run.update_ms, initial=0.0))))  # room for the legend
    series.legend(loc="upper right", fontsize=8, ncols=2)
    series.set_title(
        f"update p50 {s['update_ms']['p50']:.2f} / p99 {s['update_ms']['p99']:.2f} ms, "
        f"floor p50 {s['kernel_floor_ms']['p50']:.2f} ms (ratio {s['ratio_to_floor']}), "
        f"N = {s['N']}, {s['sqp_iterations']} SQP passes, {s['updates']} updates"
    )

    top = max(float(np.max(run.update_ms, initial=0.0)), float(np.max(run.paced_ms, initial=0.0)), TARGET_MS)
    bins = np.linspace(0.0, top * 1.02, 80).tolist()
    for values, key, color, name in (
        (run.update_ms, "update_ms", "#1f77b4", "unpaced"),
        (run.paced_ms, "update_paced_ms", "#2ca02c", "paced at the service's rate"),
    ):
        hist.hist(values, bins=bins, color=color, alpha=0.5, label=name)
        for q, ls in (("p50", "-"), ("p99", ":")):
            hist.axvline(s[key][q], color=color, ls=ls, lw=1.2, label=f"{name} {q} {s[key][q]:.2f} ms")
    hist.axvline(TARGET_MS, color="k", ls="--", lw=0.8)
    hist.set_yscale("log")
    hist.set_xlabel("update time (ms)")
    hist.set_ylabel("updates")
    hist.legend(fontsize=8)

    names = list(s["stages_ms"])
    stages.barh(names, [s["stages_ms"][n]["p50"] for n in names], color="#9467bd")
    stages.invert_yaxis()
    stages.set_xlabel("stage p50 (ms, both SQP passes)")
    if title:
        fig.suptitle(title)
    return fig
