"""``archer bench <target> [--json]``: performance benchmarks, one JSON object each.

Targets are listed in :data:`TARGETS` as ``name → "module:function"``; the function
takes the parsed namespace and returns a JSON-ready dict. Adding a target is one
entry (and the function). ``archer bench all`` runs every target whose module
imports here and prints ``{target: result}`` (targets that cannot run are reported
under ``"unavailable"`` with the reason).

Each target runs as the profiles run what it measures (``PLACEMENT``; ``configs/profiles``,
:mod:`core.affinity`): on the CPUs of the process it measures (the MPC on the ``sim``
profile's service CPUs, the loops on their lowlevel's) unless ``archer --cpus LIST bench ...``
puts the whole benchmark on LIST, and those of its CPUs that are in the profile's
``poll_idle_cpus`` polling when idle (root only; e2e: all of them). The result says both
(``cpus``, ``idle``).

Benchmarks pin OpenBLAS to one thread (``OPENBLAS_NUM_THREADS=1``, the service's
production setting): on two shared cores its thread pool makes the small matrix
products of the MPC several times slower. The variable must be set before numpy
loads: ``core`` sets it unless the environment has one, and when that is not 1 the
command re-runs itself in a child process with 1 (keeping ``archer --cpus``).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from core import affinity
from core.module_names import qualified
from deploy.cli import cpus_argv
from deploy.commands.common import positive_count, positive_seconds
from deploy.errors import DeployError

if TYPE_CHECKING:
    from lowlevel.backends.canopen_drives import CycleStats

#: Benchmark targets: name → "module:function(args) -> dict", the module relative to the packages' root
#: (:func:`core.module_names.qualified` when resolved).
TARGETS: dict[str, str] = {
    "mpc": "deploy.commands.bench:run_mpc",
    "hil": "deploy.commands.bench:run_hil",
    "e2e": "deploy.e2e_bench:run_e2e",
    "loop": "deploy.loop_bench:run_loop",
    "envelope": "deploy.commands.bench:run_envelope",
    "flips": "deploy.commands.bench:run_flips",
}
#: What ``all`` (``make bench``) runs: the speed targets. The envelope is a ~45 min sweep on 2 cores,
#: run on its own (``archer bench envelope``, ``--quick`` for the reduced one); ``flips`` (10 flight runs,
#: a few minutes on 2 cores) too.
ALL_TARGETS = ("mpc", "hil", "e2e", "loop")

#: target → (profile, process): it runs under that profile's ``poll_idle_cpus`` and on that
#: process's ``cpus`` (e2e, process None, places its children itself).
PLACEMENT: dict[str, tuple[str, str | None]] = {
    "mpc": ("sim", "service"),
    "hil": ("hil", "lowlevel"),
    "e2e": ("sim", None),
    "loop": ("sim", "lowlevel"),
}

_THREADS_ENV = "OPENBLAS_NUM_THREADS"
#: Figure formats ``--plot`` writes.
FIGURE_SUFFIXES = (".png", ".svg", ".pdf")
#: ``--updates`` by default: 10 s of hopping (~20 hops) at 100 Hz, so p99 is the 10th slowest update.
DEFAULT_UPDATES = 1000
#: ``--table`` by default: the envelope's resume table (one file for every spec, rows keyed by its hash).
DEFAULT_ENVELOPE_TABLE = Path("build") / "envelope" / "results.csv"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run a benchmark and print its JSON summary")
    p.add_argument(
        "target",
        choices=(*TARGETS, "all"),
        help=f"what to measure ('all': {', '.join(ALL_TARGETS)}; the envelope and flips on their own)",
    )
    p.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    p.add_argument(
        "--updates",
        type=positive_count,
        default=DEFAULT_UPDATES,
        help=f"mpc: measured updates (default {DEFAULT_UPDATES}: 10 s of hopping, ~20 hops; p99 is the 10th slowest)",
    )
    p.add_argument("--seconds", type=positive_seconds, default=5.0, help="hil, loop: measured seconds (default 5)")
    p.add_argument("--limits", choices=("sim", "hardware"), default="sim", help="robot limits profile (default sim)")
    p.add_argument(
        "--plot",
        type=figure_path,
        default=None,
        metavar="FILE",
        help="mpc: also draw every update's time, its kernel floor and the histogram into FILE (.png, .svg or .pdf)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override an mpc.toml value, e.g. --set formulation=sparse",
    )
    p.add_argument("--quick", action="store_true", help="envelope: the reduced sweep (sim.sweep_envelope.QUICK)")
    p.add_argument("--cluster", default=None, metavar="ADDRESS", help="envelope, flips: run on this Dask scheduler")
    p.add_argument(
        "--table",
        type=Path,
        default=DEFAULT_ENVELOPE_TABLE,
        metavar="FILE",
        help=f"envelope: every run's row is appended here; a re-run reuses them (default {DEFAULT_ENVELOPE_TABLE})",
    )
    p.add_argument(
        "--model-error",
        type=model_error_fraction,
        default=None,
        metavar="FRACTION",
        help="flips: each seed's model errors uniform in ±FRACTION (default 0.1, the envelope's; 0: noise only)",
    )
    p.set_defaults(func=run)


def figure_path(text: str) -> Path:
    """argparse type: a figure file to write, in a directory that exists, of a format matplotlib writes."""
    path = Path(text)
    if path.suffix.lower() not in FIGURE_SUFFIXES:
        raise argparse.ArgumentTypeError(f"{text!r}: the figure must end in one of {', '.join(FIGURE_SUFFIXES)}")
    if not path.parent.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r}: directory {str(path.parent)!r} does not exist")
    return path


def model_error_fraction(text: str) -> float:
    """argparse type: a model-error fraction in [0, 0.5] (a scale of 1 ± 0.5 at most)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number (e.g. 0.1 for ±10 %)") from None
    if not 0.0 <= value <= 0.5:
        raise argparse.ArgumentTypeError(f"{text!r}: the model-error fraction must be in [0, 0.5] (e.g. 0.1)")
    return value


