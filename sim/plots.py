"""Figures of a run in the style of the paper's Fig. 6, from plain time series (matplotlib, Agg).

Every function takes a :class:`~sim.metrics.RunSeries` (and, for the plan
figure, a list of :class:`~sim.metrics.PlanTrace`): numpy arrays, no harness
objects, so a recorded session can be plotted the same way. Contact phases are
shaded grey on every time axis. :func:`write_figures` writes them all as PNGs:

- ``positions.png``: x, y, z vs time with the reference;
- ``xy.png``: the path seen from above with the reference (the square / figure-eight);
- ``velocities.png``: world linear velocities (truth and estimate);
- ``orientation.png``: roll, pitch, yaw (ZYX, continuous through pitch ±90°) with the reference;
- ``torques.png``: applied wheel torques with the ±limit;
- ``plan_vs_executed.png``: the MPC's planned horizons over a window against the
  executed x, y, z and roll, pitch, yaw;
- ``overview.png``: Fig. 6 in one page (xy path, x/y vs time, orientation, torques).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import numpy.typing as npt
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from sim.metrics import PlanTrace, RunSeries, rpy_rad

FloatArray = npt.NDArray[np.float64]
#: Seconds of plans shown in ``plan_vs_executed.png`` when no window is given.
PLAN_WINDOW_S = 1.5
_AXES = ("x", "y", "z")
_ANGLES = ("roll", "pitch", "yaw")
_COLORS = ("tab:blue", "tab:orange", "tab:green")


def contact_intervals(t: FloatArray, contact: npt.NDArray[np.bool_]) -> list[tuple[float, float]]:
    """The ``(t_start, t_end)`` intervals (s) where ``contact`` is true."""
    c = np.asarray(contact, dtype=bool)
    if c.size == 0:
        return []
    padded = np.concatenate(([False], c, [False])).astype(np.int8)
    edges = np.diff(padded)
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1
    return [(float(t[s]), float(t[e])) for s, e in zip(starts, ends, strict=True)]


def shade_contacts(ax: Axes, t: FloatArray, contact: npt.NDArray[np.bool_], lo: float = -np.inf) -> None:
    """Shade the contact phases (from ``lo`` s on) of an axis with time on x."""
    for a, b in contact_intervals(t, contact):
        if b >= lo:
            ax.axvspan(a, b, color="0.85", lw=0, zorder=0)


def plot_positions(series: RunSeries, title: str = "") -> Figure:
    """x, y, z (m) vs time with the reference (x, y) and contact phases."""
    fig, axs = plt.subplots(3, 1, sharex=True, figsize=(10, 7), constrained_layout=True)
    for i, ax in enumerate(axs):
        shade_contacts(ax, series.t, series.contact)
        ax.plot(series.t, series.position[:, i], color=_COLORS[i], lw=1.2, label=f"{_AXES[i]} (truth)")
        if series.est_position is not None:
            ax.plot(series.t, series.est_position[:, i], color="k", lw=0.6, ls=":", label="estimate")
        if i < 2:
            ax.plot(series.t, series.ref_position[:, i], color="k", lw=1.0, ls="--", label="reference")
        ax.set_ylabel(f"{_AXES[i]} [m]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axs[-1].set_xlabel("t [s]")
    fig.suptitle(f"{title} — torso position (contact shaded)")
    return fig


def plot_xy(series: RunSeries, title: str = "") -> Figure:
    """The path seen from above (m) with the reference path."""
    fig, ax = plt.subplots(figsize=(6.5, 6), constrained_layout=True)
    ax.plot(series.ref_position[:, 0], series.ref_position[:, 1], "k--", lw=1.0, label="reference")
    ax.plot(series.position[:, 0], series.position[:, 1], color="tab:blue", lw=1.2, label="torso (truth)")
    ax.plot(series.position[0, 0], series.position[0, 1], "go", label="start")
    ax.plot(series.position[-1, 0], series.position[-1, 1], "rs", label="end")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{title} — path from above")
    return fig


def plot_velocities(series: RunSeries, title: str = "") -> Figure:
    """World linear velocities (m/s) vs time, truth and estimate."""
    fig, axs = plt.subplots(3, 1, sharex=True, figsize=(10, 7), constrained_layout=True)
    for i, ax in enumerate(axs):
        shade_contacts(ax, series.t, series.contact)
        ax.plot(series.t, series.velocity[:, i], color=_COLORS[i], lw=1.0, label=f"v{_AXES[i]} (truth)")
        if series.est_velocity is not None:
            ax.plot(series.t, series.est_velocity[:, i], color="k", lw=0.6, ls=":", label="estimate")
        ax.set_ylabel(f"v{_AXES[i]} [m/s]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axs[-1].set_xlabel("t [s]")
    fig.suptitle(f"{title} — linear velocity (world)")
    return fig


def plot_orientation(series: RunSeries, title: str = "") -> Figure:
    """Roll, pitch, yaw (deg, ZYX, continuous: :func:`sim.metrics.rpy_rad`) vs time with the reference."""
    rpy = np.degrees(rpy_rad(series.quat_wxyz))
    ref = np.degrees(rpy_rad(series.ref_quat_wxyz))
    fig, axs = plt.subplots(3, 1, sharex=True, figsize=(10, 7), constrained_layout=True)
    for i, ax in enumerate(axs):
        shade_contacts(ax, series.t, series.contact)
        ax.plot(series.t, rpy[:, i], color=_COLORS[i], lw=1.0, label=f"{_ANGLES[i]} (truth)")
        ax.plot(series.t, ref[:, i], color="k", lw=1.0, ls="--", label="reference")
        ax.set_ylabel(f"{_ANGLES[i]} [deg]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axs[-1].set_xlabel("t [s]")
    fig.suptitle(f"{title} — torso orientation")
    return fig


def plot_torques(series: RunSeries, title: str = "") -> Figure:
    """Applied wheel torques (N·m) with the ±limit, and wheel speeds (rad/s) with theirs."""
    fig, axs = plt.subplots(2, 1, sharex=True, figsize=(10, 6), constrained_layout=True)
    for ax in axs:
        shade_contacts(ax, series.t, series.contact)
    for i in range(3):
        axs[0].plot(series.t, series.wheel_torques[:, i], color=_COLORS[i], lw=0.8, label=f"wheel {i + 1}")
        axs[1].plot(series.t, series.wheel_speeds[:, i], color=_COLORS[i], lw=0.8, label=f"wheel {i + 1}")
    for sign in (-1.0, 1.0):
        axs[0].axhline(sign * series.torque_limit, color="r", ls="--", lw=0.8)
        axs[1].axhline(sign * series.wheel_speed_limit, color="r", ls="--", lw=0.8)
    axs[0].set_ylabel("torque [N·m]")
    axs[1].set_ylabel("speed [rad/s]")
    axs[1].set_xlabel("t [s]")
    for ax in axs:
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    fig.suptitle(f"{title} — wheel torques (limit ±{series.torque_limit:g} N·m) and speeds")
    return fig


def plot_plans(
    series: RunSeries,
    plans: Sequence[PlanTrace],
    window: tuple[float, float] | None = None,
    title: str = "",
) -> Figure:
    """Each MPC horizon (thin) over ``window`` (s; default the last :data:`PLAN_WINDOW_S`) vs the executed state."""
    t = series.t
    lo, hi = window if window is not None else (max(float(t[0]), float(t[-1]) - PLAN_WINDOW_S), float(t[-1]))
    sel = (t >= lo) & (t <= hi)
    executed = rpy_rad(series.quat_wxyz)
    rpy = np.degrees(executed)
    fig, axs = plt.subplots(3, 2, sharex=True, figsize=(12, 7), constrained_layout=True)
    shown = [p for p in plans if lo <= p.t <= hi]
    # each plan's angles on the representation of the executed ones at its start
    at = np.clip(np.searchsorted(t, [p.t for p in shown]), 0, len(t) - 1)
    planned = [np.degrees(rpy_rad(p.quats_wxyz, start=executed[k])) for p, k in zip(shown, at, strict=True)]
    for i in range(3):
        ax_p, ax_q = axs[i, 0], axs[i, 1]
        for ax in (ax_p, ax_q):
            shade_contacts(ax, t[sel], series.contact[sel])
        for p, angles in zip(shown, planned, strict=True):
            ax_p.plot(p.times, p.positions[:, i], color="tab:red", lw=0.5, alpha=0.6)
            ax_q.plot(p.times, angles[:, i], color="tab:red", lw=0.5, alpha=0.6)
        ax_p.plot(t[sel], series.position[sel, i], color=_COLORS[i], lw=1.4, label="executed")
        ax_q.plot(t[sel], rpy[sel, i], color=_COLORS[i], lw=1.4, label="executed")
        ax_p.set_ylabel(f"{_AXES[i]} [m]")
        ax_q.set_ylabel(f"{_ANGLES[i]} [deg]")
        for ax in (ax_p, ax_q):
            ax.grid(alpha=0.3)
    axs[0, 0].plot([], [], color="tab:red", lw=0.5, label="planned (each MPC update)")
    axs[0, 0].legend(loc="upper right", fontsize=8)
    axs[-1, 0].set_xlabel("t [s]")
    axs[-1, 1].set_xlabel("t [s]")
    fig.suptitle(f"{title} — planned vs executed ({lo:.2f}–{hi:.2f} s)")
    return fig


def plot_overview(series: RunSeries, title: str = "") -> Figure:
    """The paper's Fig. 6 on one page: xy path, x and y vs time, orientation, wheel torques."""
    fig = plt.figure(figsize=(13, 8), constrained_layout=True)
    grid = fig.add_gridspec(3, 2, width_ratios=(1.0, 1.6))
    ax_xy = fig.add_subplot(grid[:, 0])
    ax_pos = fig.add_subplot(grid[0, 1])
    ax_rpy = fig.add_subplot(grid[1, 1], sharex=ax_pos)
    ax_tau = fig.add_subplot(grid[2, 1], sharex=ax_pos)
    ax_xy.plot(series.ref_position[:, 0], series.ref_position[:, 1], "k--", lw=1.0, label="reference")
    ax_xy.plot(series.position[:, 0], series.position[:, 1], color="tab:blue", lw=1.2, label="torso")
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_xy.set_xlabel("x [m]")
    ax_xy.set_ylabel("y [m]")
    ax_xy.grid(alpha=0.3)
    ax_xy.legend(fontsize=8)
    for ax in (ax_pos, ax_rpy, ax_tau):
        shade_contacts(ax, series.t, series.contact)
        ax.grid(alpha=0.3)
    for i in range(2):
        ax_pos.plot(series.t, series.position[:, i], color=_COLORS[i], lw=1.0, label=_AXES[i])
        ax_pos.plot(series.t, series.ref_position[:, i], color=_COLORS[i], lw=0.8, ls="--")
    ax_pos.set_ylabel("position [m]")
    ax_pos.legend(loc="upper right", fontsize=8)
    rpy = np.degrees(rpy_rad(series.quat_wxyz))
    ref = np.degrees(rpy_rad(series.ref_quat_wxyz))
    for i in range(3):
        ax_rpy.plot(series.t, rpy[:, i], color=_COLORS[i], lw=0.8, label=_ANGLES[i])
        ax_rpy.plot(series.t, ref[:, i], color=_COLORS[i], lw=0.6, ls="--")
        ax_tau.plot(series.t, series.wheel_torques[:, i], color=_COLORS[i], lw=0.6, label=f"wheel {i + 1}")
    for sign in (-1.0, 1.0):
        ax_tau.axhline(sign * series.torque_limit, color="r", ls="--", lw=0.8)
    ax_rpy.set_ylabel("orientation [deg]")
    ax_rpy.legend(loc="upper right", fontsize=8)
    ax_tau.set_ylabel("torque [N·m]")
    ax_tau.set_xlabel("t [s]")
    ax_tau.legend(loc="upper right", fontsize=8)
    fig.suptitle(f"{title} (dashed: reference; grey: contact)")
    return fig


def write_figures(
    series: RunSeries,
    plans: Sequence[PlanTrace],
    out_dir: Path | str,
    *,
    title: str = "",
    plan_window: tuple[float, float] | None = None,
) -> list[Path]:
    """Write every figure of the module docstring into ``out_dir`` (created); the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures = {
        "overview.png": plot_overview(series, title),
        "positions.png": plot_positions(series, title),
        "xy.png": plot_xy(series, title),
        "velocities.png": plot_velocities(series, title),
        "orientation.png": plot_orientation(series, title),
        "torques.png": plot_torques(series, title),
        "plan_vs_executed.png": plot_plans(series, plans, plan_window, title),
    }
    paths = []
    for name, fig in figures.items():
        path = out / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths
