"""What happened in a session, as numbers (``archer log report --json`` / ``archer log list``).

:func:`summarize` reads one session MCAP (finished or not: the front-to-back
reader of :mod:`deploy.mcap_tools`) and returns a :class:`SessionReport`;
:func:`deploy.report_html.write_report` draws it as one HTML page with PNGs.
The kinematic series (rows from ``truth`` when the session has any, else
``state``; the limits of the profile the session ran) are
:func:`deploy.session_series.load_session_series`'s, so a report and
``archer log plot`` agree.

The numbers (all times robot time ``t`` s unless named ``time_s``: seconds since
the file's first message, by receive time):

- ``duration_s``: first to last message's receive time; ``start_time_utc``,
  ``profile``, ``operator``, ``host`` from the ``archer.session`` metadata
  (``operator`` is None when the session did not record one);
- hops: one per lift-off (a row in contact followed by one not in contact);
  a hop's apex is the highest torso ``z`` (m, world) from its lift-off to the
  next touchdown (or the end of the file); ``apex_m_mean`` / ``apex_m_std``
  (population std) over the hops;
- supervisor ``transitions`` and ``faults`` (with :class:`deploy.recorder.SupervisorTracker`
  over ``lowlevel/status``, as ``archer log info``);
- ``tracking``: one entry per setpoint seen. A setpoint's verdict is the last
  ``MpcStats.setpoint_status`` received before the next setpoint (or the end):
  "accepted ..." or "refused: ...". An accepted setpoint is the reference from
  the robot time of the first MPC update received after it until the next
  accepted one; before the first, the service's default hold at (0, 0). The
  error is the horizontal distance (m) between the torso's xy and the reference
  xy (:func:`core.trajectory.reference_positions`) over those rows: mean, RMS,
  max. A refused setpoint has no rows (the previous reference stays);
- ``torque_saturation_fraction``: the fraction of ``lowlevel/status`` messages
  whose commanded wheel torque is at the profile's ``wheel_torque_max`` on any
  wheel; ``wheel_speed_max_fraction``: the largest |wheel speed| over the limit;
- ``mpc_solve_ms``: percentiles of ``mpc/stats`` ``solve_ms``;
  ``loop_period_ms``: ``p50`` the median of the statuses' ``loop_period_ms_p50``,
  ``p99`` the 99th percentile of their ``loop_period_ms_p99``, ``max`` the largest
  ``loop_period_ms_max``, ``overruns`` the last count;
- ``preflight`` / ``notes``: the JSON payloads of a ``archer/<robot>/preflight``
  channel and of ``notes`` / ``markers`` channels (:data:`PREFLIGHT_SUFFIXES`,
  :data:`NOTE_SUFFIXES`) when the session has them, else None / [].

Payloads that fail to decode are skipped and counted (``decode_errors``).
:func:`summarize` raises :class:`~deploy.errors.McapToolError` only when nothing
could be read (missing, empty or non-MCAP file, not a single message); a file
without ``state`` / ``truth`` still gives the rest (``kinematics_error`` says why).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from core.errors import WireError
from core.messages import LowlevelStatus, MpcStats, Setpoint, decode
from core.topics import topic_for_key
from core.trajectory import reference_positions
from deploy.errors import McapToolError
from deploy.mcap_stream import Scan, stream_messages
from deploy.recorder import SESSION_METADATA
from deploy.recorder_channels import SupervisorTracker
from deploy.session_series import SessionSeries, load_session_series

FloatArray = npt.NDArray[np.float64]
#: Topic suffixes (after ``archer/<robot>/``) read as the preflight result (JSON object).
PREFLIGHT_SUFFIXES = ("preflight",)
#: Topic suffixes read as operator notes and markers (JSON objects; ``t``, ``name``, ``text`` shown when present).
NOTE_SUFFIXES = ("notes", "markers", "operator/notes", "operator/markers")
#: Percentiles of the solve time reported.
SOLVE_PERCENTILES = (50, 90, 99)
#: Relative tolerance of "at the torque limit".
SATURATION_RTOL = 1e-9
_NS = 1e9


@dataclass
class _Stats:
    log_s: float
    t: float
    solve_ms: float
    setpoint_status: str


@dataclass
class _Read:
    """Everything one pass gathers (for the robot chosen)."""

    statuses: list[tuple[float, LowlevelStatus]] = field(default_factory=list)
    stats: list[_Stats] = field(default_factory=list)
    setpoints: list[tuple[float, Setpoint]] = field(default_factory=list)
    preflight: list[tuple[float, Any]] = field(default_factory=list)
    notes: list[tuple[float, Any]] = field(default_factory=list)
    decode_errors: dict[str, int] = field(default_factory=dict)
    first_ns: int | None = None
    last_ns: int | None = None
    robots: set[str] = field(default_factory=set)


@dataclass
class SessionReport:
    """A session's numbers (``numbers``, JSON-ready, see the module docstring) and the series behind the plots.

    ``series`` is None when the file has no ``state`` / ``truth`` (``numbers["kinematics_error"]`` says why);
    ``statuses`` / ``stats`` the decoded ``lowlevel/status`` and ``mpc/stats`` (receive time s, message).
    """

    path: Path
    numbers: dict[str, Any]
    series: SessionSeries | None
    statuses: list[tuple[float, LowlevelStatus]]
    stats: list[tuple[float, float, float]]
    segments: list[dict[str, Any]]


def summarize(path: Path | str, *, robot_id: str | None = None) -> SessionReport:
    """Read ``path`` (finished or not) into a :class:`SessionReport`."""
    src = Path(path)
    if src.is_file() and src.stat().st_size == 0:
        raise McapToolError(f"{src}: empty file (0 bytes), not an MCAP session")
    scan = Scan(src, 0)
    read = _read(src, scan, robot_id)
    if scan.messages == 0:
        why = f" (reading stopped: {scan.tail_error})" if scan.tail_error else ""
        raise McapToolError(f"{src}: no readable message in the file{why}")
    rid = robot_id if robot_id is not None else (sorted(read.robots)[0] if len(read.robots) == 1 else None)
    series: SessionSeries | None = None
    kin_error = ""
    try:
        series = load_session_series(src, robot_id=rid)
    except McapToolError as exc:
        kin_error = str(exc)
    meta = next((m.metadata for m in scan.metadata if m.name == SESSION_METADATA), {})
    segments = _segments(read, series)
    numbers: dict[str, Any] = {
        "file": str(src),
        "finished": scan.finished,
        "tail_error": scan.tail_error,
        "robot_id": series.robot_id if series is not None else rid,
        "start_time_utc": meta.get("start_time_utc") or _utc(read.first_ns),
        "duration_s": round(((read.last_ns or 0) - (read.first_ns or 0)) / _NS, 6),
        "profile": meta.get("profile") or None,
        "limits_profile": series.limits if series is not None else None,
        "operator": meta.get("operator") or None,
        "host": meta.get("host") or None,
        "software_version": meta.get("software_version") or None,
        "config_files": sorted(k.split(":", 1)[1] for k in meta if k.startswith("config:")),
        "messages": scan.messages,
        "kinematics_error": kin_error,
        **_hops(series),
        **_supervisor(read),
        "tracking": [{k: v for k, v in s.items() if k not in ("rows", "ref_xy")} for s in segments],
        **_limits(read, series),
        "mpc_solve_ms": _percentiles([s.solve_ms for s in read.stats], SOLVE_PERCENTILES),
        "loop_period_ms": _loop(read),
        "preflight": read.preflight[-1][1] if read.preflight else None,
        "notes": [_note(log_s, read, payload) for log_s, payload in read.notes],
        "decode_errors": dict(read.decode_errors),
    }
    return SessionReport(
        path=src,
        numbers=numbers,
        series=series,
        statuses=read.statuses,
        stats=[(s.log_s, s.t, s.solve_ms) for s in read.stats],
        segments=segments,
    )


def _read(src: Path, scan: Scan, robot_id: str | None) -> _Read:
    read = _Read()
    for channel, msg in stream_messages(src, scan):
        read.first_ns = msg.log_time if read.first_ns is None else min(read.first_ns, msg.log_time)
        read.last_ns = msg.log_time if read.last_ns is None else max(read.last_ns, msg.log_time)
        parts = channel.topic.split("/", 2)
        if len(parts) < 3 or parts[0] != "archer" or (robot_id is not None and parts[1] != robot_id):
            continue
        suffix = parts[2]
        log_s = msg.log_time / _NS
        if suffix in PREFLIGHT_SUFFIXES or suffix in NOTE_SUFFIXES:
            try:
                payload = json.loads(msg.data)
            except ValueError:
                read.decode_errors[suffix] = read.decode_errors.get(suffix, 0) + 1
                continue
            (read.preflight if suffix in PREFLIGHT_SUFFIXES else read.notes).append((log_s, payload))
            continue
        match = topic_for_key(channel.topic)
        if match is None:
            continue
        name = match[1].name
        read.robots.add(parts[1])
        if name not in ("lowlevel_status", "mpc_stats", "setpoint"):
            continue
        try:
            if name == "lowlevel_status":
                read.statuses.append((log_s, decode(msg.data, LowlevelStatus)))
            elif name == "mpc_stats":
                s = decode(msg.data, MpcStats)
                read.stats.append(_Stats(log_s, s.t, s.solve_ms, s.setpoint_status))
            else:
                read.setpoints.append((log_s, decode(msg.data, Setpoint)))
        except WireError:
            read.decode_errors[suffix] = read.decode_errors.get(suffix, 0) + 1
    read.statuses.sort(key=lambda item: item[0])
    read.stats.sort(key=lambda s: s.log_s)
    read.setpoints.sort(key=lambda item: item[0])
    return read


def _utc(ns: int | None) -> str | None:
    if ns is None:
        return None
    return datetime.fromtimestamp(ns / _NS, UTC).isoformat().replace("+00:00", "Z")


def _round(x: float | None, digits: int = 4) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), digits)


def hop_indices(contact: npt.NDArray[np.bool_]) -> npt.NDArray[np.intp]:
    """Row indices of the lift-offs: ``contact[i - 1]`` and not ``contact[i]``."""
    c = np.asarray(contact, dtype=bool)
    return np.flatnonzero(c[:-1] & ~c[1:]) + 1


def apex_heights_m(z_m: FloatArray, contact: npt.NDArray[np.bool_]) -> FloatArray:
    """Each hop's apex (m): the largest ``z_m`` from its lift-off to the next touchdown (or the end)."""
    c = np.asarray(contact, dtype=bool)
    out = []
    for i in hop_indices(c):
        after = np.flatnonzero(c[i:])
        end = i + int(after[0]) if after.size else c.size
        out.append(float(np.max(z_m[i:end])))
    return np.asarray(out, dtype=np.float64)


