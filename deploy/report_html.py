"""A session as one HTML page with PNG plots (``archer log report FILE --out DIR``), from :mod:`deploy.report`.

:func:`write_report` writes ``DIR/report.html`` and, beside it, the PNGs it
references by relative name (matplotlib, Agg), so the directory opens offline:

- ``timeline.png``: the supervisor state (IDLE … FAULT) over robot time, faults marked;
- ``hops.png``: torso height with each hop's apex marked, and the apex heights per hop;
- ``tracking.png``: the horizontal tracking error (m) per accepted setpoint, and the xy path
  against the references;
- ``limits.png``: commanded wheel torques and wheel speeds against the limits profile's bounds;
- ``timing.png``: MPC solve times and the lowlevel's loop period (p50 / p99 / max per status).

A plot whose data the session lacks is left out and the page says so; the
preflight result and the operator notes are tables (or "no preflight recorded",
"no notes recorded"). All text is HTML-escaped.
"""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from core.messages import SUPERVISOR_STATES
from deploy.errors import McapToolError
from deploy.report import SessionReport, apex_heights_m, hop_indices
from sim.plots import shade_contacts

REPORT_NAME = "report.html"
_DPI = 100
_COLORS = ("tab:blue", "tab:orange", "tab:green")


def write_report(report: SessionReport, out_dir: Path | str) -> list[Path]:
    """Write ``report.html`` and its PNGs into ``out_dir`` (created); the paths written, the page last."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise McapToolError(f"{out}: cannot create the report directory: {exc.strerror or exc}") from None
    figures: dict[str, tuple[str, Figure | None]] = {
        "timeline.png": ("Supervisor states and faults", _timeline(report)),
        "hops.png": ("Hops and apex heights", _hops(report)),
        "tracking.png": ("Tracking error per setpoint", _tracking(report)),
        "limits.png": ("Wheel torques and speeds against the limits", _limits(report)),
        "timing.png": ("MPC solve times and loop timing", _timing(report)),
    }
    written: list[Path] = []
    sections: list[tuple[str, str | None]] = []
    try:
        for name, (caption, fig) in figures.items():
            if fig is None:
                sections.append((caption, None))
                continue
            fig.savefig(out / name, dpi=_DPI)
            plt.close(fig)
            written.append(out / name)
            sections.append((caption, name))
        page = out / REPORT_NAME
        page.write_text(_html(report, sections), encoding="utf-8")
    except OSError as exc:
        raise McapToolError(f"{out}: cannot write the report: {exc.strerror or exc}") from None
    finally:
        plt.close("all")
    written.append(page)
    return written


# --------------------------------------------------------------------------- figures


def _timeline(report: SessionReport) -> Figure | None:
    if not report.statuses:
        return None
    t = np.array([s.t for _, s in report.statuses])
    level = np.array([SUPERVISOR_STATES.index(s.state) for _, s in report.statuses])
    fig, ax = plt.subplots(figsize=(10, 3), layout="constrained")
    ax.step(t, level, where="post", color="tab:blue")
    ax.set_yticks(range(len(SUPERVISOR_STATES)), SUPERVISOR_STATES)
    ax.set_ylim(-0.5, len(SUPERVISOR_STATES) - 0.5)
    for fault in report.numbers["faults"]:
        ax.axvline(fault["t"], color="tab:red", lw=1.0)
        ax.annotate(fault["code"], (fault["t"], len(SUPERVISOR_STATES) - 0.7), color="tab:red", fontsize=8)
    ax.set_xlabel("robot time t [s]")
    ax.set_title(
        f"supervisor: {len(report.numbers['transitions'])} transitions, {len(report.numbers['faults'])} faults"
    )
    ax.grid(True, alpha=0.3)
    return fig


def _hops(report: SessionReport) -> Figure | None:
    if report.series is None:
        return None
    s = report.series.series
    z = s.position[:, 2]
    lift = hop_indices(s.contact)
    apex = apex_heights_m(z, s.contact)
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(10, 6), layout="constrained")
    shade_contacts(ax, s.t, s.contact)
    ax.plot(s.t, z, color="tab:blue", lw=1.0, label="torso z")
    if lift.size:
        apex_t = [s.t[i + int(np.argmax(z[i : i + _flight_len(s.contact, i)]))] for i in lift]
        ax.plot(apex_t, apex, "v", color="tab:red", ms=4, label="apex")
    ax.set_ylabel("z [m]")
    ax.set_xlabel("robot time t [s] (grey: contact)")
    ax.legend(loc="upper right")
    ax.set_title(f"{apex.size} hops")
    ax2.bar(np.arange(1, apex.size + 1), apex, color="tab:blue")
    if apex.size:
        ax2.axhline(float(apex.mean()), color="tab:red", lw=1.0, label=f"mean {apex.mean():.3f} m")
        ax2.legend(loc="lower right")
        ax2.set_ylim(max(0.0, float(apex.min()) - 0.05), float(apex.max()) + 0.02)
    ax2.set_xlabel("hop")
    ax2.set_ylabel("apex z [m]")
    return fig


def _flight_len(contact: np.ndarray, i: int) -> int:
    after = np.flatnonzero(contact[i:])
    return int(after[0]) if after.size else contact.size - i


def _tracking(report: SessionReport) -> Figure | None:
    if report.series is None:
        return None
    s = report.series.series
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 4), layout="constrained", width_ratios=(2, 1))
    for k, seg in enumerate(e for e in report.segments if e["rows"].size):
        rows = seg["rows"]
        ref = seg["ref_xy"]
        err = np.hypot(s.position[rows, 0] - ref[:, 0], s.position[rows, 1] - ref[:, 1])
        label = f"{seg['source'] or '?'} #{seg['seq']}" if seg["seq"] is not None else "default hold"
        color = f"C{k % 10}"
        ax.plot(s.t[rows], err, color=color, lw=1.0, label=f"{label} ({seg['kind']}): rms {seg['error_m_rms']:.3f} m")
        ax2.plot(ref[:, 0], ref[:, 1], color=color, lw=2.0, alpha=0.5, marker="o", markevery=[0], label=label)
    ax.set_xlabel("robot time t [s]")
    ax.set_ylabel("|xy - reference xy| [m]")
    ax.grid(True, alpha=0.3)
    if ax.lines:
        ax.legend(loc="upper right", fontsize=8)
    ax2.plot(s.position[:, 0], s.position[:, 1], color="k", lw=0.8, label="torso")
    ax2.set_aspect("equal", adjustable="datalim")
    ax2.set_xlabel("x [m]")
    ax2.set_ylabel("y [m]")
    ax2.legend(loc="upper right", fontsize=8)
    return fig


def _limits(report: SessionReport) -> Figure | None:
    if report.series is None:
        return None
    s = report.series.series
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(10, 6), layout="constrained", sharex=True)
    if report.statuses:
        t = np.array([st.t for _, st in report.statuses])
        torques = np.array([st.wheel_torques for _, st in report.statuses])
        for j in range(3):
            ax.plot(t, torques[:, j], color=_COLORS[j], lw=1.0, label=f"wheel {j + 1}")
        ax.legend(loc="upper right", fontsize=8)
    for sign in (1.0, -1.0):
        ax.axhline(sign * s.torque_limit, color="tab:red", ls="--", lw=1.0)
        ax2.axhline(sign * s.wheel_speed_limit, color="tab:red", ls="--", lw=1.0)
    ax.set_ylabel("commanded torque [N m]")
    frac = report.numbers["torque_saturation_fraction"]
    sat = f"{100 * frac:.1f} % of statuses at the limit" if frac is not None else "no lowlevel status"
    ax.set_title(
        f"limits profile {report.series.limits}: ±{s.torque_limit:g} N m ({sat}), ±{s.wheel_speed_limit:g} rad/s"
    )
    for j in range(3):
        ax2.plot(s.t, s.wheel_speeds[:, j], color=_COLORS[j], lw=1.0)
    ax2.set_ylabel("wheel speed [rad/s]")
    ax2.set_xlabel("robot time t [s]")
    for a in (ax, ax2):
        a.grid(True, alpha=0.3)
    return fig


def _timing(report: SessionReport) -> Figure | None:
    if not report.stats and not report.statuses:
        return None
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(10, 6), layout="constrained")
    if report.stats:
        t = np.array([s[1] for s in report.stats])
        solve = np.array([s[2] for s in report.stats])
        ax.plot(t, solve, ".", ms=2, color="tab:blue")
        p = report.numbers["mpc_solve_ms"]
        ax.set_title(f"MPC solve: p50 {p['p50']:.2f} ms, p99 {p['p99']:.2f} ms, max {p['max']:.2f} ms")
    else:
        ax.set_title("no mpc/stats recorded")
    ax.set_ylabel("solve [ms]")
    ax.set_xlabel("robot time t [s]")
    if report.statuses:
        t = np.array([st.t for _, st in report.statuses])
        for name, color in (("p50", "tab:green"), ("p99", "tab:orange"), ("max", "tab:red")):
            values = [getattr(st, f"loop_period_ms_{name}") for _, st in report.statuses]
            ax2.plot(t, values, color=color, lw=1.0, label=name)
        ax2.legend(loc="upper right", fontsize=8)
        loop = report.numbers["loop_period_ms"]
        ax2.set_title(f"loop period: p50 {loop['p50']} ms, p99 {loop['p99']} ms, max {loop['max']} ms")
    else:
        ax2.set_title("no lowlevel/status recorded")
    ax2.set_ylabel("loop period [ms]")
    ax2.set_xlabel("robot time t [s]")
    for a in (ax, ax2):
        a.grid(True, alpha=0.3)
    return fig


# --------------------------------------------------------------------------- page


def _e(value: Any) -> str:
    return html.escape("-" if value is None else str(value))


def _table(header: tuple[str, ...], rows: list[tuple[Any, ...]], cls: str = "") -> str:
    head = "".join(f"<th>{_e(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_e(v)}</td>" for v in row) + "</tr>" for row in rows)
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _html(report: SessionReport, sections: list[tuple[str, str | None]]) -> str:
    n = report.numbers
    state = "finished" if n["finished"] else f"UNFINISHED (read up to the cut: {n['tail_error'] or 'no footer'})"
    summary = [
        ("file", n["file"]),
        ("state", state),
        ("robot", n["robot_id"]),
        ("start (UTC)", n["start_time_utc"]),
        ("duration", f"{n['duration_s']:.1f} s"),
        ("profile", n["profile"]),
        ("limits profile", n["limits_profile"]),
        ("operator", n["operator"] or "not recorded"),
        ("host", n["host"]),
        ("software", n["software_version"]),
        ("config files", ", ".join(n["config_files"]) or None),
    ]
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>archer session {_e(Path(n['file']).name)}</title>",
        "<style>body{font-family:sans-serif;margin:2em;max-width:1250px}table{border-collapse:collapse;margin:.5em 0}"
        "td,th{border:1px solid #ccc;padding:2px 8px;text-align:left}img{max-width:100%}"
        ".fail{color:#b00}.pass{color:#070}</style></head><body>",
        f"<h1>Session {_e(Path(n['file']).name)}</h1>",
        _table(("", ""), summary, "summary"),
    ]
    if n["kinematics_error"]:
        parts.append(f'<p class="fail">No kinematics: {_e(n["kinematics_error"])}</p>')
    hops = n["hops"]
    parts.append('<h2 id="hops">Hops</h2>')
    if hops is None:
        parts.append("<p>no state or truth recorded: no hops counted</p>")
    else:
        apex = f"apex mean {n['apex_m_mean']} m, std {n['apex_m_std']} m" if hops else "no apex"
        parts.append(f'<p><span id="hop-count">{hops} hops</span>; {_e(apex)} (rows from {_e(n["rows_from"])})</p>')
    parts.append("<h2>Supervisor</h2>")
    parts.append(
        _table(
            ("time [s]", "t [s]", "from", "to", "reason"),
            [(e["time_s"], e["t"], e["previous"] or "(start)", e["state"], e["reason"]) for e in n["transitions"]],
        )
    )
    if n["faults"]:
        parts.append(
            _table(
                ("time [s]", "t [s]", "fault", "message"),
                [(f["time_s"], f["t"], f["code"], f["message"]) for f in n["faults"]],
                "fail",
            )
        )
    else:
        parts.append("<p>no faults</p>")
    parts.append("<h2>Tracking per setpoint</h2>")
    parts.append(
        _table(
            (
                "received [s]",
                "source",
                "seq",
                "kind",
                "position",
                "status",
                "duration [s]",
                "mean [m]",
                "rms [m]",
                "max [m]",
            ),
            [
                (
                    e["received_s"],
                    e["source"],
                    e["seq"],
                    e["kind"],
                    e["position"],
                    e["status"],
                    e["duration_s"],
                    e["error_m_mean"],
                    e["error_m_rms"],
                    e["error_m_max"],
                )
                for e in n["tracking"]
            ],
        )
    )
    solve, loop = n["mpc_solve_ms"], n["loop_period_ms"]
    parts.append("<h2>Limits and timing</h2>")
    parts.append(
        _table(
            ("quantity", "value"),
            [
                ("wheel torque limit [N m]", n["torque_limit_nm"]),
                ("torque saturation fraction", n["torque_saturation_fraction"]),
                ("wheel speed limit [rad/s]", n["wheel_speed_limit_rad_s"]),
                ("largest wheel speed / limit", n["wheel_speed_max_fraction"]),
                ("MPC solve p50 / p99 / max [ms]", f"{solve.get('p50')} / {solve.get('p99')} / {solve.get('max')}"),
                ("loop period p50 / p99 / max [ms]", f"{loop.get('p50')} / {loop.get('p99')} / {loop.get('max')}"),
                ("loop overruns", loop.get("overruns")),
            ],
        )
    )
    parts.append("<h2>Plots</h2>")
    for caption, name in sections:
        if name is None:
            parts.append(f"<h3>{_e(caption)}</h3><p>not recorded in this session</p>")
        else:
            parts.append(f'<h3>{_e(caption)}</h3><img src="{_e(name)}" alt="{_e(caption)}">')
    parts.append("<h2>Preflight</h2>")
    parts.append(_preflight(n["preflight"]))
    parts.append("<h2>Operator notes and markers</h2>")
    if n["notes"]:
        parts.append(
            _table(
                ("time [s]", "t [s]", "name", "text"),
                [(x.get("time_s"), x.get("t"), x.get("name"), x.get("text", x.get("note"))) for x in n["notes"]],
            )
        )
    else:
        parts.append("<p>no notes recorded</p>")
    parts.append("</body></html>\n")
    return "\n".join(parts)


def _preflight(result: Any) -> str:
    if result is None:
        return "<p>no preflight recorded</p>"
    if not isinstance(result, dict) or not isinstance(result.get("checks"), list):
        return f"<pre>{_e(json.dumps(result, indent=1))}</pre>"
    verdict = "passed" if result.get("passed") else "FAILED"
    cls = "pass" if result.get("passed") else "fail"
    rows = [
        (c.get("name"), "pass" if c.get("passed") else "FAIL", c.get("value"), c.get("expected"), c.get("hint"))
        for c in result["checks"]
        if isinstance(c, dict)
    ]
    return f'<p class="{cls}">preflight {verdict}</p>' + _table(("check", "result", "value", "expected", "hint"), rows)
