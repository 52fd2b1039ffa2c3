"""What ``archer up`` decides for a whole stack before starting it: the limits, the loop rates, the operator.

- **Limits**: the profile's ``limits`` goes to every subcommand that takes ``--limits``
  (:data:`LIMITS_COMMANDS`: service, lowlevel, hil, dashboard); a process that names limits itself
  (``--limits`` in its ``cmd``, a ``limits`` key in its ``set``) is refused (:func:`refuse_own_limits`).
- **Banner** (:func:`stack_banner`): the limits (wheel torque N·m, wheel speed rad/s, spring N/m, foot
  force N) and the rate each loop really runs: the lowlevel's after its ``--set`` (its backend's cycle:
  ``canopen.rate_hz`` for canopen, which the lowlevel rate must equal), the state rate, the MPC's.
- **Operator** (:func:`check_operator_credential`): a profile with ``require_operator`` (hardware)
  does not start without an operator token, since otherwise nobody could arm it.
"""

from __future__ import annotations

import argparse
import contextlib
import io
from collections.abc import Sequence

from core import config as core_config
from deploy.errors import DeployError


def subcommand_parsers() -> dict[str, argparse.ArgumentParser]:
    """Every registered ``archer`` subcommand's parser, by name."""
    from deploy.cli import build_parser

    for action in build_parser()._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


#: The stack's subcommands that take ``--limits`` (``archer up`` passes its profile's to each; the recorder
#: takes none: it records what the others publish).
LIMITS_COMMANDS = frozenset({"service", "lowlevel", "hil", "dashboard"})


def refuse_own_limits(name: str, args: Sequence[str], sets: Sequence[str]) -> None:
    """Fail when process ``name`` names limits itself in its arguments or its ``--set`` KEY=VALUEs:
    the profile's ``limits`` is the one source."""
    own = [a for a in args if a == "--limits" or a.startswith("--limits=")]
    own += [kv for kv in sets if core_config.parse_override(kv)[0][-1] == "limits"]
    if own:
        raise DeployError(
            f"process {name}: {own[0]!r} sets the limits of one process; the profile's top-level `limits` "
            "decides them for every process of the stack (remove it, or change the profile's `limits`)"
        )


def check_operator_credential(profile_name: str) -> None:
    """Fail unless an operator token is configured (``$ARCHER_OPERATOR_TOKEN`` or dashboard.toml)."""
    from dashboard.config import OPERATOR_TOKEN_ENV, load_dashboard_config, resolve_operator_token
    from dashboard.errors import DashboardError

    try:
        token = resolve_operator_token(load_dashboard_config())
    except DashboardError as exc:
        raise DeployError(f"profile {profile_name!r}: {exc}") from None
    if token is None:
        raise DeployError(
            f"profile {profile_name!r} needs an operator credential: without one nobody can arm the robot "
            f"(the dashboard would be read-only). Set one, e.g. `export {OPERATOR_TOKEN_ENV}=$(python3 -c "
            f"'import secrets; print(secrets.token_urlsafe(24))')`, or `operator_token` in "
            f"{core_config.config_path('dashboard.toml')}; nothing was started"
        )


def stack_banner(limits: str | None, commands: Sequence[tuple[str, tuple[str, ...]]]) -> list[str]:
    """The lines ``archer up`` prints before starting: the profile's ``limits``, the effective rate of
    each loop, from the (process name, archer command line) ``commands``.

    Raises :class:`DeployError` when a canopen lowlevel's ``lowlevel.rate_hz`` is not its cycle's.
    """
    from core.params import load_robot
    from deploy.commands.common import describe_limits

    lines = []
    if limits is not None:
        lines.append(f"{describe_limits(load_robot(limits))} (every process: the profile's)")
    parsers = subcommand_parsers()
    for name, command in commands:
        if not command or command[0] not in ("lowlevel", "service"):
            continue
        args = _parse(parsers[command[0]], command[1:])
        if command[0] == "lowlevel":
            lines.append(f"{name}: {_lowlevel_rates(args)}")
        else:
            from service.config import load_mpc_config

            mpc = load_mpc_config(overrides=tuple(o for o in args.overrides if not o.startswith("service.")))
            lines.append(f"{name}: MPC at {mpc.rate_hz:g} Hz, horizon N={mpc.horizon}")
    return lines


def _parse(parser: argparse.ArgumentParser, argv: Sequence[str]) -> argparse.Namespace:
    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        return parser.parse_args(list(argv))


def _lowlevel_rates(args: argparse.Namespace) -> str:
    from deploy.commands.lowlevel import check_rate, split_overrides
    from lowlevel.config import load_lowlevel_config

    lowlevel_overrides, canopen_overrides = split_overrides(args.overrides)
    config = load_lowlevel_config(overrides=lowlevel_overrides)
    if args.backend == "canopen":
        from lowlevel.canopen_config import load_canopen_config

        cycle_hz = load_canopen_config(overrides=canopen_overrides).rate_hz
        check_rate(config.rate_hz, cycle_hz, "canopen")
        where = f"the canopen cycle (SYNC at {cycle_hz:g} Hz)"
    else:
        where = f"the {args.backend} backend"
    return f"loop at {config.rate_hz:g} Hz on {where}, state at {config.state_rate_hz:g} Hz"
