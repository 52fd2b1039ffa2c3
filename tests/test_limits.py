"""One place decides the limits: the profile (issue 16, items 1 and 6).

Every profile's command lines are built as ``archer up`` builds them and parsed by the real
subcommand parsers; the limits each process then runs with are asserted. The refusals (a process
naming its own limits, a lowlevel rate that is not its cycle's, sim limits on the canopen backend,
limits above the drives' rating, the hardware profile without an operator credential) are checked
with their messages. The drives themselves: tests/test_hardware_limits.py.
"""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from core.params import Robot, load_robot
from deploy.cli import main
from deploy.commands import hil as hil_command
from deploy.commands import lowlevel as lowlevel_command
from deploy.commands import service as service_command
from deploy.commands import up
from deploy.errors import DeployError
from deploy.procman import ProcessSpec
from deploy.stack_limits import LIMITS_COMMANDS, check_operator_credential, stack_banner, subcommand_parsers
from lowlevel.canopen_config import load_canopen_config
from lowlevel.drive_limits import check_limits_profile, check_torque_rating, max_torque_permille
from lowlevel.errors import LowlevelError

#: The limits each shipped profile runs (docs/deployment.md, "Limits").
EXPECTED = {"sim": "sim", "hil": "hardware", "hardware": "hardware"}
TOKEN = "a-test-operator-token-of-enough-length"


def _specs(name: str, tmp_path: Path, overrides: tuple[str, ...] = ()) -> list[tuple[ProcessSpec, tuple[str, ...]]]:
    profile = up.load_profile(up.profile_file(name))
    return list(
        up.build_specs(
            profile,
            profile_name=name,
            zenoh_config=tmp_path / "zenoh.json5",
            robot="archer",
            sessions_dir=tmp_path / "sessions",
            autostart=profile.autostart,
            overrides=overrides,
        )
    )


def _commands(name: str, tmp_path: Path, overrides: tuple[str, ...] = ()) -> list[tuple[str, tuple[str, ...]]]:
    return [(spec.name, command) for spec, command in _specs(name, tmp_path, overrides)]


def limits_of(command: tuple[str, ...]) -> str | None:
    """The limits profile the ``archer`` process of ``command`` runs (as its own ``run`` resolves it)."""
    args = subcommand_parsers()[command[0]].parse_args(list(command[1:]))
    if command[0] == "lowlevel":
        return lowlevel_command.resolve_limits(args)
    if command[0] == "hil":
        return hil_command.hil_config(args).limits
    if command[0] in ("service", "dashboard"):
        return args.limits
    assert not hasattr(args, "limits"), command  # a process that takes limits is in the table above
    return None


@pytest.mark.parametrize("name", up.PROFILES)
def test_every_process_of_a_profile_runs_the_profiles_limits(name: str, tmp_path: Path) -> None:
    specs = _specs(name, tmp_path)
    got = {spec.name: limits_of(command) for spec, command in specs if command}
    takes = {spec.name for spec, command in specs if command and command[0] in LIMITS_COMMANDS}
    assert {"service", "lowlevel", "dashboard"} <= takes and ("hil" in takes) == (name == "hil")
    assert {n: got[n] for n in takes} == dict.fromkeys(takes, EXPECTED[name])
    assert got["recorder"] is None  # records what the others publish: takes no limits
    assert up.load_profile(up.profile_file(name)).limits == EXPECTED[name]


def test_every_stack_command_takes_limits() -> None:
    parsers = subcommand_parsers()
    for command in LIMITS_COMMANDS:
        assert any("--limits" in a.option_strings for a in parsers[command]._actions), command


