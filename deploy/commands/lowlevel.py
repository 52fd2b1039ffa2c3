"""``archer lowlevel --backend twin|canopen``: the real-time loop as a Zenoh process.

It refuses to start (before the backend starts) when a lowlevel, a preflight or a replay is already
alive under its robot id (:mod:`deploy.stack_guard`). ``--require-preflight`` (the ``hardware``
profile) refuses ``cmd/arm`` until ``archer preflight`` passed (:mod:`lowlevel.preflight.marker`).

The backend is chosen by name from :data:`lowlevel.backends.BACKENDS`; it adds its own options
(:meth:`~lowlevel.backends.base.Backend.add_arguments`: the twin ``--seed``, the canopen
``--allow-sim-limits``; only the chosen backend's module is imported, when the command line is
parsed) and builds itself from them (:meth:`~lowlevel.backends.base.Backend.from_args`). This
command owns the mocap source (:class:`~lowlevel.mocap_source.ZenohMocapSource` of the ``mocap``
topic) and hands it to a backend that asks for one (:class:`~lowlevel.backends.base.BackendContext`).

The limits: ``--limits``, else the backend's own (``twin`` → ``sim``, ``canopen`` → ``hardware``,
:attr:`~lowlevel.backends.base.Backend.default_limits`); ``archer up`` always passes its profile's.
The canopen backend refuses the ``sim`` limits unless ``--allow-sim-limits`` (a HIL rehearsal of
the simulation; logged as a warning).
The loop runs at the backend's rate (the twin's physics step, the canopen cycle ``canopen.rate_hz``):
a ``lowlevel.rate_hz`` that differs is refused, naming both.
"""

from __future__ import annotations

import argparse
import logging
import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

from core.params import load_robot
from deploy import zenoh_session
from deploy.commands.common import add_process_arguments, describe_limits
from deploy.errors import DeployError
from deploy.stack_guard import RobotIdInUseError, ensure_robot_id_free

if TYPE_CHECKING:
    from lowlevel.calibration import Calibration
    from lowlevel.mocap_source import MocapSource

#: The backend when ``--backend`` is not given.
DEFAULT_BACKEND = "twin"


class BackendArgumentParser(argparse.ArgumentParser):
    """The ``archer lowlevel`` parser: before parsing, it adds the options of the backend the command
    line names (``--backend``, else :data:`DEFAULT_BACKEND`) — importing that backend's module only."""

    def parse_known_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        from lowlevel.backends import BACKENDS, backend_class

        chooser = argparse.ArgumentParser(add_help=False)
        chooser.add_argument("--backend", default=DEFAULT_BACKEND)
        name = chooser.parse_known_args(args)[0].backend
        added: set[str] = self.__dict__.setdefault("_backends_added", set())
        if name in BACKENDS and name not in added:
            added.add(name)
            backend_class(name).add_arguments(self)
        return super().parse_known_args(args, namespace)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("lowlevel", help="run the lowlevel loop (estimator, PD + feed-forward, safety)")
    p.__class__ = BackendArgumentParser  # argparse builds a subcommand's parser itself; same layout, one override
    from lowlevel.backends import BACKENDS  # the names only: no backend module is imported here

    p.add_argument(
        "--backend",
        default=DEFAULT_BACKEND,
        choices=sorted(BACKENDS),
        help=f"twin (in-process MuJoCo) or canopen (default: {DEFAULT_BACKEND}); each adds its own options",
    )
    p.add_argument("--autostart", action="store_true", help="arm at start (sim/hil profiles)")
    p.add_argument("--auto-resume", action="store_true", help="a fresh plan takes SAFE back to RUNNING")
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="no real-time pacing (twin: one physics step per cycle; canopen: the plant's lockstep)",
    )
    p.add_argument(
        "--require-preflight",
        action="store_true",
        help="canopen: refuse cmd/arm until `archer preflight` passed (hardware profile; override_preflight overrides)",
    )
    add_process_arguments(
        p,
        set_help="override lowlevel.toml (canopen.* keys: configs/canopen.toml)",
        duration_help="stop after this many seconds of robot time",
        limits_help="robot.toml limits profile (default: the backend's: twin sim, canopen hardware)",
    )
    p.set_defaults(func=run)


def resolve_limits(args: argparse.Namespace) -> str:
    """``--limits``, else the backend's (:attr:`~lowlevel.backends.base.Backend.default_limits`)."""
    from lowlevel.backends import backend_class

    return str(args.limits) if args.limits is not None else backend_class(args.backend).default_limits