def _hops(series: SessionSeries | None) -> dict[str, Any]:
    if series is None:
        return {"hops": None, "apex_m_mean": None, "apex_m_std": None, "apex_m_min": None, "apex_m_max": None}
    s = series.series
    apex = apex_heights_m(s.position[:, 2], s.contact)
    have = apex.size > 0
    return {
        "hops": int(apex.size),
        "apex_m_mean": _round(float(apex.mean())) if have else None,
        "apex_m_std": _round(float(apex.std())) if have else None,
        "apex_m_min": _round(float(apex.min())) if have else None,
        "apex_m_max": _round(float(apex.max())) if have else None,
        "rows_from": series.rows_from,
        "t_first": _round(float(s.t[0])),
        "t_last": _round(float(s.t[-1])),
    }


def _supervisor(read: _Read) -> dict[str, Any]:
    tracker = SupervisorTracker()
    first_s = (read.first_ns or 0) / _NS
    transitions: list[dict[str, Any]] = []
    faults: list[dict[str, Any]] = []
    for log_s, status in read.statuses:
        for e in tracker.update(status):
            when = {"time_s": round(log_s - first_s, 6), "t": _round(e.t, 6)}
            if e.kind == "transition":
                transitions.append({**when, "state": e.state, "previous": e.previous, "reason": e.reason})
            else:
                faults.append({**when, "fault_t": _round(e.fault_t, 6), "code": e.code, "message": e.message})
    return {"transitions": transitions, "faults": faults}


