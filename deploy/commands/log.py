"""``archer log info FILE [--json]`` and ``archer log recover FILE [-o OUT] [--json]``: session MCAP tools.

``info`` summarizes a session (duration, topics, counts, rates, gaps, supervisor
transitions and faults, MPC solve-time percentiles); it reads unfinished files
too and says so. ``recover`` rebuilds a finished, indexed MCAP from a file whose
writer was killed. See :mod:`deploy.mcap_tools`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from deploy import mcap_tools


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