def split_overrides(overrides: list[str] | tuple[str, ...]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(lowlevel.toml overrides, ``canopen.*`` overrides) of ``--set``."""
    canopen = tuple(o for o in overrides if o.startswith("canopen."))
    return tuple(o for o in overrides if not o.startswith("canopen.")), canopen


def check_rate(config_rate_hz: float, backend_rate_hz: float, backend: str) -> None:
    """Refuse a ``lowlevel.rate_hz`` other than the rate the backend cycles at."""
    from lowlevel.backends import backend_class

    if math.isclose(config_rate_hz, backend_rate_hz, rel_tol=1e-9):
        return
    source = backend_class(backend).rate_source
    raise DeployError(
        f"lowlevel.rate_hz is {config_rate_hz:g} Hz but the {backend} backend cycles at {backend_rate_hz:g} Hz "
        f"({source}): the loop's overrun and state rates would be wrong. Pass --set lowlevel.rate_hz="
        f"{backend_rate_hz:g} (and lowlevel.state_decimation for the state rate)"
    )


def mocap_source_factory(args: argparse.Namespace) -> Callable[[], MocapSource]:
    """What builds the ``mocap`` topic's source for a backend that asks: a
    :class:`~lowlevel.mocap_source.ZenohMocapSource` of ``archer/<robot>/mocap`` on a session of its own
    (``--zenoh-config``, role robot), closed with it."""

    def build() -> MocapSource:
        from lowlevel.mocap_source import ZenohMocapSource

        session = zenoh_session.open_session(args.zenoh_config, role="robot")
        return ZenohMocapSource(session, args.robot, owns_session=True)

    return build


def calibration_for(args: argparse.Namespace) -> Calibration | None:
    """The robot's calibration file (:mod:`lowlevel.calibration`) on the canopen backend (real sensors); the
    twin's sensors are the model's, uncorrected (None)."""
    if args.backend != "canopen":
        return None
    from lowlevel.calibration import load_calibration

    return load_calibration(robot_id=args.robot)


def preflight_gate(args: argparse.Namespace, backend: object) -> Callable[[], str | None] | None:
    """``--require-preflight``: the arming rule on the canopen backend's bus (None without the flag)."""
    if not args.require_preflight:
        return None
    from lowlevel.backends.canopen import CanopenBackend
    from lowlevel.preflight.config import load_preflight_config
    from lowlevel.preflight.marker import bus_name, preflight_refusal

    if not isinstance(backend, CanopenBackend):
        raise DeployError("--require-preflight needs --backend canopen (the preflight checks the CAN bus)")
    bus, max_age_s, robot_id = bus_name(backend.config.bus.bus_kwargs()), load_preflight_config().max_age_s, args.robot
    return lambda: preflight_refusal(robot_id, bus, max_age_s)


def run(args: argparse.Namespace) -> int:
    from lowlevel.backends import BackendContext, backend_class
    from lowlevel.config import load_lowlevel_config
    from lowlevel.loop import LowlevelLoop
    from lowlevel.node import LowlevelNode, install_signal_handlers
    from lowlevel.supervisor import SupervisorConfig

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    robot = load_robot(resolve_limits(args))
    lowlevel_overrides, _ = split_overrides(args.overrides)
    config = load_lowlevel_config(overrides=lowlevel_overrides)
    context = BackendContext(robot_id=args.robot, mocap_source=mocap_source_factory(args))
    backend = backend_class(args.backend).from_args(args, robot, context)
    rate_hz = 1.0 / backend.period_s
    try:
        check_rate(config.rate_hz, rate_hz, backend.name)
    except DeployError:
        backend.close()
        raise
    try:
        gate = preflight_gate(args, backend)
    except DeployError:
        backend.close()
        raise
    loop = LowlevelLoop(
        robot,
        config,
        backend,
        supervisor_config=SupervisorConfig.from_lowlevel(config, auto_resume=args.auto_resume),
        autostart=args.autostart,
        preflight_gate=gate,
        calibration=calibration_for(args),
    )
    with zenoh_session.open_session(args.zenoh_config, role="robot") as session:
        try:  # before this process's token and before the backend starts (node.run commissions the drives)
            ensure_robot_id_free(session, args.robot, ("lowlevel", "preflight"), what="archer lowlevel")
        except RobotIdInUseError:
            backend.close()  # the canopen backend's mocap session
            raise
        node = LowlevelNode(loop, session, robot_id=args.robot)
        install_signal_handlers(node)
        print(
            f"lowlevel: backend {backend.name}, robot {args.robot}, loop {rate_hz:g} Hz, state "
            f"{config.state_rate_hz:g} Hz; {describe_limits(robot)}",
            flush=True,
        )
        try:
            node.run(args.duration)
        finally:
            node.close()
    return 0