def _segments(read: _Read, series: SessionSeries | None) -> list[dict[str, Any]]:
    """The setpoints with their verdict and, for the accepted ones, the rows they were the reference of."""
    entries: list[dict[str, Any]] = []
    stats_log = np.array([s.log_s for s in read.stats])
    for i, (log_s, sp) in enumerate(read.setpoints):
        nxt = read.setpoints[i + 1][0] if i + 1 < len(read.setpoints) else math.inf
        lo = int(np.searchsorted(stats_log, log_s, side="right"))
        hi = int(np.searchsorted(stats_log, nxt, side="right"))
        verdict = read.stats[hi - 1].setpoint_status if hi > lo else ""
        entries.append(
            {
                "seq": sp.seq,
                "source": sp.source,
                "kind": sp.trajectory.kind if sp.trajectory is not None else "hold",
                "position": list(sp.position),
                "received_s": round(log_s - (read.first_ns or 0) / _NS, 6),
                "status": verdict or "no MPC update after it",
                "accepted": verdict.startswith("accepted"),
                "t_start": read.stats[lo].t if hi > lo else None,
                "setpoint": sp,
            }
        )
    accepted = [e for e in entries if e["accepted"]]
    default: dict[str, Any] = {
        "seq": None,
        "source": "default",
        "kind": "hold",
        "position": [0.0, 0.0],
        "received_s": None,
        "status": "default hold at (0.00, 0.00)",
        "accepted": True,
        "t_start": -math.inf,
        "setpoint": Setpoint(position=(0.0, 0.0)),
    }
    segments = [default, *entries]
    starts = [default["t_start"]] + [e["t_start"] for e in accepted] + [math.inf]
    for e in segments:
        e["rows"] = np.zeros(0, dtype=np.intp)
        e.update({"duration_s": 0.0, "error_m_mean": None, "error_m_rms": None, "error_m_max": None})
    if series is not None:
        s = series.series
        for k, e in enumerate([default, *accepted]):
            rows = np.flatnonzero((s.t >= starts[k]) & (s.t < starts[k + 1]))
            if rows.size == 0:
                continue
            ref = reference_positions(e["setpoint"], s.t[rows])
            err = np.hypot(s.position[rows, 0] - ref[:, 0], s.position[rows, 1] - ref[:, 1])
            e["rows"] = rows
            e["ref_xy"] = ref
            e["duration_s"] = _round(float(s.t[rows[-1]] - s.t[rows[0]]))
            e["error_m_mean"] = _round(float(err.mean()))
            e["error_m_rms"] = _round(float(np.sqrt(np.mean(err**2))))
            e["error_m_max"] = _round(float(err.max()))
    if series is None or default["rows"].size == 0:
        segments = segments[1:]
    for e in segments:
        e.pop("setpoint")
        if e["t_start"] is not None and not math.isfinite(e["t_start"]):
            e["t_start"] = None
    return segments


