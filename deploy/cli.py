"""The ``archer`` command: one subcommand per module in :mod:`deploy.commands`.

Each command module exposes ``register(subparsers)``, which adds its parser and
sets ``func`` (called with the parsed namespace, returning an exit code).
Modules are imported lazily by name so a missing optional part never breaks the
others.
"""

from __future__ import annotations

import argparse
import faulthandler
import importlib
import signal
import sys
from collections.abc import Iterable, Sequence

from core import affinity
from core.errors import CoreError
from core.module_names import qualified

#: Command modules under ``deploy.commands``, in help order.
COMMAND_MODULES = (
    "model",
    "up",
    "service",
    "lowlevel",
    "hil",
    "mocap",
    "bench",
    "dashboard",
    "record",
    "log",
    "replay",
    "sim",
    "status",
    "estop",
    "docs",
    "preflight",
    "calibrate",
    "drives",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="archer",
        description="ARCHER hopping-robot MPC: hardware-in-the-loop deployment service.",
    )
    parser.add_argument(
        "--cpus",
        type=_cpu_list,
        default=None,
        metavar="LIST",
        help="run this process (every thread) on these CPUs, e.g. 1 or 0,2 or 0-3 (taskset -c notation; "
        "the profiles' `cpus` pass it: core/affinity.py says why)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(qualified(f"deploy.commands.{name}")).register(sub)
    return parser


#: The signal on which every ``archer`` process prints all its threads' stacks to stderr and goes on
#: (``kill -USR1 PID``: where a process that does not answer or exit is waiting).
STACKS_SIGNAL = signal.SIGUSR1


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()  # core (imported above) pinned BLAS to one thread: core/__init__.py
    args = parser.parse_args(argv)
    _print_stacks_on_signal()
    try:
        if args.cpus is not None:
            affinity.pin_process(args.cpus)
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except CoreError as exc:  # every package's root error subclasses CoreError
        print(f"archer {args.command}: error: {exc}", file=sys.stderr)
        return 2


def _print_stacks_on_signal() -> None:
    """:data:`STACKS_SIGNAL` prints every thread's stack to stderr — where stderr is a file: not for an
    in-process caller whose stderr is captured in memory (the tests' ``capsys``)."""
    try:
        faulthandler.register(STACKS_SIGNAL, file=sys.stderr, all_threads=True, chain=False)
    except (ValueError, RuntimeError):  # io.UnsupportedOperation (no fileno) is a ValueError; stderr None
        return


def cpus_argv(cpus: Iterable[int] | None) -> tuple[str, ...]:
    """The global option that runs a child ``archer`` on ``cpus`` (``()`` for None or none):
    goes between ``-m deploy.cli`` and the subcommand."""
    return ("--cpus", affinity.format_cpus(cpus)) if cpus else ()


def _cpu_list(text: str) -> frozenset[int]:
    try:
        return affinity.parse_cpus(text)
    except affinity.AffinityError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


if __name__ == "__main__":
    sys.exit(main())
