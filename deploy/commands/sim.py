"""``archer sim run SCENARIO.toml``: the closed loop in-process (twin + lowlevel + MPC) in simulated time.

Options:

- ``--json``: print ONE JSON object of metrics on stdout (the keys of
  docs/scenarios.md, :data:`sim.metrics.METRIC_KEYS`); without it a short summary
  is printed instead.
- ``--out DIR``: also write ``DIR/metrics.json``, the PNG figures of
  :mod:`sim.plots` and ``DIR/run.mcap`` (:mod:`sim.mcaplog`).
- ``--controller mpc|lowlevel_only``: the MPC plus the paper's low-level law
  (default), or the low level alone (attitude hold + foot; comparison only).
- ``--delay measured|fixed:MS``: a plan reaches the lowlevel after the MPC's
  measured update time (default: what real time would do; timing-dependent) or
  after a fixed MS ms (deterministic: two runs with the same ``--seed`` give the
  same metrics apart from the timing keys ``mpc_solve_ms_*`` and
  ``realtime_factor``). Both are rounded up to the 1 ms physics step.
- ``--duration S`` / ``--seed N``: override the scenario's.
- ``--quiet``: no progress on stderr (otherwise: sim time and realtime factor
  about once per simulated second).
- ``--mpc-config`` / ``--lowlevel-config`` FILE and ``--mpc-set`` /
  ``--lowlevel-set`` KEY=VALUE: other configs, e.g. ``--mpc-set weights.position=20``.

``archer sim sweep SWEEP.toml`` (:mod:`sim.sweep`): every point of a sweep file
(``configs/sweeps/*.toml``, :mod:`sim.sweep_spec`) as one run, on a local Dask cluster of
``--workers`` processes (default: one per core) or on the Dask scheduler at ``--cluster
ADDRESS``; the table ``OUT/results.csv`` and the figures go to ``--out OUT`` (default
``sweeps/NAME``). Points already in the table for the same sweep hash are skipped (an
interrupted sweep resumes). A progress bar with ETA on stderr (``--quiet``: none); at the end
the serial sum of the runs' wall times and the sweep's wall time; ``--json`` prints them as
one JSON object on stdout instead. Exit 0 when every point has a row (a point whose run raised
has its ``error``), 2 for a bad sweep file or point.

A relative ``configs/...`` path that does not exist from the working directory is read from the
configs directory (:func:`core.config.config_file`: an installed archer's shipped configs).

Exit codes: 0 the run completed (also when the robot fell: that is a result,
see ``fell``), 2 a bad scenario, config or option (the message names the key).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from core.config import config_file
from deploy.commands.common import positive_count
from lowlevel.config import load_lowlevel_config
from service.config import load_mpc_config
from sim.harness import CONTROLLERS, DelayModel, Progress, RunOptions, RunResult, flip_spec, run_scenario
from sim.mcaplog import write_run_log
from sim.plots import write_figures
from sim.scenario import load_scenario


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="run simulated scenarios in-process")
    sim_sub = p.add_subparsers(dest="sim_command", metavar="SIM_COMMAND", required=True)
    run = sim_sub.add_parser("run", help="run a scenario file (configs/scenarios/*.toml)")
    run.add_argument("scenario", type=Path, help="scenario TOML file")
    run.add_argument("--json", action="store_true", help="print one JSON object of metrics on stdout")
    run.add_argument("--out", type=Path, default=None, metavar="DIR", help="write metrics.json, PNGs, run.mcap")
    run.add_argument("--controller", choices=CONTROLLERS, default="mpc", help="default: mpc")
    run.add_argument(
        "--delay",
        default="measured",
        metavar="measured|fixed:MS",
        help="plan delivery delay: the measured MPC time (default) or a fixed MS ms (deterministic)",
    )
    run.add_argument("--duration", type=float, default=None, metavar="S", help="simulated seconds (override)")
    run.add_argument("--seed", type=int, default=None, metavar="N", help="sensor-noise seed (override)")
    run.add_argument("--quiet", action="store_true", help="no progress output on stderr")
    run.add_argument("--mpc-config", type=Path, default=None, metavar="FILE", help="default: configs/mpc.toml")
    run.add_argument("--lowlevel-config", type=Path, default=None, metavar="FILE", help="default: lowlevel.toml")
    for name in ("mpc", "lowlevel"):
        run.add_argument(
            f"--{name}-set",
            dest=f"{name}_overrides",
            action="append",
            default=[],
            metavar="KEY=VALUE",
            help=f"override a {name} config value",
        )
    run.set_defaults(func=run_command)
    sweep = sim_sub.add_parser("sweep", help="run a sweep file (configs/sweeps/*.toml) on all cores or a cluster")
    sweep.add_argument("sweep", type=Path, help="sweep TOML file")
    sweep.add_argument("--out", type=Path, default=None, metavar="DIR", help="default: sweeps/NAME")
    sweep.add_argument("--cluster", default=None, metavar="ADDRESS", help="a Dask scheduler, e.g. tcp://host:8786")
    sweep.add_argument("--workers", type=positive_count, default=None, metavar="N", help="local worker processes")
    sweep.add_argument("--no-plots", action="store_true", help="write the table only")
    sweep.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    sweep.add_argument("--json", action="store_true", help="print one JSON summary object on stdout")
    sweep.set_defaults(func=sweep_command)


def _progress(p: Progress) -> None:
    print(f"sim t = {p.t:7.2f} / {p.duration:g} s   realtime x{p.realtime_factor:5.2f}", file=sys.stderr, flush=True)


def _summary(result: RunResult) -> str:
    m = result.metrics
    lines = [f"scenario {result.scenario.name}: {result.options.controller}, delay {result.options.delay}"]
    lines += [f"  {k:28s} {json.dumps(v)}" for k, v in m.items()]
    return "\n".join(lines)


def run_command(args: argparse.Namespace) -> int:
    delay = DelayModel.parse(args.delay)
    scenario = load_scenario(config_file(args.scenario)).with_overrides(duration=args.duration, seed=args.seed)
    mpc_config = load_mpc_config(args.mpc_config, overrides=tuple(args.mpc_overrides))
    lowlevel_config = load_lowlevel_config(args.lowlevel_config, overrides=tuple(args.lowlevel_overrides))
    options = RunOptions(
        controller=args.controller,
        delay=delay,
        progress=None if args.quiet else _progress,
    )
    result = run_scenario(scenario, options, mpc_config=mpc_config, lowlevel_config=lowlevel_config)
    if args.out is not None:
        out: Path = args.out
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(json.dumps(result.metrics, indent=2) + "\n")
        flip = result.flip if result.flip is not None and math.isfinite(result.flip.t_start) else flip_spec(scenario)
        window = None if flip is None else (flip.t_start - 0.3, flip.t_start + 1.2)
        write_figures(result.series, result.plans, out, title=scenario.name, plan_window=window)
        write_run_log(result, out / "run.mcap")
    if args.json:
        sys.stdout.write(json.dumps(result.metrics) + "\n")
    else:
        print(_summary(result))
    return 0


def sweep_command(args: argparse.Namespace) -> int:
    from sim.sweep import run_sweep
    from sim.sweep_spec import load_sweep

    sweep = load_sweep(config_file(args.sweep))
    if args.cluster is not None and args.workers is not None:
        print("archer sim sweep: error: --workers is for the local cluster; not with --cluster", file=sys.stderr)
        return 2
    out: Path = args.out if args.out is not None else Path("sweeps") / sweep.name
    report = run_sweep(
        sweep, out, cluster=args.cluster, workers=args.workers, progress=not args.quiet, figures=not args.no_plots
    )
    summary = {
        "sweep": sweep.name,
        "hash": sweep.hash,
        "points": len(report.rows),
        "ran": report.ran,
        "skipped": report.skipped,
        "failed": report.failed,
        "fell": sum(1 for r in report.rows if r.get("fell")),
        "serial_s": report.serial_s,
        "wall_s": report.wall_s,
        "speedup": report.speedup,
        "table": str(report.table),
        "figures": [str(p) for p in report.figures],
    }
    if args.json:
        sys.stdout.write(json.dumps(summary) + "\n")
        return 0
    speedup = f"{report.speedup:.2f}x" if report.speedup is not None else "-"
    print(f"sweep {sweep.name} ({sweep.hash}): {len(report.rows)} points, {report.ran} ran, {report.skipped} skipped")
    print(f"  {report.failed} failed, {summary['fell']} fell; table {report.table}")
    for p in report.figures:
        print(f"  figure {p}")
    print(f"  serial sum {report.serial_s:.1f} s, wall {report.wall_s:.1f} s, speed-up {speedup}")
    return 0