def _limits(read: _Read, series: SessionSeries | None) -> dict[str, Any]:
    out: dict[str, Any] = {"torque_limit_nm": None, "wheel_speed_limit_rad_s": None}
    out.update({"torque_saturation_fraction": None, "wheel_speed_max_fraction": None, "torque_nm_max_abs": None})
    if series is None:
        return out
    limit = series.series.torque_limit
    speed_limit = series.series.wheel_speed_limit
    out["torque_limit_nm"] = limit
    out["wheel_speed_limit_rad_s"] = speed_limit
    if read.statuses:
        torques = np.abs(np.array([s.wheel_torques for _, s in read.statuses], dtype=np.float64))
        at_limit = np.any(torques >= limit * (1.0 - SATURATION_RTOL), axis=1)
        out["torque_saturation_fraction"] = _round(float(np.mean(at_limit)), 6)
        out["torque_nm_max_abs"] = _round(float(torques.max()))
    speeds = np.abs(series.series.wheel_speeds)
    if speeds.size and speed_limit > 0:
        out["wheel_speed_max_fraction"] = _round(float(speeds.max() / speed_limit))
    return out


def _percentiles(values: list[float], percentiles: tuple[int, ...]) -> dict[str, Any]:
    out: dict[str, Any] = {"count": len(values)}
    if values:
        a = np.asarray(values, dtype=np.float64)
        out.update({f"p{p}": _round(float(np.percentile(a, p))) for p in percentiles})
        out["max"] = _round(float(a.max()))
    return out


