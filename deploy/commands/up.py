"""``archer up``: run the whole stack of a profile (``configs/profiles/<name>.toml``) under the process supervisor.

A profile lists the processes to run (validated by :class:`Profile`; unknown keys
are errors)::

    description = "the stack on the MuJoCo twin"
    autostart = true                 # arm and hop without an operator (false on hardware)
    limits = "sim"                   # robot.toml limits profile of every process (hil, hardware: "hardware")
    require_operator = false         # true: refuse to start without an operator credential (hardware)

    [stop]                           # seconds; SIGINT → grace → SIGTERM → term_timeout → SIGKILL
    grace = 5.0

    [processes.lowlevel]
    cmd = ["lowlevel", "--backend", "twin"]   # an `archer` subcommand and its arguments
    autostart_args = ["--autostart"]          # appended when autostart is on
    set = ["lowlevel.rate_hz=1000"]           # passed as --set KEY=VALUE

    [processes.service]
    cmd = ["service"]
    cpus = [1]                       # run on CPU 1 only (archer --cpus 1 service ...)

    [processes.recorder]
    cmd = ["record", "--sessions-dir", "${sessions_dir}"]
    optional = true                  # may die with a warning

    [processes.bridge]
    argv = ["${python}", "-m", "some.tool"]   # a program outside `archer` (no common arguments)

Each ``cmd`` process runs as ``python -m deploy.cli [--cpus LIST] CMD... [--limits L] --zenoh-config FILE
--robot ID [--set KEY=VALUE ...] [autostart_args]``; ``argv`` processes run as
written. Both get ``$ARCHER_ZENOH_CONFIG`` and may use the placeholders
``${python}``, ``${robot}``, ``${zenoh_config}``, ``${sessions_dir}``,
``${profile}`` (``$$`` is a literal ``$``). ``cpus`` pins a ``cmd`` process (every
thread) to those CPUs (:mod:`core.affinity` says why); CPUs this machine lacks are dropped
with a warning, and a process left with none runs unpinned. The top-level
``poll_idle_cpus = [0, 1]`` makes those CPUs poll instead of halting when idle while the
stack runs (root only; otherwise a line says it was not set), restored at stop.

**The profile's ``limits`` is the one source of the limits**: every subcommand that takes
``--limits`` (service, lowlevel, hil, dashboard) gets ``--limits L``, and a ``cmd``, ``set`` or
``--set`` that names limits itself is refused; a profile without ``limits`` may run none of them.
The banner prints the limits and each loop's effective rate; a lowlevel rate that is not its
canopen cycle's is refused before anything starts. ``require_operator = true`` (the hardware
profile): without an operator credential nothing starts (:mod:`deploy.stack_limits`).

Before anything starts, ``archer up`` checks that every ``cmd`` subcommand is
registered in :mod:`deploy.cli` and accepts the full command line it will get
(parsed in-process); a missing command or a rejected argument fails at once,
naming the process. ``--set PROCESS.KEY=VALUE`` passes ``--set KEY=VALUE`` to
the process named PROCESS (e.g. ``--set lowlevel.lowlevel.rate_hz=500``).
``--no-record`` / ``--no-dashboard`` leave out the processes named ``recorder``
/ ``dashboard``. The dashboard's URL (``configs/dashboard.toml``'s host and port,
or :data:`core.topics.DEFAULT_DASHBOARD_URL`) is printed once it is up: when it
prints a URL, or when its port accepts connections.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import itertools
import os
import string
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated
from urllib.parse import urlsplit

import msgspec

from core import affinity
from core import config as core_config
from core.errors import ConfigError
from core.module_names import qualified
from core.params import LIMITS_PROFILES
from core.topics import DEFAULT_DASHBOARD_URL, DEFAULT_ROBOT_ID, ZENOH_CONFIG_ENV, validate_robot_id
from deploy.acl import COMMAND_ROLES
from deploy.cli import cpus_argv
from deploy.errors import DeployError
from deploy.procman import RESTARTS_MAX, ProcessManager, ProcessSpec, ReadyProbe, StopPolicy
from deploy.stack_limits import LIMITS_COMMANDS, check_operator_credential, refuse_own_limits, stack_banner

if TYPE_CHECKING:
    from deploy.credentials import Credentials

#: Profiles shipped in ``configs/profiles/``.
PROFILES = ("sim", "hil", "hardware")
#: Default directory of recorded sessions.
DEFAULT_SESSIONS_DIR = "sessions"
#: Process names that --no-dashboard / --no-record leave out.
DASHBOARD = "dashboard"
RECORDER = "recorder"
#: A URL with an explicit port in the dashboard's output.
DASHBOARD_URL_PATTERN = r"(https?://[A-Za-z0-9.\-]+:\d+)"

Seconds = Annotated[float, msgspec.Meta(gt=0.0, le=600.0)]
ProcessName = Annotated[str, msgspec.Meta(pattern=r"^[a-z0-9_-]{1,64}$")]


class StopSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Seconds to wait after SIGINT (``grace``), SIGTERM (``term_timeout``) and SIGKILL (``kill_timeout``)."""

    grace: Seconds = 5.0
    term_timeout: Seconds = 3.0
    kill_timeout: Seconds = 2.0


