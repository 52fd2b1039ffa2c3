"""The tracking plots: their uPlot configuration, sample windows, live legends and attitude angles.

Three tabs of two plots in a panel docked left. What each shows, and why so:

- y axes are :data:`Y_AXIS_SIZE_PX` wide: uPlot's default 50 px clips the left of a label
  such as ``-2,000`` (the minus sign disappeared from the wheel-speed ticks);
- attitude is the tilt from upright (the angle between the body z axis and world z,
  ``arccos(1 − 2 (x² + y²))`` of the unit quaternion (w, x, y, z), 0..180°) and the heading
  (the twist about world z, ``2 atan2(z, w)``), unwrapped so it never jumps by 360°, held
  while the tilt exceeds :data:`HEADING_TILT_MAX_DEG` (upside down the heading is undefined).
  Euler roll / pitch / yaw jump by ±180° through a flip and read ``0, 0, -0`` when level;
- wheel speeds are scaled to the data (no ±limit lines: the sim limit of 2500 rad/s flattened
  every real trace to zero); the limit is in the title. Torques keep their ±limit lines;
- the legends are markdown lines under each plot with the newest value of every series
  (uPlot's own legend shows values only under the mouse, ``--`` otherwise).
"""

from __future__ import annotations

import html
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import viser
import viser.uplot as uplot
from numpy.typing import ArrayLike
from viser._gui_handles import PanelHandle  # not re-exported by viser 1.1

from dashboard.history import Window
from dashboard.kinematics import RobotGeometry

RED, GREEN, BLUE, GREY = "#d62728", "#2ca02c", "#1f77b4", "#888888"
#: Width of every y axis (labels, ticks and gap), px.
Y_AXIS_SIZE_PX = 64
#: Above this tilt from upright, deg, the heading is held (undefined upside down).
HEADING_TILT_MAX_DEG = 120.0


def tilt_deg(quat_wxyz: ArrayLike) -> float:
    """Angle between the body z axis and world z of the unit quaternion (w, x, y, z), deg in [0, 180]."""
    _, x, y, _ = (float(c) for c in np.asarray(quat_wxyz, dtype=float))
    cos_tilt = min(1.0, max(-1.0, 1.0 - 2.0 * (x * x + y * y)))
    return math.degrees(math.acos(cos_tilt))


def heading_rad(quat_wxyz: ArrayLike) -> float:
    """The twist about world z of the quaternion (w, x, y, z), rad in (−π, π]: ``2 atan2(z, w)`` wrapped."""
    w, _, _, z = (float(c) for c in np.asarray(quat_wxyz, dtype=float))
    return math.remainder(2.0 * math.atan2(z, w), 2.0 * math.pi)


class Unwrapper:
    """An angle made continuous: each new value (rad) is moved by a multiple of 2π to within π of the last."""

    def __init__(self) -> None:
        self._last: float | None = None

    def __call__(self, angle_rad: float) -> float:
        if self._last is None or not math.isfinite(self._last):
            self._last = angle_rad
        else:
            self._last += math.remainder(angle_rad - self._last, 2.0 * math.pi)
        return self._last

    def hold(self, fallback_rad: float = 0.0) -> float:
        """The last value (``fallback_rad`` before any)."""
        return fallback_rad if self._last is None else self._last

    def reset(self) -> None:
        self._last = None


class Attitude:
    """(tilt deg, unwrapped heading deg) of a stream of quaternions; the heading held while tilted past the max."""

    def __init__(self) -> None:
        self._heading = Unwrapper()

    def __call__(self, quat_wxyz: ArrayLike) -> tuple[float, float]:
        tilt = tilt_deg(quat_wxyz)
        heading = self._heading.hold() if tilt > HEADING_TILT_MAX_DEG else self._heading(heading_rad(quat_wxyz))
        return tilt, math.degrees(heading)

    def reset(self) -> None:
        self._heading.reset()


@dataclass(frozen=True)
class Series:
    """One plotted series: legend ``label``, ``color``, ``dashed``; ``legend`` False for the ±limit lines."""

    label: str
    color: str
    dashed: bool = False
    legend: bool = True


@dataclass(frozen=True)
class PlotSpec:
    """A plot: its window name, title, series and the number format of its legend values."""

    name: str
    title: str
    series: tuple[Series, ...]
    fmt: str = ".2f"


def _actual_vs_ref(names: Sequence[str], refs: Sequence[str]) -> tuple[Series, ...]:
    colors = (RED, GREEN, BLUE)
    return tuple(s for n, r, c in zip(names, refs, colors, strict=False) for s in (Series(n, c), Series(r, c, True)))