def _loop(read: _Read) -> dict[str, Any]:
    if not read.statuses:
        return {"count": 0}
    st = [s for _, s in read.statuses]
    return {
        "count": len(st),
        "p50": _round(float(np.median([s.loop_period_ms_p50 for s in st]))),
        "p99": _round(float(np.percentile([s.loop_period_ms_p99 for s in st], 99))),
        "max": _round(max(s.loop_period_ms_max for s in st)),
        "overruns": st[-1].overruns,
    }


def _note(log_s: float, read: _Read, payload: Any) -> dict[str, Any]:
    note = dict(payload) if isinstance(payload, dict) else {"text": payload}
    if "operator" in note:  # core.messages.OperatorNote names its sender `operator`
        note.setdefault("name", note["operator"])
    note.setdefault("time_s", round(log_s - (read.first_ns or 0) / _NS, 6))
    return note


# --------------------------------------------------------------------------- list


def list_sessions(directory: Path | str) -> list[dict[str, Any]]:
    """One entry per ``*.mcap`` of ``directory`` (sorted by name): start, duration, profile, operator, hops, faults.

    A file that cannot be read is listed with ``error`` (and None for the rest). Raises
    :class:`McapToolError` when ``directory`` is not a readable directory.
    """
    root = Path(directory)
    if not root.is_dir():
        raise McapToolError(f"{root}: not a directory (give the sessions directory, default ./sessions)")
    try:
        files = sorted(p for p in root.iterdir() if p.suffix == ".mcap" and p.is_file())
    except OSError as exc:
        raise McapToolError(f"{root}: cannot list: {exc.strerror or exc}") from None
    out = []
    for path in files:
        entry: dict[str, Any] = {"file": str(path), "error": ""}
        keys = ("start_time_utc", "duration_s", "profile", "operator", "hops", "finished")
        try:
            n = summarize(path).numbers
        except McapToolError as exc:
            entry.update(dict.fromkeys(keys))
            entry.update({"faults": None, "error": str(exc)})
        else:
            entry.update({k: n[k] for k in keys})
            entry["faults"] = len(n["faults"])
            if n["kinematics_error"]:
                entry["error"] = n["kinematics_error"]
        out.append(entry)
    return out


def format_list(entries: list[dict[str, Any]]) -> str:
    """:func:`list_sessions` as one line per session."""
    lines = []
    for e in entries:
        name = Path(e["file"]).name
        if e["start_time_utc"] is None:
            lines.append(f"{name}  UNREADABLE: {e['error']}")
            continue
        hops = "-" if e["hops"] is None else str(e["hops"])
        state = "" if e["finished"] else "  (unfinished)"
        lines.append(
            f"{name}  {e['start_time_utc']}  {e['duration_s']:8.1f} s  profile {e['profile'] or '-'}  "
            f"operator {e['operator'] or '-'}  hops {hops}  faults {e['faults']}{state}"
        )
    return "\n".join(lines) + ("\n" if lines else "")
