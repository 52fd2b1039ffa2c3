"""``archer log info|recover|plot|can``: session MCAP tools.

``info FILE [--json]`` summarizes a session (duration, topics, counts, rates,
gaps, supervisor transitions and faults, MPC solve-time percentiles); it reads
unfinished files too and says so. ``recover FILE [-o OUT] [--json]`` rebuilds a
finished, indexed MCAP from a file whose writer was killed. See
:mod:`deploy.mcap_tools`.

``plot FILE --out DIR [--robot ID] [--limits sim|hardware] [--plan-window T0 T1]``
writes the Fig-6-style PNGs of ``archer sim run --out`` (:mod:`sim.plots`, the
same code) from a recorded session or a sim ``run.mcap``, finished or not; the
series are built by :mod:`deploy.session_series`. It prints one line per figure
and what the series were made of.

``report FILE [--out DIR] [--robot ID] [--json]`` writes ``DIR/report.html`` with PNG
plots beside it (:mod:`deploy.report_html`) and/or prints the numbers (:mod:`deploy.report`);
``list [DIR] [--json]`` lists the sessions of a directory (default ``./sessions``),
unreadable files with their error.

``can FILE [--out X.log] [--robot ID] [--time epoch|robot] [--json]`` exports the
lowlevel's recorded CAN frames (``lowlevel/can``) to a candump ``.log`` (python-can's
writer; ``can.LogReader``, ``canplayer`` and cantools read it), finished or not.

``qp [DIR|FILE] [--resolve] [--json]`` lists the QPs the service saved because they did not
solve (:mod:`service.qp_archive`; default ``$ARCHER_QP_DIR``, else ``./sessions/qp``): time,
status, size, file; ``--resolve`` solves each again with OSQP (the saved settings and warm
start) and prints the new status beside the saved one.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from core.params import LIMITS_PROFILES
from deploy import mcap_tools
from deploy.errors import McapToolError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("log", help="inspect or recover recorded MCAP sessions")
    log_sub = p.add_subparsers(dest="log_command", metavar="ACTION", required=True)

    pi = log_sub.add_parser("info", help="summarize a session file (finished or not)")
    pi.add_argument("file", type=Path, help="the .mcap file")
    pi.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    pi.set_defaults(func=run_info)

    pr = log_sub.add_parser("recover", help="rebuild a valid indexed MCAP from a killed writer's file")
    pr.add_argument("file", type=Path, help="the damaged .mcap file")
    pr.add_argument("-o", "--output", type=Path, default=None, help="output file (default: FILE.recovered.mcap)")
    pr.add_argument("--json", action="store_true", help="print the report as one JSON object")
    pr.set_defaults(func=run_recover)

    pp = log_sub.add_parser("plot", help="write the Fig-6-style PNG plots of a session (finished or not)")
    pp.add_argument("file", type=Path, help="the .mcap file (a recorded session or a sim run.mcap)")
    pp.add_argument("--out", type=Path, required=True, metavar="DIR", help="directory for the PNGs (created)")
    pp.add_argument("--robot", default=None, help="robot id when the file holds several (default: the only one)")
    pp.add_argument(
        "--limits", choices=LIMITS_PROFILES, default=None, help="limits profile (default: from the session)"
    )
    pp.add_argument(
        "--plan-window",
        type=float,
        nargs=2,
        default=None,
        metavar=("T0", "T1"),
        help="robot times (s) of the plans drawn in plan_vs_executed.png (default: the last 1.5 s)",
    )
    pp.set_defaults(func=run_plot)

    pc = log_sub.add_parser("can", help="export the recorded CAN frames to a candump .log (python-can)")
    pc.add_argument("file", type=Path, help="the .mcap file (finished or not)")
    pc.add_argument("--out", type=Path, default=None, metavar="X.log", help="output (default: FILE.can.log)")
    pc.add_argument("--robot", default=None, help="robot id when the file holds several CAN channels")
    pc.add_argument(
        "--time",
        choices=mcap_tools.CAN_TIME_BASES,
        default="epoch",
        help="timestamps: epoch (wall clock, as candump -L; default) or robot (the lowlevel's clock, s)",
    )
    pc.add_argument("--json", action="store_true", help="print the report as one JSON object")
    pc.set_defaults(func=run_can)

    prep = log_sub.add_parser("report", help="write a self-contained HTML report with PNG plots of a session")
    prep.add_argument("file", type=Path, help="the .mcap file (finished or not)")
    prep.add_argument("--out", type=Path, default=None, metavar="DIR", help="directory for report.html and its PNGs")
    prep.add_argument("--robot", default=None, help="robot id when the file holds several (default: the only one)")
    prep.add_argument("--json", action="store_true", help="print the report's numbers as one JSON object")
    prep.set_defaults(func=run_report)

    pq = log_sub.add_parser("qp", help="list (and re-solve) the QPs the service saved because they did not solve")
    pq.add_argument(
        "path",
        type=Path,
        nargs="?",
        default=None,
        help="a saved QP or its directory (default: $ARCHER_QP_DIR, else ./sessions/qp)",
    )
    pq.add_argument("--resolve", action="store_true", help="solve each again with OSQP and print the new status")
    pq.add_argument("--json", action="store_true", help="print one JSON list instead of text")
    pq.set_defaults(func=run_qp)

    pl = log_sub.add_parser("list", help="list the sessions of a directory (start, duration, profile, hops, faults)")
    pl.add_argument("dir", type=Path, nargs="?", default=Path("sessions"), help="sessions directory (./sessions)")
    pl.add_argument("--json", action="store_true", help="print a JSON list of objects instead of text")
    pl.set_defaults(func=run_list)


def run_info(args: argparse.Namespace) -> int:
    summary = mcap_tools.info(args.file)
    if args.json:
        json.dump(summary, sys.stdout)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(mcap_tools.format_info(summary))
    return 0


def run_recover(args: argparse.Namespace) -> int:
    report = mcap_tools.recover(args.file, args.output)
    if args.json:
        json.dump(report.to_json(), sys.stdout)
        sys.stdout.write("\n")
        return 0
    span = 0.0
    if report.first_log_time_ns is not None and report.last_log_time_ns is not None:
        span = (report.last_log_time_ns - report.first_log_time_ns) / 1e9
    state = "finished" if report.source_finished else "unfinished"
    print(f"recovered {report.output} from {report.source} ({state} source)")
    print(
        f"  {report.messages} messages over {span:.3f} s, {report.channels} channels, {report.schemas} schemas, "
        f"{report.metadata} metadata, {report.attachments} attachments"
    )
    lost = report.bytes_total - report.bytes_read
    print(f"  read {report.bytes_read} of {report.bytes_total} bytes; unreadable tail: {lost} bytes")
    if report.tail_error:
        print(f"  reading stopped at: {report.tail_error}")
    for topic, count in sorted(report.topics.items()):
        print(f"  {topic}: {count}")
    return 0


def run_plot(args: argparse.Namespace) -> int:
    from deploy.session_series import load_session_series
    from sim.plots import write_figures

    window = None
    if args.plan_window is not None:
        t0, t1 = args.plan_window
        if not t0 < t1:
            raise McapToolError(f"--plan-window: T0 must be < T1, got {t0:g} {t1:g}")
        window = (t0, t1)
    session = load_session_series(args.file, robot_id=args.robot, limits=args.limits, plan_window=window)
    try:
        paths = write_figures(session.series, session.plans, args.out, title=session.title, plan_window=window)
    except OSError as exc:
        raise McapToolError(f"{args.out}: cannot write the figures: {exc.strerror or exc}") from None
    t = session.series.t
    state = "finished" if session.finished else f"UNFINISHED, read up to the cut ({session.tail_error or 'no footer'})"
    print(f"{args.file}: robot {session.robot_id}, {state}")
    used = ", ".join(f"{k} {v}" for k, v in session.counts.items() if v)
    print(f"  {t.size} rows from {session.rows_from}, t {t[0]:.3f} .. {t[-1]:.3f} s; used: {used}")
    if session.decode_errors:
        skipped = ", ".join(f"{k} {v}" for k, v in session.decode_errors.items())
        print(f"  skipped (failed to decode): {skipped}")
    print(f"  limits profile {session.limits}; {len(session.plans)} plans in the plan window")
    for path in paths:
        print(f"wrote {path}")
    return 0


def run_can(args: argparse.Namespace) -> int:
    report = mcap_tools.export_can(args.file, args.out, robot_id=args.robot, time_base=args.time)
    if args.json:
        json.dump(report.to_json(), sys.stdout)
        sys.stdout.write("\n")
        return 0
    state = "finished" if report.source_finished else "unfinished"
    print(f"wrote {report.output}: {report.frames} frames from {report.topic} ({state} source)")
    span = ""
    if report.first_timestamp is not None and report.last_timestamp is not None:
        span = f", {report.first_timestamp:.6f} .. {report.last_timestamp:.6f} s ({report.time_base} time)"
    print(f"  {report.rx} received, {report.tx} sent, {report.batches} batches{span}")
    if report.dropped or report.lost_batches or report.lost_frames or report.decode_errors:
        print(
            f"  not exported: {report.dropped} frames dropped by the master's tap, {report.lost_batches} batches "
            f"({report.lost_frames} frames) lost on the wire, {report.decode_errors} batches failed to decode"
        )
    return 0


def run_report(args: argparse.Namespace) -> int:
    from deploy.report import summarize

    if args.out is None and not args.json:
        raise McapToolError("log report: give --out DIR (the HTML page and PNGs) and/or --json (the numbers)")
    report = summarize(args.file, robot_id=args.robot)
    n = report.numbers
    if args.out is not None:
        from deploy.report_html import write_report

        paths = write_report(report, args.out)
        if not args.json:
            state = (
                "finished" if n["finished"] else f"UNFINISHED, read up to the cut ({n['tail_error'] or 'no footer'})"
            )
            print(f"{args.file}: {state}; {n['duration_s']:.1f} s, {n['hops'] if n['hops'] is not None else 'no'} hops")
            if n["kinematics_error"]:
                print(f"  no kinematics: {n['kinematics_error']}")
            for path in paths:
                print(f"wrote {path}")
    if args.json:
        json.dump(n, sys.stdout)
        sys.stdout.write("\n")
    return 0


def run_list(args: argparse.Namespace) -> int:
    from deploy.report import format_list, list_sessions

    entries = list_sessions(args.dir)
    if args.json:
        json.dump(entries, sys.stdout)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(format_list(entries) or f"{args.dir}: no .mcap sessions\n")
    return 0


def run_qp(args: argparse.Namespace) -> int:
    from service.qp_archive import list_saved, load_saved, qp_dir

    path = qp_dir(args.path)
    files = [path] if path.is_file() else list_saved(path)
    rows = []
    for file in files:
        saved = load_saved(file)
        row = {
            "file": str(file),
            "t": saved.t,
            "status": saved.status.value,
            "variables": saved.problem.P_csc.shape[0],
            "constraints": saved.problem.A_csc.shape[0],
        }
        if args.resolve:
            sol = saved.resolve()
            row["resolved_status"] = sol.status.value
            row["iterations"] = sol.iterations
        rows.append(row)
    if args.json:
        json.dump(rows, sys.stdout)
        sys.stdout.write("\n")
        return 0
    if not rows:
        sys.stdout.write(f"{path}: no saved QPs\n")
    for row in rows:
        again = f" -> re-solved: {row['resolved_status']} ({row['iterations']} it)" if args.resolve else ""
        sys.stdout.write(
            f"t = {row['t']:.3f} s  {row['status']}{again}  {row['variables']} x {row['constraints']}  {row['file']}\n"
        )
    return 0