def run_mpc(args: argparse.Namespace) -> dict[str, Any]:
    """The ``mpc`` target: :func:`service.bench.run_mpc_bench`'s summary; with ``--plot`` also its figure
    (:func:`service.bench_plot.plot_mpc_bench`), the file named under ``"plot"``."""
    from core.params import load_robot
    from service.bench import run_mpc_bench
    from service.config import load_mpc_config

    robot = load_robot(args.limits)
    config = load_mpc_config(overrides=tuple(args.overrides))
    run = run_mpc_bench(updates=args.updates, robot=robot, config=config)
    if args.plot is None:
        return run.summary
    from service.bench_plot import plot_mpc_bench

    fig = plot_mpc_bench(run, title=f"archer bench mpc ({args.limits} limits)")
    try:
        fig.savefig(args.plot, dpi=120)
    except OSError as exc:
        raise DeployError(f"bench mpc: cannot write the figure {args.plot}: {exc}") from exc
    return {**run.summary, "plot": str(args.plot)}


def run_hil(args: argparse.Namespace) -> dict[str, Any]:
    """The ``hil`` target: the plant (real time, robot on its stand) in its own process
    (:class:`hil.remote.PlantProcess`, as ``archer hil``) and the canopen lowlevel loop (armed,
    drives enabled, 500 Hz) in this one, over the socketcand bus, for ``--seconds``: run by its
    :class:`lowlevel.node.LowlevelNode` on a private loopback Zenoh endpoint (publishing ``state``,
    ``lowlevel/status`` and ``lowlevel/can`` as ``archer lowlevel`` does) on its own thread.

    ``realtime_factor`` simulated / wall time of the plant; ``sync_to_tpdo_ms`` SYNC sent → last
    TPDO1 received (complete cycles); ``cycles_completed_fraction`` cycles with every TPDO1 in
    time over the periods the schedule called for (:func:`completed_fraction`; skipped periods
    count as not completed);
    ``bus_load_fraction`` bits on the wire / (bitrate × duration); ``handoff_dropped`` payloads the
    node's publishing hand-off dropped, per key (:class:`lowlevel.publisher.Handoff`).

    Mocap as in the ``hil`` profile: the plant's NatNet server (private ports, no ``mocap`` of its own),
    the bridge (:class:`lowlevel.mocap_process.MocapBridge`, its ``motioncapture`` reader a child process)
    and the lowlevel's :class:`~lowlevel.mocap_source.ZenohMocapSource` on the node's session.
    ``mocap_latency_ms`` per sample received there, on CLOCK_MONOTONIC (one machine):
    receipt − the bridge's publication (``Mocap.t``) + its ``latency`` (publication − the frame's
    arrival at the reader, + ``rate.system_latency_s`` set to the plant's ``hil.mocap.latency_s``, the
    exposure → transmit delay the plant holds each pose for and stamps in the frame: the binding does
    not expose the stamp). Not measured: the plant's send after the frame is due (its next wake-up, ≤ one
    SYNC) and the loopback UDP hop. ``mocap_samples`` the lowlevel's source accepted, of
    ``mocap_published`` by the bridge.
    """
    import tempfile
    from dataclasses import replace

    import numpy as np

    from core import topics
    from core.params import load_robot
    from deploy.zenoh_session import free_loopback_port, open_session
    from hil.config import load_hil_config
    from hil.remote import PlantProcess
    from lowlevel.backends.canopen import CanopenBackend
    from lowlevel.canopen_config import load_canopen_config
    from lowlevel.config import load_lowlevel_config
    from lowlevel.loop import LowlevelLoop
    from lowlevel.mocap_config import load_mocap_config
    from lowlevel.mocap_process import MocapBridge
    from lowlevel.mocap_source import ZenohMocapSource
    from lowlevel.node import LowlevelNode

    robot = load_robot(args.limits)
    command_port, data_port = _free_udp_ports()
    hil_config = load_hil_config(
        overrides=[
            'hil.plant.stand="always"',
            f'hil.limits="{args.limits}"',
            f"hil.mocap.command_port={command_port}",
            f"hil.mocap.data_port={data_port}",
            "hil.mocap.zenoh_topic=false",
        ]
    )
    mocap_config = load_mocap_config(
        overrides=[
            'mocap.system="optitrack"',
            'mocap.hostname="127.0.0.1"',
            f"mocap.rigid_body={json.dumps(hil_config.mocap.rigid_body_name)}",
            f'mocap.frame.up_axis="{hil_config.mocap.up_axis}"',
            f"mocap.frame.pivot_offset_torso_m={list(hil_config.mocap.marker_offset_m)}",
            f"mocap.rate.system_latency_s={hil_config.mocap.latency_s!r}",
            f'mocap.options={{port_command = "{command_port}"}}',
        ]
    )
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    latencies_s: list[float] = []
    with tempfile.TemporaryDirectory() as tmp, PlantProcess() as plant, open_session(endpoint=endpoint) as session:
        info = plant.open(hil_config, imu_link=f"{tmp}/imu")
        overrides = [
            f"canopen.bus.port={info.port}",
            f"canopen.imu.path={info.imu_link}",
            f"canopen.mocap.wait={_NODE_WAIT_S}",  # armed at start: with a position
        ]
        bridge = MocapBridge(mocap_config, robot.sensors.mocap_marker_offset, session, robot_id="bench").start()
        bridge_thread = threading.Thread(target=bridge.run, name="archer-bench-mocap", daemon=True)
        bridge_thread.start()
        mocap = ZenohMocapSource(session, "bench")
        stamp = session.declare_subscriber(topics.key("bench", "mocap"), _mocap_latency(latencies_s))
        # a benchmark of the bus, on the limits it was asked for (the plant runs the same ones)
        backend = CanopenBackend(
            robot, config=load_canopen_config(overrides=overrides), mocap=mocap, allow_sim_limits=True
        )
        loop = LowlevelLoop(robot, load_lowlevel_config(overrides=["lowlevel.rate_hz=500"]), backend, autostart=True)
        node = LowlevelNode(loop, session, robot_id="bench")
        thread = threading.Thread(target=node.run, name="archer-bench-lowlevel", daemon=True)
        try:
            thread.start()
            _wait_for(thread, "armed with every drive", lambda: bool(backend.drive_states()) and _armed(loop))
            start = loop.controller.cycles
            _wait_for(thread, "50 more cycles", lambda: loop.controller.cycles >= start + 50)
            stats0, cycles0 = plant.stats(), replace(backend.stats)
            del latencies_s[:]
            t0 = time.monotonic()
            time.sleep(args.seconds)
            wall = time.monotonic() - t0
            stats1 = plant.stats()
            supervisor = loop.supervisor.state
            mocap_latency = np.array(latencies_s) * 1e3
        finally:
            node.stop()
            thread.join(_NODE_WAIT_S)
            node.close()
            backend.close()  # already closed by the node's shutdown unless it never started
            stamp.undeclare()
            bridge.stop()
            bridge_thread.join(_NODE_WAIT_S)
            bridge.close()
            plant.close_plant()
    bridge_status = bridge.status()
    # one latency per complete cycle, newest last; the deque keeps the last 20000 (a long run's)
    recent = list(backend.stats.sync_to_tpdo)
    window = min(backend.stats.complete - cycles0.complete, len(recent))
    latencies = np.array(recent[len(recent) - window :]) * 1e3
    return {
        "realtime_factor": (stats1.sim_s - stats0.sim_s) / (stats1.wall_s - stats0.wall_s),
        "sync_to_tpdo_ms": {
            "p50": float(np.percentile(latencies, 50)) if latencies.size else None,
            "p99": float(np.percentile(latencies, 99)) if latencies.size else None,
        },
        "cycles_completed_fraction": completed_fraction(cycles0, backend.stats),
        "bus_load_fraction": (stats1.bus.bits - stats0.bus.bits) / (hil_config.bus.bitrate * wall),
        "rate_hz": backend.config.rate_hz,
        "seconds": wall,
        "supervisor": supervisor,
        "handoff_dropped": node.handoff.dropped,
        "mocap_latency_ms": {
            "p50": float(np.percentile(mocap_latency, 50)) if mocap_latency.size else None,
            "p99": float(np.percentile(mocap_latency, 99)) if mocap_latency.size else None,
        },
        "mocap_samples": mocap.received,
        "mocap_published": bridge_status.published,
    }


