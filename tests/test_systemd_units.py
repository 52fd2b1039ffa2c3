"""The systemd units of ``deploy/systemd/`` against the code and the profiles they mirror.

- ``systemd-analyze verify`` (when installed) accepts every unit without a warning, with
  ``ExecStart`` pointed at this checkout's ``archer`` (it checks the program exists);
- every service has a Description and one ExecStart running ``/opt/archer/venv/bin/archer
  <subcommand> ...`` whose subcommand is one of ``deploy.cli.COMMAND_MODULES`` and whose
  arguments ``archer``'s own parser accepts;
- the priorities and placement (``Nice=``, ``CPUAffinity=``, and ``CPUWeight=`` the kernel's
  weight of that nice) equal the ``[processes.<X-Archer-Process>]`` entry of
  ``configs/profiles/<X-Archer-Profile>.toml``, and the unit runs that entry's subcommand:
  a profile changed without its unit fails here (proven on a changed copy);
- safety: the lowlevel is not restarted and starts disarmed (no ``--autostart``, no
  ``--auto-resume``); the recorder is always restarted and may write its sessions
  directory only; every service runs hardened (NoNewPrivileges, ProtectSystem=strict,
  PrivateTmp) as the unprivileged ``archer`` user with the Zenoh config of its role at
  ``/etc/archer/zenoh/<role>.json5`` (docs/deployment.md); the operator token comes from a
  root-only EnvironmentFile; the targets want exactly the services installed into them.
"""

from __future__ import annotations

import shlex
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from support import ROOT

from deploy import certs, cli

UNITS = ROOT / "deploy" / "systemd"
PROFILES = ROOT / "configs" / "profiles"
ARCHER = "/opt/archer/venv/bin/archer"
#: The kernel's CFS weight of each nice -20..19 (kernel/sched/core.c ``sched_prio_to_weight``);
#: cgroup v2 ``cpu.weight`` 100 is nice 0's 1024.
# fmt: off
_WEIGHTS = (
    88761, 71755, 56483, 46273, 36291, 29154, 23254, 18705, 14949, 11916,  # -20 .. -11
    9548, 7620, 6100, 4904, 3906, 3121, 2501, 1991, 1586, 1277,  # -10 .. -1
    1024, 820, 655, 526, 423, 335, 272, 215, 172, 137,  # 0 .. 9
    110, 87, 70, 56, 45, 36, 29, 23, 18, 15,  # 10 .. 19
)
# fmt: on
KERNEL_WEIGHT = dict(zip(range(-20, 20), _WEIGHTS, strict=True))
#: The Zenoh role of each subcommand (docs/deployment.md, "Setting it up"; ``deploy.certs.ROLES``):
#: its config is ``/etc/archer/zenoh/<role>.json5``; the lowlevel alone uses the robot's ``zenoh.json5``.
ZENOH_ROLE = {"mocap": "mocap", "service": "service", "dashboard": "operator", "record": "monitor"}
ROBOT = {"archer-lowlevel.service", "archer-mocap.service"}
DESKTOP = {"archer-service.service", "archer-dashboard.service", "archer-recorder.service"}

Unit = dict[str, dict[str, list[str]]]


def parse_unit(text: str) -> Unit:
    """A unit file as section → key → values (repeated keys keep every value; comments and blanks skipped)."""
    out: Unit = {}
    section: dict[str, list[str]] | None = None
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            section = out.setdefault(line[1:-1], {})
            continue
        key, sep, value = line.partition("=")
        if section is None or not sep:
            raise AssertionError(f"line {number}: not a key=value in a section: {raw!r}")
        section.setdefault(key.strip(), []).append(value.strip())
    return out


def load(name: str) -> Unit:
    return parse_unit((UNITS / name).read_text())


def one(unit: Unit, section: str, key: str) -> str | None:
    values = unit.get(section, {}).get(key)
    if values is None:
        return None
    assert len(values) == 1, f"[{section}] {key} given {len(values)} times"
    return values[0]


def exec_argv(unit: Unit) -> list[str]:
    start = one(unit, "Service", "ExecStart")
    assert start, "no ExecStart"
    return shlex.split(start)


def services() -> list[str]:
    return sorted(p.name for p in UNITS.glob("*.service"))


def require_command(sub: str) -> None:
    if sub == "mocap" and sub not in cli.COMMAND_MODULES:
        pytest.skip("`archer mocap` (the mocap bridge) is not in deploy.cli yet: it lands with the mocap branch")