def plot_specs(geometry: RobotGeometry) -> dict[str, tuple[str, tuple[PlotSpec, ...]]]:
    """The plots by tab: ``{tab: (icon name, specs)}``."""
    tau, w = geometry.wheel_torque_max, geometry.wheel_speed_max
    limits = (Series("+max", GREY, True, False), Series("−max", GREY, True, False))
    wheels = (Series("1", RED), Series("2", GREEN), Series("3", BLUE))
    return {
        "Tracking": (
            "CHART_LINE",
            (
                PlotSpec(
                    "position",
                    "position (m): actual, reference dashed (= actual when none)",
                    _actual_vs_ref(("x", "y", "z"), ("x ref", "y ref", "z plan")),
                ),
                PlotSpec(
                    "attitude",
                    "tilt from upright, heading (deg, unwrapped)",
                    _actual_vs_ref(("tilt", "heading"), ("tilt ref", "heading ref")),
                    ".1f",
                ),
            ),
        ),
        "Wheels": (
            "STEERING_WHEEL",
            (
                PlotSpec(
                    "wheel_torques",
                    f"wheel torques τ (N·m), limit ±{tau:g}",
                    tuple(Series(f"τ{s.label}", s.color) for s in wheels) + limits,
                ),
                PlotSpec(
                    "wheel_speeds",
                    f"wheel speeds ω (rad/s), limit ±{w:g}",
                    tuple(Series(f"ω{s.label}", s.color) for s in wheels),
                    ".0f",
                ),
            ),
        ),
        "Timing": (
            "CLOCK",
            (
                PlotSpec("mpc", "MPC solve time (ms)", (Series("solve", BLUE),)),
                PlotSpec(
                    "loop",
                    "lowlevel loop period (ms)",
                    (Series("p50", GREEN), Series("p99", RED), Series("max", GREY, True)),
                ),
            ),
        ),
    }


def legend_text(spec: PlotSpec, window: Window) -> str:
    """The live legend of ``spec``: a colour mark, the label and the newest value of each legend series."""
    columns = window.columns()
    if len(columns[0]) == 0:
        return " · ".join(f"<span style='color:{s.color}'>■</span> {html.escape(s.label)} —" for s in spec.series)
    parts = []
    for series, column in zip(spec.series, columns[1:], strict=True):
        if series.legend:
            value = float(column[-1])
            parts.append(
                f"<span style='color:{series.color}'>■</span> {html.escape(series.label)} **{value:{spec.fmt}}**"
            )
    return " · ".join(parts)


class Plots:
    """The plot handles, their windows and legends; :meth:`update` pushes the windows to the browsers."""

    def __init__(self, geometry: RobotGeometry, capacity: int, window_s: float) -> None:
        self.tabs = plot_specs(geometry)
        self.specs = {spec.name: spec for _, specs in self.tabs.values() for spec in specs}
        self.windows = {name: Window(len(spec.series), capacity, window_s) for name, spec in self.specs.items()}
        self.handles: dict[str, viser.GuiUplotHandle] = {}
        self.legends: dict[str, viser.GuiMarkdownHandle] = {}
        self.notes: dict[str, viser.GuiMarkdownHandle] = {}  # a text line atop each tab (the caller's)

    def build(self, gui: viser.GuiApi) -> PanelHandle:
        """The docked panel of the plots (each tab's :attr:`notes` line above its plots is the caller's to fill)."""
        panel = gui.add_panel()
        for tab, (icon, specs) in self.tabs.items():
            with panel.add_tab(tab, getattr(viser.Icon, icon)):
                self.notes[tab] = gui.add_markdown("")
                for spec in specs:
                    self.handles[spec.name] = self._add(gui, spec)
                    self.legends[spec.name] = gui.add_markdown(legend_text(spec, self.windows[spec.name]))
        panel.dock_left()
        panel.set_width(430)
        return panel

    @staticmethod
    def _add(gui: viser.GuiApi, spec: PlotSpec) -> viser.GuiUplotHandle:
        series: list[uplot.Series] = [{"label": "t (s)"}]
        for s in spec.series:
            entry: uplot.Series = {"label": s.label, "stroke": s.color, "width": 1.5}
            if s.dashed:
                entry["dash"] = (6.0, 4.0)
            series.append(entry)
        empty = tuple(np.zeros(0) for _ in range(len(spec.series) + 1))
        return gui.add_uplot(
            empty,
            tuple(series),
            title=spec.title,
            scales={"x": {"time": False}},
            axes=({}, {"size": Y_AXIS_SIZE_PX}),
            legend={"show": False},
            aspect=1.6,
        )

    def update(self) -> None:
        """Every non-empty window to its plot, and its newest values to its legend."""
        for name, handle in self.handles.items():
            window = self.windows[name]
            if len(window):
                handle.data = window.columns()
                text = legend_text(self.specs[name], window)
                legend = self.legends[name]
                if legend.content != text:
                    legend.content = text