class ProcessEntry(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One ``[processes.<name>]`` table: exactly one of ``cmd`` (an ``archer`` subcommand) or ``argv``.

    ``optional`` may exit with a warning; ``enabled`` false leaves it out;
    ``autostart_args`` appended when autostart is on; ``set`` KEY=VALUE strings
    passed as ``--set`` (``cmd`` only); ``env`` extra environment; ``nice`` the
    scheduling niceness (−20–19, via ``nice -n`` and given to the child's session
    autogroup, see :mod:`deploy.procman`): on a small machine the dashboard
    and the recorder yield the CPU to the lowlevel and the MPC; a negative value
    (the real-time parts of the ``hil`` profile) needs ``CAP_SYS_NICE`` or
    ``ulimit -e``, else the process runs at 0 with a warning. ``stop_last``: stopped
    after the others have exited (the ``hil`` bus outlives the lowlevel, which
    disables the drives on it as it stops). ``cpus``: the CPUs it runs on (``cmd`` only,
    passed as ``archer --cpus``; empty: wherever the scheduler puts it). ``restarts``: how
    often an ``optional`` process that dies is started again (the k-th after
    ``restart_backoff_s · 2^(k−1)`` s, :mod:`deploy.procman`); ``${session_stamp}`` in its
    command is the stack's session stamp, so a restarted recorder writes the session's next part.
    """

    cmd: tuple[str, ...] = ()
    argv: tuple[str, ...] = ()
    optional: bool = False
    enabled: bool = True
    autostart_args: tuple[str, ...] = ()
    set: tuple[str, ...] = ()
    env: dict[str, str] = {}
    nice: Annotated[int, msgspec.Meta(ge=-20, le=19)] = 0
    stop_last: bool = False
    restarts: Annotated[int, msgspec.Meta(ge=0, le=RESTARTS_MAX)] = 0
    restart_backoff_s: Annotated[float, msgspec.Meta(gt=0.0, le=600.0)] = 1.0
    cpus: tuple[Annotated[int, msgspec.Meta(ge=0, le=affinity.MAX_CPU)], ...] = ()

    def __post_init__(self) -> None:
        if bool(self.cmd) == bool(self.argv):
            raise ValueError("give exactly one of `cmd` (an archer subcommand) or `argv` (a program)")
        if self.argv and (self.set or self.autostart_args or self.cpus):
            raise ValueError(
                "`set`, `autostart_args` and `cpus` apply to `cmd` processes only (run a program under taskset -c)"
            )


class Profile(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A ``configs/profiles/<name>.toml`` file. ``poll_idle_cpus``: CPUs that poll instead of
    halting when idle while the stack runs (:func:`core.affinity.poll_when_idle`). ``limits``: the
    ``robot.toml`` limits profile of every process that takes ``--limits``; ``require_operator``:
    refuse to start without an operator credential."""

    processes: dict[ProcessName, ProcessEntry]
    autostart: bool
    limits: str | None = None
    require_operator: bool = False
    description: str = ""
    stop: StopSettings = StopSettings()
    poll_idle_cpus: tuple[Annotated[int, msgspec.Meta(ge=0, le=affinity.MAX_CPU)], ...] = ()

    def __post_init__(self) -> None:
        if not self.processes:
            raise ValueError("a profile needs at least one [processes.<name>] table")
        if self.limits is not None and self.limits not in LIMITS_PROFILES:
            raise ValueError(f"limits {self.limits!r} must be one of {list(LIMITS_PROFILES)}")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("up", help="run the whole stack of a profile (service, lowlevel, dashboard, recorder, ...)")
    p.add_argument(
        "--profile",
        default="sim",
        metavar="NAME|FILE",
        help=f"a profile in configs/profiles ({', '.join(PROFILES)}) or a profile TOML file (default: sim)",
    )
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop everything after S seconds")
    p.add_argument("--no-autostart", action="store_true", help="do not arm by itself; wait for an operator's command")
    p.add_argument("--no-record", action="store_true", help=f"leave out the {RECORDER} process")
    p.add_argument("--no-dashboard", action="store_true", help=f"leave out the {DASHBOARD} process")
    p.add_argument(
        "--zenoh-config",
        default=None,
        metavar="FILE",
        help=f"Zenoh config for every process (default: ${ZENOH_CONFIG_ENV}, else each process its role's "
        "authenticated config, generated on first use: deploy/credentials.py)",
    )
    p.add_argument("--robot", default=DEFAULT_ROBOT_ID, metavar="ID", help=f"robot id (default: {DEFAULT_ROBOT_ID})")
    p.add_argument(
        "--sessions-dir",
        default=DEFAULT_SESSIONS_DIR,
        metavar="DIR",
        help=f"where recordings go (default: ./{DEFAULT_SESSIONS_DIR})",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="PROCESS.KEY=VALUE",
        help="pass --set KEY=VALUE to one process, e.g. --set lowlevel.lowlevel.rate_hz=500",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    profile_path = profile_file(args.profile)
    profile = load_profile(profile_path)
    if profile.require_operator:
        check_operator_credential(profile_path.stem)
    if args.duration is not None and not args.duration > 0.0:
        raise DeployError(f"--duration must be > 0 s, got {args.duration!r}")
    specs = build_specs(
        profile,
        profile_name=profile_path.stem,
        zenoh_config=resolve_zenoh_config(args.zenoh_config),
        robot=validate_robot_id(args.robot),
        sessions_dir=Path(args.sessions_dir).resolve(),
        autostart=profile.autostart and not args.no_autostart,
        without=tuple(name for name, off in ((RECORDER, args.no_record), (DASHBOARD, args.no_dashboard)) if off),
        overrides=tuple(args.overrides),
    )
    check_commands(specs, profile_path.stem)
    _ensure_robot_id_free(specs, args.robot, args.zenoh_config)  # before any child starts (and after credentials)
    banner = stack_banner(profile.limits, [(spec.name, command) for spec, command in specs])
    url = dashboard_url(next((command for spec, command in specs if spec.name == DASHBOARD), ()))
    children = [_with_dashboard_probe(spec) if spec.name == DASHBOARD else spec for spec, _ in specs]
    stop = StopPolicy(profile.stop.grace, profile.stop.term_timeout, profile.stop.kill_timeout)
    manager: ProcessManager

    def on_ready(name: str, detail: str) -> None:
        if name == DASHBOARD:
            manager.say(f"dashboard: {detail if detail.startswith(('http://', 'https://')) else url}")

    manager = ProcessManager(children, stop=stop, on_ready=on_ready)
    for line in banner:
        manager.say(line)
    online = affinity.available_cpus()
    for line in placement_warnings(profile, online):
        manager.say(f"warning: {line}")
    with affinity.poll_when_idle(frozenset(profile.poll_idle_cpus) & online) as idle:
        if profile.poll_idle_cpus:
            manager.say(idle.describe())
        from deploy.console import watching_stack  # Zenoh: imported when the stack runs

        with watching_stack(
            args.zenoh_config, args.robot, manager.say, role=COMMAND_ROLES["up"]
        ):  # state changes, health lines
            summary = manager.run(duration=args.duration)
    print(summary.format(), flush=True)
    manager.say(summary.reason)
    return summary.exit_code


def _ensure_robot_id_free(specs: Sequence[tuple[ProcessSpec, tuple[str, ...]]], robot: str, zenoh: str | None) -> None:
    """Refuse when a process this profile starts (by its archer subcommand) is already alive under
    ``robot`` on the mesh (:mod:`deploy.stack_guard`); a profile of ``argv`` programs only is not checked."""
    from deploy.stack_guard import ensure_robot_id_free
    from deploy.zenoh_session import open_session

    starting = {command[0] for _, command in specs if command}
    if not starting:
        return
    with open_session(zenoh, role=COMMAND_ROLES["up"]) as session:
        ensure_robot_id_free(session, robot, starting, what="archer up")


# --------------------------------------------------------------------------- profile


def profile_file(profile: str) -> Path:
    """``configs/profiles/<profile>.toml``, or ``profile`` itself when it is a path to a ``.toml`` file."""
    if profile.endswith(".toml") or os.sep in profile:
        path = Path(profile)
    else:
        path = core_config.config_path(f"profiles/{profile}.toml")
    if not path.is_file():
        available = sorted(p.stem for p in core_config.config_path("profiles").glob("*.toml"))
        raise DeployError(f"profile {profile!r}: no file {path} (profiles: {', '.join(available) or 'none'})")
    return path


def load_profile(path: Path) -> Profile:
    """Read and validate a profile; unknown keys, wrong types and bad tables raise :class:`ConfigError`."""
    table = core_config.read_toml(path)
    try:
        return msgspec.convert(table, Profile, strict=True)
    except msgspec.ValidationError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def resolve_zenoh_config(option: str | None) -> Path | Credentials:
    """``--zenoh-config``, else ``$ARCHER_ZENOH_CONFIG`` (one file for every process; it must exist), else
    the machine's credentials (generated when missing): each process gets its role's config."""
    if option or os.environ.get(ZENOH_CONFIG_ENV):
        from deploy.zenoh_session import resolve_config_path  # imports zenoh: only when `archer up` runs

        return resolve_config_path(option)
    from deploy import credentials  # makes certificates with openssl on first use

    return credentials.ensure()


def process_role(name: str, command: Sequence[str]) -> str:
    """The Zenoh role of process ``name`` running ``archer COMMAND...`` (``()`` for an ``argv`` process: by
    its name); :class:`DeployError` when neither names a role of :data:`deploy.acl.COMMAND_ROLES`."""
    role = COMMAND_ROLES.get(command[0] if command else name)
    if role is None:
        raise DeployError(
            f"process {name}: no Zenoh role for {'`archer ' + command[0] + '`' if command else 'this name'} "
            f"(roles by command: {', '.join(f'{c}={r}' for c, r in COMMAND_ROLES.items())}); pass --zenoh-config"
        )
    return role


def dashboard_url(command: Sequence[str] = ()) -> str:
    """Where the dashboard serves: ``--host`` / ``--port`` in its ``command``, else ``configs/dashboard.toml``'s
    ``host`` and ``port`` when the file exists, else :data:`core.topics.DEFAULT_DASHBOARD_URL`."""
    default = urlsplit(DEFAULT_DASHBOARD_URL)
    host: object = default.hostname
    port: object = default.port
    path = core_config.config_path("dashboard.toml")
    if path.is_file():
        table = core_config.read_toml(path)
        host, port = table.get("host", host), table.get("port", port)
        if not isinstance(host, str) or not isinstance(port, int) or isinstance(port, bool):
            raise ConfigError(f"{path}: host must be a string and port an integer, got {host!r}, {port!r}")
    options = dict(itertools.pairwise(command))
    host = options.get("--host", host)
    if "--port" in options:
        try:
            port = int(options["--port"])
        except ValueError:
            raise DeployError(f"dashboard --port {options['--port']!r}: not an integer") from None
    return f"http://{host}:{port}"


def build_specs(
    profile: Profile,
    *,
    profile_name: str,
    zenoh_config: Path | Credentials,
    robot: str,
    sessions_dir: Path,
    autostart: bool,
    without: Sequence[str] = (),
    overrides: Sequence[str] = (),
    available_cpus: frozenset[int] | None = None,
) -> list[tuple[ProcessSpec, tuple[str, ...]]]:
    """The children to launch, each with its archer command line (``()`` for ``argv`` processes).
    ``zenoh_config``: one file for every process, or the credentials whose role config each gets
    (:func:`process_role`).
    ``available_cpus`` (default: the online CPUs) bounds each entry's ``cpus``
    (:func:`placement`)."""
    from deploy.session_file import new_stamp  # imports mcap: only when a stack is built

    routed = _route_overrides(profile, overrides)
    have = affinity.available_cpus() if available_cpus is None else available_cpus
    values = {
        "python": sys.executable,
        "robot": robot,
        "sessions_dir": str(sessions_dir),
        "profile": profile_name,
        "session_stamp": new_stamp(),
    }
    out: list[tuple[ProcessSpec, tuple[str, ...]]] = []
    for name, entry in profile.processes.items():
        if not entry.enabled or name in without:
            continue
        config = (
            zenoh_config
            if isinstance(zenoh_config, Path)
            else zenoh_config.config(process_role(name, entry.cmd if not entry.argv else ()))
        )
        values["zenoh_config"] = str(config)
        env = {ZENOH_CONFIG_ENV: str(config), **entry.env}
        niced = ("nice", "-n", str(entry.nice)) if entry.nice else ()
        if entry.argv:
            argv = (*niced, *_substitute(name, entry.argv, values))
            spec = _spec(name, argv, env, entry)
            out.append((spec, ()))
            continue
        sets = [*entry.set, *routed.get(name, ())]
        refuse_own_limits(name, (*entry.cmd, *entry.autostart_args), sets)
        takes_limits = entry.cmd[0] in LIMITS_COMMANDS
        if takes_limits and profile.limits is None:
            raise DeployError(
                f"profile {profile_name!r}: process {name} (`archer {entry.cmd[0]}`) takes --limits but the profile "
                f'names none: add `limits = "sim"` or `limits = "hardware"` at its top level'
            )
        command = (
            *_substitute(name, entry.cmd, values),
            *(("--limits", str(profile.limits)) if takes_limits else ()),
            "--zenoh-config",
            str(config),
            "--robot",
            robot,
            *(arg for kv in sets for arg in ("--set", kv)),
            *(_substitute(name, entry.autostart_args, values) if autostart else ()),
        )
        argv = (*niced, sys.executable, "-m", qualified("deploy.cli"), *cpus_argv(placement(entry, have)), *command)
        spec = _spec(name, argv, env, entry)
        out.append((spec, command))
    if not out:
        raise DeployError(f"profile {profile_name!r}: every process is disabled or left out")
    return out


def placement(entry: ProcessEntry, available: frozenset[int]) -> frozenset[int]:
    """The CPUs of ``entry`` that are ``available`` (empty: unpinned)."""
    return frozenset(entry.cpus) & available


def placement_warnings(profile: Profile, available: frozenset[int]) -> list[str]:
    """One line per process whose ``cpus`` name CPUs outside ``available``, and one for such
    ``poll_idle_cpus``."""
    out = []
    idle_missing = frozenset(profile.poll_idle_cpus) - available
    if idle_missing:
        out.append(
            f"poll_idle_cpus: CPU {affinity.format_cpus(idle_missing)} is not on this machine "
            f"(online: {affinity.format_cpus(available)}); left out"
        )
    for name, entry in profile.processes.items():
        missing = frozenset(entry.cpus) - available
        if entry.enabled and missing:
            kept = placement(entry, available)
            where = f"runs on CPU {affinity.format_cpus(kept)} only" if kept else "runs unpinned"
            out.append(
                f"process {name}: CPU {affinity.format_cpus(missing)} of its cpus is not on this machine "
                f"(online: {affinity.format_cpus(available)}); it {where}"
            )
    return out


def profile_cpus(profile: str, process: str) -> frozenset[int]:
    """Where profile ``profile`` (a name in configs/profiles or a file) runs ``process``, on this
    machine (empty: unpinned, or no such process). The benchmarks measure there."""
    entry = load_profile(profile_file(profile)).processes.get(process)
    return frozenset() if entry is None else placement(entry, affinity.available_cpus())


def _route_overrides(profile: Profile, overrides: Sequence[str]) -> dict[str, list[str]]:
    routed: dict[str, list[str]] = {}
    for text in overrides:
        path, _ = core_config.parse_override(text)
        name = path[0]
        entry = profile.processes.get(name)
        if entry is None or len(path) < 2:
            raise DeployError(
                f"--set {text!r}: expected PROCESS.KEY=VALUE with PROCESS one of {', '.join(profile.processes)}"
            )
        if not entry.cmd:
            raise DeployError(f"--set {text!r}: process {name} is not an archer command (it takes no --set)")
        routed.setdefault(name, []).append(text.split(".", 1)[1])
    return routed


def _spec(name: str, argv: tuple[str, ...], env: Mapping[str, str], entry: ProcessEntry) -> ProcessSpec:
    return ProcessSpec(
        name, argv, env=env, optional=entry.optional, nice=entry.nice, stop_last=entry.stop_last,
        restarts=entry.restarts, restart_backoff_s=entry.restart_backoff_s,
    )  # fmt: skip


def _substitute(name: str, args: Sequence[str], values: Mapping[str, str]) -> tuple[str, ...]:
    try:
        return tuple(string.Template(a).substitute(values) for a in args)
    except (KeyError, ValueError) as exc:
        known = ", ".join("${" + k + "}" for k in values)
        raise DeployError(f"process {name}: bad placeholder {exc} in {list(args)} (known: {known})") from None


# --------------------------------------------------------------------------- checks


def check_commands(specs: Sequence[tuple[ProcessSpec, tuple[str, ...]]], profile_name: str) -> None:
    """Fail unless every archer subcommand is registered and accepts its command line (parsed here)."""
    from deploy.cli import COMMAND_MODULES, build_parser

    parser = build_parser()
    commands = _subcommands(parser)
    missing = [(spec.name, command[0]) for spec, command in specs if command and command[0] not in commands]
    if missing:
        listed = ", ".join(f"`archer {cmd}` (process {name})" for name, cmd in missing)
        flags = {DASHBOARD: "--no-dashboard", RECORDER: "--no-record"}
        hints = [flags[name] for name, _ in missing if name in flags]
        hint = f"; leave out with {' '.join(hints)}" if hints and len(hints) == len(missing) else ""
        raise DeployError(
            f"profile {profile_name!r} needs {listed}: not available in this build (registered commands: "
            f"{', '.join(sorted(commands))}; each is a module in deploy/commands listed in deploy/cli.py "
            f"COMMAND_MODULES = {list(COMMAND_MODULES)}){hint}"
        )
    for spec, command in specs:
        if not command:
            continue
        stderr = io.StringIO()
        try:
            with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
                commands[command[0]].parse_args(list(command[1:]))
        except SystemExit:
            lines = [line for line in stderr.getvalue().splitlines() if line.strip()]
            detail = lines[-1] if lines else "rejected"
            raise DeployError(
                f"process {spec.name}: `archer {' '.join(command)}` is not accepted by `archer {command[0]}`: {detail}"
            ) from None


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _with_dashboard_probe(spec: ProcessSpec) -> ProcessSpec:
    """``spec`` with a readiness probe: the dashboard's URL in its output.

    (Not a TCP connect to its port: viser's websocket server logs every probe
    connection that sends no request as a failed handshake, with a traceback.)
    """
    probe = ReadyProbe(pattern=DASHBOARD_URL_PATTERN)
    return dataclasses.replace(spec, ready=probe)