def _free_udp_ports() -> tuple[int, int]:
    """Two distinct UDP ports free on 127.0.0.1 now (the NatNet command and data ports)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as a, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as b:
        a.bind(("127.0.0.1", 0))
        b.bind(("127.0.0.1", 0))
        return int(a.getsockname()[1]), int(b.getsockname()[1])


def _mocap_latency(out: list[float]) -> Callable[[Any], None]:
    """A ``mocap`` subscriber's callback appending each sample's latency at receipt, s (:func:`run_hil`)."""
    from core import messages
    from core.errors import WireError

    def on_sample(sample: Any) -> None:
        now = time.monotonic()
        try:
            msg = messages.decode(sample.payload.to_bytes(), messages.Mocap)
        except WireError:
            return
        out.append(now - msg.t + msg.latency)

    return on_sample


#: s the hil bench waits for the node to arm (commissioning four drives) or to stop.
_NODE_WAIT_S = 60.0


def _armed(loop: Any) -> bool:
    return loop.supervisor.state == "ARMED" and loop.last is not None


def _wait_for(thread: threading.Thread, what: str, condition: Callable[[], bool]) -> None:
    """Poll ``condition`` while the node's ``thread`` runs; :class:`DeployError` when it ended or took too long."""
    end = time.monotonic() + _NODE_WAIT_S
    while not condition():
        if not thread.is_alive():
            raise DeployError(f"bench hil: the lowlevel node stopped before being {what} (see the log above)")
        if time.monotonic() > end:
            raise DeployError(f"bench hil: the lowlevel node was not {what} within {_NODE_WAIT_S:g} s")
        time.sleep(0.005)