@pytest.mark.parametrize(
    ("text", "overrides", "message"),
    [
        (
            'autostart = false\nlimits = "hardware"\n[processes.lowlevel]\ncmd = ["lowlevel", "--limits", "sim"]\n',
            (),
            r"process lowlevel: '--limits' sets the limits of one process; the profile's top-level `limits`",
        ),
        (
            'autostart = false\nlimits = "hardware"\n[processes.hil]\ncmd = ["hil"]\nset = [\'hil.limits="sim"\']\n',
            (),
            r"process hil: 'hil.limits=\"sim\"' sets the limits of one process",
        ),
        (
            'autostart = false\nlimits = "hardware"\n[processes.dashboard]\ncmd = ["dashboard"]\n',
            ('dashboard.limits="sim"',),
            r"process dashboard: 'limits=\"sim\"' sets the limits",
        ),
        (
            'autostart = false\n[processes.service]\ncmd = ["service"]\n',
            (),
            r"process service \(`archer service`\) takes --limits but the profile names none: add `limits = ",
        ),
    ],
)
def test_limits_set_anywhere_but_the_profile_are_refused(
    tmp_path: Path, text: str, overrides: tuple[str, ...], message: str
) -> None:
    path = tmp_path / "p.toml"
    path.write_text(text)
    profile = up.load_profile(path)
    with pytest.raises(DeployError, match=message):
        up.build_specs(
            profile,
            profile_name="p",
            zenoh_config=tmp_path / "z.json5",
            robot="archer",
            sessions_dir=tmp_path,
            autostart=False,
            overrides=overrides,
        )


def test_profile_limits_must_be_a_limits_profile(tmp_path: Path) -> None:
    path = tmp_path / "p.toml"
    path.write_text('autostart = false\nlimits = "lab"\n[processes.a]\ncmd = ["x"]\n')
    with pytest.raises(Exception, match=r"limits 'lab' must be one of \['sim', 'hardware'\]"):
        up.load_profile(path)


def test_banner_gives_the_limits_and_the_rate_each_loop_runs(tmp_path: Path) -> None:
    banner = {}
    for name in up.PROFILES:
        banner[name] = "\n".join(stack_banner(EXPECTED[name], _commands(name, tmp_path)))
    for name in ("hil", "hardware"):
        assert (
            "limits hardware: wheel torque 1.5 N·m, wheel speed 600 rad/s, spring 6213 N/m, foot force 480 N"
            in (banner[name])
        )
        assert "lowlevel: loop at 500 Hz on the canopen cycle (SYNC at 500 Hz), state at 250 Hz" in banner[name]
        assert "service: MPC at 100 Hz" in banner[name]
    assert "limits sim: wheel torque 15 N·m, wheel speed 2500 rad/s, spring 11732 N/m" in banner["sim"]
    assert "lowlevel: loop at 1000 Hz on the twin backend, state at 200 Hz" in banner["sim"]
    faster = _commands("hardware", tmp_path, overrides=("service.rate_hz=50",))
    assert "service: MPC at 50 Hz" in "\n".join(stack_banner("hardware", faster))


def test_a_lowlevel_rate_that_is_not_the_canopen_cycle_is_refused_before_start(tmp_path: Path) -> None:
    commands = _commands("hardware", tmp_path, overrides=("lowlevel.lowlevel.rate_hz=1000",))
    with pytest.raises(DeployError, match=r"lowlevel.rate_hz is 1000 Hz but the canopen backend cycles at 500 Hz"):
        stack_banner("hardware", commands)


# --------------------------------------------------------------------------- the lone commands


def test_lone_lowlevel_takes_its_backends_limits_and_service_needs_them_named() -> None:
    parsers = subcommand_parsers()
    assert lowlevel_command.resolve_limits(parsers["lowlevel"].parse_args(["--backend", "canopen"])) == "hardware"
    assert lowlevel_command.resolve_limits(parsers["lowlevel"].parse_args([])) == "sim"
    explicit = parsers["lowlevel"].parse_args(["--backend", "canopen", "--limits", "sim"])
    assert lowlevel_command.resolve_limits(explicit) == "sim"
    with pytest.raises(DeployError, match=r"give --limits sim\|hardware: the MPC must plan with the limits"):
        service_command.run(parsers["service"].parse_args([]))


def test_canopen_lowlevel_with_sim_limits_refuses_without_the_opt_in(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["lowlevel", "--backend", "canopen", "--limits", "sim", "--duration", "1"])
    err = capsys.readouterr().err
    assert code == 2
    assert "refusing to drive real motors with the 'sim' limits profile (wheel torque 15 N·m" in err
    assert "--limits hardware" in err and "--allow-sim-limits" in err