def profile_mismatches(unit: Unit, profile: dict) -> list[str]:
    """Where ``unit``'s priority, placement and command differ from its profile entry (empty: they agree)."""
    process = one(unit, "Unit", "X-Archer-Process")
    entry = profile.get("processes", {}).get(process)
    if entry is None:
        return [f"profile has no [processes.{process}]"]
    problems = []
    nice = int(entry.get("nice", 0))
    unit_nice = int(one(unit, "Service", "Nice") or 0)
    if unit_nice != nice:
        problems.append(f"Nice={unit_nice}, profile nice = {nice}")
    cpus = [int(c) for c in entry.get("cpus", [])]
    affinity = [int(c) for c in (one(unit, "Service", "CPUAffinity") or "").split()]
    if affinity != cpus:
        problems.append(f"CPUAffinity={affinity}, profile cpus = {cpus}")
    weight = one(unit, "Service", "CPUWeight")
    if nice != 0 and weight is None:
        problems.append("no CPUWeight= (with the cgroup cpu controller on, Nice= ranks only within the unit)")
    if weight is not None and int(weight) != round(100 * KERNEL_WEIGHT[nice] / 1024):
        problems.append(f"CPUWeight={weight}, nice {nice} weighs {round(100 * KERNEL_WEIGHT[nice] / 1024)}")
    if exec_argv(unit)[1] != entry["cmd"][0]:
        problems.append(f"runs {exec_argv(unit)[1]}, the profile's {process} runs {entry['cmd'][0]}")
    return problems


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify(tmp_path: Path) -> None:
    archer = Path(sys.executable).parent / "archer"
    assert archer.is_file(), f"{archer}: the venv's archer entry point"
    for path in UNITS.iterdir():
        (tmp_path / path.name).write_text(path.read_text().replace(ARCHER, str(archer)))
    units = sorted(str(p) for p in tmp_path.iterdir())
    assert len(units) == len(ROBOT | DESKTOP) + 2
    done = subprocess.run(["systemd-analyze", "verify", "--man=no", *units], capture_output=True, text=True)
    assert done.returncode == 0 and done.stderr == "" and done.stdout == "", done.stderr + done.stdout


@pytest.mark.parametrize("name", services())
def test_each_service_runs_a_real_archer_command(name: str) -> None:
    unit = load(name)
    assert one(unit, "Unit", "Description"), "no Description"
    argv = exec_argv(unit)
    assert argv[0] == ARCHER
    require_command(argv[1])
    assert argv[1] in cli.COMMAND_MODULES
    args = cli.build_parser().parse_args(argv[1:])  # exits (SystemExit) on an unknown option
    if argv[1] == "lowlevel":
        assert args.zenoh_config == "/etc/archer/zenoh/zenoh.json5"
    else:
        assert ZENOH_ROLE[argv[1]] in certs.ROLES
        assert args.zenoh_config == f"/etc/archer/zenoh/{ZENOH_ROLE[argv[1]]}.json5"
    assert one(unit, "Service", "User") == "archer" and one(unit, "Install", "WantedBy")


@pytest.mark.parametrize("name", services())
def test_priorities_and_placement_are_the_profiles(name: str) -> None:
    unit = load(name)
    require_command(exec_argv(unit)[1])
    profile_name = one(unit, "Unit", "X-Archer-Profile")
    profile = tomllib.loads((PROFILES / f"{profile_name}.toml").read_text())
    assert profile_mismatches(unit, profile) == []


def test_a_profile_changed_without_its_unit_is_caught() -> None:
    unit = load("archer-lowlevel.service")
    profile = tomllib.loads((PROFILES / "hil.toml").read_text())
    assert profile_mismatches(unit, profile) == []
    profile["processes"]["lowlevel"]["nice"] = -15
    profile["processes"]["lowlevel"]["cpus"] = [2]
    problems = profile_mismatches(unit, profile)
    assert len(problems) == 3 and "Nice=-10" in problems[0] and "CPUAffinity" in problems[1]
    assert "CPUWeight" in problems[2]


def test_restart_and_hardening_are_safe() -> None:
    lowlevel = load("archer-lowlevel.service")
    assert one(lowlevel, "Service", "Restart") == "no"
    argv = exec_argv(lowlevel)
    assert "--autostart" not in argv and "--auto-resume" not in argv
    args = cli.build_parser().parse_args(argv[1:])
    assert not args.autostart and not args.auto_resume and args.backend == "canopen" and args.limits == "hardware"
    recorder = load("archer-recorder.service")
    assert one(recorder, "Service", "Restart") == "always"
    sessions = cli.build_parser().parse_args(exec_argv(recorder)[1:]).sessions_dir
    assert recorder["Service"]["ReadWritePaths"] == [sessions]
    for name in services():
        unit = load(name)["Service"]
        assert unit["NoNewPrivileges"] == ["yes"] and unit["ProtectSystem"] == ["strict"], name
        assert unit["PrivateTmp"] == ["yes"] and unit["ProtectHome"] == ["yes"], name
        assert name == "archer-recorder.service" or "ReadWritePaths" not in unit, name
        assert unit.get("Restart") in (["no"], ["on-failure"], ["always"]), name
    dashboard = load("archer-dashboard.service")["Service"]
    assert dashboard["EnvironmentFile"] == ["/etc/archer/operator.env"]
    assert not any("TOKEN" in e for e in dashboard["Environment"])  # the token lives in the root-only file


def test_targets_want_what_is_installed_into_them() -> None:
    for target, members in (("archer-robot.target", ROBOT), ("archer-desktop.target", DESKTOP)):
        wants_line = one(load(target), "Unit", "Wants")
        assert wants_line, target
        wants = set(wants_line.split())
        assert wants == members, target
        for name in members:
            unit = load(name)
            assert one(unit, "Install", "WantedBy") == target and one(unit, "Unit", "PartOf") == target
    assert set(services()) == ROBOT | DESKTOP