def completed_fraction(before: CycleStats, after: CycleStats) -> float:
    """Cycles completed (every TPDO1 in time) over the periods the schedule called for between two
    snapshots of the backend's counters: Δcomplete / (Δcycles + Δskipped).

    Counted in periods, not wall time: a window opened just after a late cycle (one that ran into
    the next period) holds one cycle more than ``wall·rate + 1``, and a run that completed every
    cycle read 1.002. Each period is either run (and completes or not) or skipped, so the fraction
    is at most 1 and is 1 exactly when every period completed. Raises :class:`DeployError` when
    no period passed.
    """
    periods = (after.cycles - before.cycles) + (after.skipped - before.skipped)
    if periods <= 0:
        raise DeployError("bench hil: no cycle ran between the two snapshots; raise --seconds")
    return (after.complete - before.complete) / periods


def run_envelope(args: argparse.Namespace) -> dict[str, Any]:
    """The ``envelope`` target: :func:`sim.sweep_envelope.run_envelope` of the published sweep (``--quick``:
    the reduced one) on ``--limits``, on all cores or ``--cluster``; with ``--plot`` also its figure."""
    from dataclasses import replace

    from sim.sweep_envelope import FULL, QUICK, write_envelope_figure
    from sim.sweep_envelope import run_envelope as bisect_envelope

    spec = replace(QUICK if args.quick else FULL, limits=args.limits)
    envelope = bisect_envelope(spec, cluster=args.cluster, progress=True, table=args.table)
    summary = envelope.summary()
    if args.plot is None:
        return summary
    try:
        write_envelope_figure(envelope, args.plot)
    except OSError as exc:
        raise DeployError(f"bench envelope: cannot write the figure {args.plot}: {exc}") from exc
    return {**summary, "plot": str(args.plot)}