def test_sim_limits_opt_in_is_a_warning(robot: Robot, caplog: pytest.LogCaptureFixture) -> None:
    with pytest.raises(LowlevelError, match="--allow-sim-limits"):
        check_limits_profile(robot, allow_sim_limits=False)
    with caplog.at_level(logging.WARNING, logger="archer.lowlevel.canopen"):
        check_limits_profile(robot, allow_sim_limits=True)
    assert "NOT the robot's hardware limits" in caplog.text
    check_limits_profile(load_robot("hardware"), allow_sim_limits=False)


# --------------------------------------------------------------------------- the drives' rating


def test_hardware_limits_fit_every_drive_and_sim_limits_do_not(robot: Robot, robot_hw: Robot) -> None:
    config = load_canopen_config()
    assert config.peak_torque_ratio == 2.0
    for entry in config.drives:
        check_torque_rating(robot_hw, entry, entry.rated_torque_mnm, config.peak_torque_ratio, allow_sim_limits=False)
    wheel = next(d for d in config.drives if d.kind == "wheel")
    foot = next(d for d in config.drives if d.kind == "foot")
    assert max_torque_permille(robot_hw, wheel, 996) == 1506 and max_torque_permille(robot_hw, foot, 6000) == 1000
    with pytest.raises(
        LowlevelError,
        match=r"drive node 1 \(wheel 0\): the limits ask wheel torque 15 N·m \(sim limits.*rated torque 0x6076 "
        r"996 mN·m × canopen.peak_torque_ratio 2 = 1.992 N·m. Fix: lower \[limits.sim\] wheel_torque_max",
    ):
        check_torque_rating(robot, wheel, 996, 2.0, allow_sim_limits=False)
    check_torque_rating(robot, wheel, 996, 2.0, allow_sim_limits=True)  # the opted-in rehearsal: a warning
    with pytest.raises(LowlevelError, match=r"drive node 1 \(wheel 0\).*1.5 N·m.*996 mN·m × .*1.2 = 1.195 N·m"):
        check_torque_rating(robot_hw, wheel, 996, 1.2, allow_sim_limits=False)
    strong_foot = load_robot("hardware", overrides=("foot.motor_torque_max=13.0",))
    with pytest.raises(
        LowlevelError, match=r"drive node 4 \(foot\): the limits ask foot force 1040 N \(13 N·m at the motor"
    ):
        check_torque_rating(strong_foot, foot, 6000, 2.0, allow_sim_limits=True)  # hardware: no opt-in applies


def test_peak_torque_ratio_is_range_checked() -> None:
    with pytest.raises(Exception, match=r"peak_torque_ratio"):
        load_canopen_config(overrides=["canopen.peak_torque_ratio=0.5"])


# --------------------------------------------------------------------------- the operator credential


def test_hardware_profile_refuses_to_start_without_an_operator_credential(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    for name in ("sim", "hil"):
        assert not up.load_profile(up.profile_file(name)).require_operator
    config_dir = tmp_path / "configs"  # the shipped hardware profile and a dashboard.toml without a token
    (config_dir / "profiles").mkdir(parents=True)
    for shipped in up.profile_file("hardware").parents[1].glob("*.toml"):  # robot.toml, service.toml, ...
        (config_dir / shipped.name).write_text(shipped.read_text())
    (config_dir / "profiles" / "hardware.toml").write_text(up.profile_file("hardware").read_text())
    (config_dir / "dashboard.toml").write_text('operator_token = ""\n')
    monkeypatch.setenv("ARCHER_CONFIG_DIR", str(config_dir))
    monkeypatch.delenv("ARCHER_OPERATOR_TOKEN", raising=False)
    zenoh = tmp_path / "zenoh.json5"
    zenoh.write_text("{}")
    code = main(["up", "--profile", "hardware", "--no-dashboard", "--zenoh-config", str(zenoh)])
    captured = capsys.readouterr()
    assert code == 2
    assert "profile 'hardware' needs an operator credential: without one nobody can arm the robot" in captured.err
    assert "export ARCHER_OPERATOR_TOKEN=" in captured.err and "nothing was started" in captured.err
    assert captured.out == ""  # no banner, no process line: nothing started
    monkeypatch.setenv("ARCHER_OPERATOR_TOKEN", TOKEN)
    check_operator_credential("hardware")
    (config_dir / "dashboard.toml").write_text(f'operator_token = "{TOKEN}"\n')
    monkeypatch.delenv("ARCHER_OPERATOR_TOKEN")
    check_operator_credential("hardware")