def run_flips(args: argparse.Namespace) -> dict[str, Any]:
    """The ``flips`` target: :func:`sim.flip_bench.run_flip_bench` of the default pitch and roll flip
    requests over 5 seeds on ``--limits`` (``--model-error``: the seeds' model-error fraction), on all
    cores or ``--cluster``."""
    from dataclasses import replace

    from sim.flip_bench import DEFAULT, run_flip_bench

    spec = replace(DEFAULT, limits=args.limits)
    if args.model_error is not None:
        spec = replace(spec, model_error_fraction=args.model_error)
    return run_flip_bench(spec, cluster=args.cluster, progress=True).summary()


def _resolve(spec: str) -> Callable[[argparse.Namespace], dict[str, Any]]:
    module, _, func = qualified(spec).partition(":")
    target: Callable[[argparse.Namespace], dict[str, Any]] = getattr(importlib.import_module(module), func)
    return target


def placement(args: argparse.Namespace, target: str) -> frozenset[int] | None:
    """Where ``target`` runs: None under ``archer --cpus`` (already placed) or when its profile
    process is unpinned or None, else that process's CPUs (:data:`PLACEMENT`)."""
    profile, process = PLACEMENT.get(target, ("", None))
    if getattr(args, "cpus", None) is not None or process is None:
        return None
    from deploy.commands.up import profile_cpus

    return profile_cpus(profile, process) or None


def idle_cpus(target: str, cpus: frozenset[int]) -> frozenset[int]:
    """The CPUs that poll when idle while ``target`` runs on ``cpus``: its profile's
    ``poll_idle_cpus`` among them (all of them for e2e, which runs the stack's processes).
    Only the measured process's own: an idle CPU polling next to it slowed the MPC stream
    (p99 4.1–6.2 vs 3.7–4.2 ms with CPU 1 alone polling, three alternations)."""
    if target not in PLACEMENT:
        return frozenset()
    from deploy.commands.up import load_profile, profile_file

    profile, process = PLACEMENT[target]
    polling = frozenset(load_profile(profile_file(profile)).poll_idle_cpus) & affinity.available_cpus()
    return polling if process is None else polling & cpus


#: What each target measures, for the progress line on stderr.
_WORK: dict[str, Callable[[argparse.Namespace], str]] = {
    "mpc": lambda a: f"{a.updates} closed-loop updates, then {a.updates} paced at the service's rate",
    "hil": lambda a: f"{a.seconds:g} s of the canopen lowlevel against the HIL plant",
    "e2e": lambda a: "the sim stack as processes over Zenoh, state → plan latency",
    "loop": lambda a: f"{a.seconds:g} s of the 1 kHz loop on the twin",
    "envelope": lambda a: f"the {'quick' if a.quick else 'full'} push envelope (bisections over impulse)",
    "flips": lambda a: "the default pitch and roll flip requests over 5 seeds",
}


def _run_target(name: str, func: Callable[[argparse.Namespace], dict[str, Any]], args: argparse.Namespace) -> Any:
    """Run one target where its process runs; progress on stderr (stdout carries only the JSON)."""
    with affinity.pinned(placement(args, name)) as cpus, affinity.poll_when_idle(idle_cpus(name, cpus)) as idle:
        work = _WORK[name](args) if name in _WORK else "running"
        print(f"archer bench {name}: {work} on CPU {affinity.format_cpus(cpus)} …", file=sys.stderr, flush=True)
        start = time.monotonic()
        result = func(args)
        print(f"archer bench {name}: done in {time.monotonic() - start:.1f} s", file=sys.stderr, flush=True)
    result.setdefault("cpus", affinity.format_cpus(cpus))
    result["idle"] = idle.describe()
    return result


def _child_argv(args: argparse.Namespace) -> list[str]:
    child = qualified("deploy.cli")
    argv = [sys.executable, "-m", child, *cpus_argv(getattr(args, "cpus", None)), "bench", args.target]
    argv += ["--updates", str(args.updates), "--limits", args.limits, "--seconds", str(args.seconds)]
    for o in args.overrides:
        argv += ["--set", o]
    if args.plot is not None:
        argv += ["--plot", str(args.plot)]
    if args.quick:
        argv.append("--quick")
    if args.cluster is not None:
        argv += ["--cluster", args.cluster]
    argv += ["--table", str(args.table)]
    if args.model_error is not None:
        argv += ["--model-error", repr(args.model_error)]
    if args.json:
        argv.append("--json")
    return argv


def run(args: argparse.Namespace) -> int:
    if args.plot is not None and args.target not in ("mpc", "envelope", "all"):
        print(f"archer bench: error: --plot draws the mpc or envelope figure, not {args.target}'s", file=sys.stderr)
        return 2
    if os.environ.get(_THREADS_ENV) != "1":
        env = {**os.environ, _THREADS_ENV: "1"}
        return subprocess.run(_child_argv(args), env=env, check=False).returncode
    if args.target == "all":
        out: dict[str, Any] = {}
        unavailable: dict[str, str] = {}
        for name in ALL_TARGETS:
            try:
                func = _resolve(TARGETS[name])
            except ImportError as exc:
                unavailable[name] = str(exc)
                continue
            out[name] = _run_target(name, func, args)
        if unavailable:
            out["unavailable"] = unavailable
    else:
        out = _run_target(args.target, _resolve(TARGETS[args.target]), args)
    if args.json:
        sys.stdout.write(json.dumps(out) + "\n")
    else:
        sys.stdout.write(json.dumps(out, indent=2) + "\n")
    return 0
