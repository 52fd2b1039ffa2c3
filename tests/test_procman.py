"""The process supervisor and ``archer up``, with real child processes (``sys.executable -c ...``).

Stops are triggered by readiness (every child printed "ready" after installing
its signal handlers) rather than by the clock wherever the test depends on the
children's handlers, so a slow machine changes durations, never outcomes.
"""

from __future__ import annotations

import dataclasses
import io
import os
import re
import signal
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import pytest

from core.errors import ConfigError
from core.topics import DEFAULT_DASHBOARD_URL
from deploy.child_process import autogroup_nice
from deploy.cli import main
from deploy.commands import up
from deploy.errors import DeployError
from deploy.procman import ProcessManager, ProcessSpec, ReadyProbe, RunSummary, StopPolicy

FAST_STOP = StopPolicy(grace=5.0, term_timeout=5.0, kill_timeout=5.0)

#: A child that exits 0 on SIGINT, says "ready" once its handler is installed, and "bye" when stopped.
POLITE = """
import signal, sys, time
def bye(*_):
    print("bye", flush=True)
    sys.exit(0)
signal.signal(signal.SIGINT, bye)
print("ready", flush=True)
while True:
    time.sleep(0.02)
"""


def py(code: str) -> tuple[str, ...]:
    return (sys.executable, "-c", textwrap.dedent(code))


def ready(name: str, code: str = POLITE, *, optional: bool = False) -> ProcessSpec:
    return ProcessSpec(name, py(code), optional=optional, ready=ReadyProbe(pattern=r"^ready$"))


def run_until_ready(
    specs: Sequence[ProcessSpec], *, stop: StopPolicy = FAST_STOP, wait_for: Sequence[str] | None = None
) -> tuple[RunSummary, str]:
    """Run ``specs``; request a stop once every child in ``wait_for`` (default: those with a probe) is ready."""
    out = io.StringIO()
    pending = set(wait_for if wait_for is not None else [s.name for s in specs if s.ready is not None])
    manager: ProcessManager

    def on_ready(name: str, detail: str) -> None:
        pending.discard(name)
        if not pending:
            manager.request_stop("test: all ready")

    manager = ProcessManager(specs, out=out, color=False, stop=stop, on_ready=on_ready)
    summary = manager.run()
    return summary, out.getvalue()


def lines_of(output: str, name: str) -> list[str]:
    prefix = re.compile(rf"^\[{re.escape(name)}\] +")
    return [prefix.sub("", line) for line in output.splitlines() if prefix.match(line)]


# --------------------------------------------------------------------------- ProcessManager


def test_output_prefixed_aligned_and_stderr_included() -> None:
    specs = [
        ProcessSpec("a", py("import sys; print('one'); print('two', file=sys.stderr)"), optional=True),
        ProcessSpec("longname", py("print('three')"), optional=True),
    ]
    out = io.StringIO()
    summary = ProcessManager(specs, out=out, color=False, stop=FAST_STOP).run()
    output = out.getvalue()
    assert lines_of(output, "a") == ["one", "two"]
    assert lines_of(output, "longname") == ["three"]
    # every prefix, the supervisor's own included, is padded to the longest name: the text starts in one column
    assert "[a]        one" in output.splitlines()
    assert "[longname] three" in output.splitlines()
    assert all(line[:10].rstrip().endswith("]") and line[10] == " " for line in output.splitlines())
    assert summary.child("a").returncode == 0
    assert (summary.exit_code, summary.reason) == (0, "every process exited")


def test_required_child_exiting_even_with_zero_is_a_failure() -> None:
    """Required processes are meant to run until stopped: any exit of one ends the run non-zero."""
    out = io.StringIO()
    summary = ProcessManager([ProcessSpec("a", py("pass"))], out=out, color=False, stop=FAST_STOP).run()
    assert (summary.exit_code, summary.reason) == (1, "required process a ended (exit code 0)")


def test_colored_prefix_when_forced() -> None:
    out = io.StringIO()
    ProcessManager([ProcessSpec("a", py("print('x')"), optional=True)], out=out, color=True, stop=FAST_STOP).run()
    assert "\x1b[" in out.getvalue()
    plain = io.StringIO()
    ProcessManager([ProcessSpec("a", py("print('x')"), optional=True)], out=plain, color=False, stop=FAST_STOP).run()
    assert "\x1b[" not in plain.getvalue()


def test_clean_stop_at_duration() -> None:
    out = io.StringIO()
    summary = ProcessManager([ready("a"), ready("b")], out=out, color=False, stop=FAST_STOP).run(duration=0.5)
    assert summary.exit_code == 0
    assert summary.reason == "duration 0.5 s reached"
    for name in ("a", "b"):
        child = summary.child(name)
        assert child.ended == "SIGINT"
        assert child.returncode is not None


def test_requested_stop_is_graceful_and_output_is_drained() -> None:
    summary, output = run_until_ready([ready("a"), ready("b")])
    assert summary.exit_code == 0
    assert summary.reason == "test: all ready"
    for name in ("a", "b"):
        assert summary.child(name).ended == "SIGINT"
        assert summary.child(name).returncode == 0
        assert lines_of(output, name) == ["ready", "bye"]
    assert "process" in summary.format() and "exit code 0" in summary.format()


def test_required_child_dying_stops_the_others_nonzero() -> None:
    dying = ProcessSpec("dying", py("import sys, time; time.sleep(0.2); print('boom'); sys.exit(3)"))
    summary, output = run_until_ready([ready("steady"), dying], wait_for=["never"])
    assert summary.exit_code == 1
    assert summary.reason == "required process dying ended (exit code 3)"
    assert summary.child("dying").ended == "exited"
    assert summary.child("dying").returncode == 3
    assert summary.child("dying").last_lines == ("boom",)
    assert summary.child("steady").ended == "SIGINT"
    report = lines_of(output, "archer")
    assert "required process dying ended (exit code 3) after" in " ".join(report)
    assert "| boom" in report
    assert report.index("last output of dying:") < report.index("stopping: required process dying ended (exit code 3)")


def test_optional_child_dying_is_a_warning(tmp_path: Path) -> None:
    pid_file = tmp_path / "recorder.pid"
    flaky = ProcessSpec(
        "recorder",
        py(f"import os, sys; open({str(pid_file)!r}, 'w').write(str(os.getpid())); print('disk full'); sys.exit(4)"),
        optional=True,
    )
    # the steady child says "ready" only once the optional one has exited (a zombie until the supervisor reaps it),
    # so the exit is seen before the stop the readiness triggers
    waits_for_exit = f"""
    import os, signal, sys, time
    signal.signal(signal.SIGINT, lambda *_: sys.exit(0))
    path = {str(pid_file)!r}
    while not (os.path.exists(path) and open(path).read()):
        time.sleep(0.02)
    stat = "/proc/" + open(path).read() + "/stat"
    while os.path.exists(stat) and open(stat).read().split(") ", 1)[1][0] != "Z":
        time.sleep(0.02)
    print("ready", flush=True)
    while True:
        time.sleep(0.02)
    """
    summary, output = run_until_ready([flaky, ready("steady", waits_for_exit)])
    assert summary.exit_code == 0
    assert summary.reason == "test: all ready"
    assert summary.child("recorder").returncode == 4
    assert summary.child("recorder").ended == "exited"
    assert summary.child("steady").ended == "SIGINT"
    report = lines_of(output, "archer")
    assert any(line.startswith("warning: optional process recorder ended (exit code 4)") for line in report)
    assert "| disk full" in report


def test_child_ignoring_sigint_is_escalated_to_sigterm_then_sigkill() -> None:
    ignores_int = """
    import signal, time
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    print("ready", flush=True)
    while True:
        time.sleep(0.02)
    """
    ignores_both = """
    import signal, time
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    print("ready", flush=True)
    while True:
        time.sleep(0.02)
    """
    stop = StopPolicy(grace=0.3, term_timeout=0.3, kill_timeout=5.0)
    summary, output = run_until_ready(
        [ready("polite"), ready("stubborn", ignores_int), ready("mule", ignores_both)], stop=stop
    )
    assert summary.exit_code == 0
    assert (summary.child("polite").ended, summary.child("polite").returncode) == ("SIGINT", 0)
    assert (summary.child("stubborn").ended, summary.child("stubborn").returncode) == ("SIGTERM", -signal.SIGTERM)
    assert (summary.child("mule").ended, summary.child("mule").returncode) == ("SIGKILL", -signal.SIGKILL)
    report = lines_of(output, "archer")
    assert "stubborn, mule still running: sending SIGTERM" in report
    assert "mule still running: sending SIGKILL" in report
    assert report.index("stubborn, mule still running: sending SIGTERM") < report.index(
        "mule still running: sending SIGKILL"
    )


def test_no_grandchild_outlives_its_child() -> None:
    parent = f"""
    import signal, subprocess, sys, time
    grandchild = subprocess.Popen([{sys.executable!r}, "-c",
        "import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); time.sleep(600)"])
    def bye(*_):
        sys.exit(0)
    signal.signal(signal.SIGINT, bye)
    print(grandchild.pid, flush=True)
    print("ready", flush=True)
    while True:
        time.sleep(0.02)
    """
    summary, output = run_until_ready([ready("parent", parent)])
    grandchild = int(lines_of(output, "parent")[0])
    assert summary.child("parent").returncode == 0
    assert _gone(grandchild)


def test_start_failure_stops_the_started_children() -> None:
    missing = ProcessSpec("ghost", ("/nonexistent/program",))
    out = io.StringIO()
    summary = ProcessManager([ready("a"), missing], out=out, color=False, stop=FAST_STOP).run()
    assert summary.exit_code == 1
    assert summary.reason.startswith("could not start ghost:")
    assert summary.child("ghost").ended == "not started"
    assert summary.child("a").ended == "SIGINT"


def test_spec_and_manager_validation() -> None:
    with pytest.raises(DeployError, match="process name"):
        ProcessSpec("bad name", ("true",))
    with pytest.raises(DeployError, match="empty command line"):
        ProcessSpec("x", ())
    with pytest.raises(DeployError, match="duplicate process names: a"):
        ProcessManager([ProcessSpec("a", ("true",)), ProcessSpec("a", ("true",))])
    with pytest.raises(DeployError, match="reserved"):
        ProcessManager([ProcessSpec("archer", ("true",))])
    with pytest.raises(DeployError, match="grace"):
        StopPolicy(grace=0.0)
    manager = ProcessManager([ProcessSpec("a", py("pass"), optional=True)], out=io.StringIO())
    with pytest.raises(DeployError, match="duration"):
        manager.run(duration=-1.0)
    with pytest.raises(DeployError, match=r"nice 20 outside -20\.\.19"):
        ProcessSpec("x", ("true",), nice=20)


def test_stop_last_children_get_their_sigint_once_the_others_have_exited(tmp_path: Path) -> None:
    """The HIL bus is marked ``stop_last``: the lowlevel still disables the drives on it while it stops."""
    marker = tmp_path / "bus-stopping"
    bus = f"""
import pathlib, signal, sys, time
def bye(*_):
    pathlib.Path({str(marker)!r}).write_text("x")
    print("bye", flush=True)
    sys.exit(0)
signal.signal(signal.SIGINT, bye)
print("ready", flush=True)
while True:
    time.sleep(0.02)
"""
    user = f"""
import pathlib, signal, sys, time
def bye(*_):
    time.sleep(0.3)  # shutting down, still using the bus
    print("bus gone" if pathlib.Path({str(marker)!r}).exists() else "bus still up", flush=True)
    sys.exit(0)
signal.signal(signal.SIGINT, bye)
print("ready", flush=True)
while True:
    time.sleep(0.02)
"""
    specs = [dataclasses.replace(ready("bus", bus), stop_last=True), ready("user", user), ready("other")]
    summary, output = run_until_ready(specs)
    assert summary.exit_code == 0
    assert lines_of(output, "user")[-1] == "bus still up"
    assert lines_of(output, "bus")[-1] == "bye"
    assert {c.name: c.ended for c in summary.children} == {"bus": "SIGINT", "user": "SIGINT", "other": "SIGINT"}


#: A child that reports its session's autogroup nice (``/proc/self/autogroup``) once it is set.
AUTOGROUP = """
import re, time
for _ in range(500):
    nice = int(re.search(r"nice\\s+(-?\\d+)", open("/proc/self/autogroup").read()).group(1))
    if nice:
        break
    time.sleep(0.01)
print("autogroup nice", nice, flush=True)
"""


@pytest.mark.skipif(autogroup_nice(os.getpid()) is None, reason="no autogroup scheduling here")
def test_nice_is_given_to_the_childs_session_autogroup() -> None:
    """Each child leads its own session, so its autogroup is its own: the nice lands there, where
    it ranks the child against the other sessions (a process's own nice would not)."""
    out = io.StringIO()
    spec = ProcessSpec("niced", py(AUTOGROUP), optional=True, nice=7)
    summary = ProcessManager([spec], out=out, color=False, stop=FAST_STOP).run()
    assert summary.reason == "every process exited"
    assert "autogroup nice 7" in lines_of(out.getvalue(), "niced")


@pytest.mark.timeout(60)
def test_sigint_to_the_supervisor_stops_children_gracefully(tmp_path: Path) -> None:
    """A real `archer up` process: Ctrl-C (SIGINT to the supervisor only) stops both children with SIGINT."""
    profile = _write_profile(
        tmp_path,
        f"""
        autostart = false
        [processes.one]
        argv = ["${{python}}", "-c", {_toml_str(POLITE)}]
        [processes.two]
        argv = ["${{python}}", "-c", {_toml_str(POLITE)}]
        """,
    )
    proc = _start_up(profile, tmp_path)
    try:
        ready_ones: set[str] = set()

        def both_ready(line: str) -> bool:
            if line.endswith(" ready"):
                ready_ones.add(line.split("]", 1)[0])
            return ready_ones == {"[one", "[two"}

        seen = _read_until(proc, both_ready)
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=30)
    finally:
        _kill(proc)
    output = "\n".join(seen) + "\n" + rest
    assert proc.returncode == 0, output
    assert "[archer] stopping: SIGINT received" in output
    assert lines_of(output, "one")[-1] == "bye"
    assert lines_of(output, "two")[-1] == "bye"
    assert re.search(r"^one +exit code 0 +[0-9.]+s +SIGINT$", output, re.MULTILINE), output


@pytest.mark.timeout(60)
def test_second_sigint_skips_the_grace_period(tmp_path: Path) -> None:
    """A child ignoring SIGINT with a long grace period: the second Ctrl-C escalates to SIGTERM at once."""
    ignores_int = "import signal, time\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\nprint('ready', flush=True)\n"
    ignores_int += "while True:\n    time.sleep(0.02)\n"
    profile = _write_profile(
        tmp_path,
        f"""
        autostart = false
        [stop]
        grace = 600.0
        [processes.stubborn]
        argv = ["${{python}}", "-c", {_toml_str(ignores_int)}]
        """,
    )
    proc = _start_up(profile, tmp_path)
    try:
        seen = _read_until(proc, lambda line: line.endswith(" ready"))
        proc.send_signal(signal.SIGINT)
        seen += _read_until(proc, lambda line: re.match(r"^\[archer\] +stopping: SIGINT received", line) is not None)
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=30)
    finally:
        _kill(proc)
    output = "\n".join(seen) + "\n" + rest
    assert proc.returncode == 0, output
    assert re.search(r"^\[archer\] +stubborn still running: sending SIGTERM$", output, re.MULTILINE), output
    assert re.search(r"^stubborn +killed by SIGTERM +[0-9.]+s +SIGTERM$", output, re.MULTILINE), output


# --------------------------------------------------------------------------- archer up: profiles


@pytest.mark.parametrize("name", up.PROFILES)
def test_shipped_profiles_validate(name: str) -> None:
    profile = up.load_profile(up.profile_file(name))
    assert {"service", "lowlevel", "dashboard", "recorder"} <= set(profile.processes)
    assert profile.processes["recorder"].optional
    assert profile.autostart == (name != "hardware")
    if name == "hil":
        assert "hil" in profile.processes


def test_hardware_never_gets_autostart_arguments(tmp_path: Path) -> None:
    for name, expect in (("sim", True), ("hil", True), ("hardware", False)):
        profile = up.load_profile(up.profile_file(name))
        specs = _specs(profile, tmp_path, autostart=profile.autostart)
        lowlevel = dict((s.name, c) for s, c in specs)["lowlevel"]
        assert ("--autostart" in lowlevel) == expect
    sim = up.load_profile(up.profile_file("sim"))
    no_auto = dict((s.name, c) for s, c in _specs(sim, tmp_path, autostart=False))["lowlevel"]
    assert "--autostart" not in no_auto


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("autostart = true\n[processes.a]\ncmd = ['x']\ncolour = 1\n", r"Object contains unknown field `colour`"),
        ("autostart = true\nextra = 1\n[processes.a]\ncmd = ['x']\n", r"unknown field `extra`"),
        ("[processes.a]\ncmd = ['x']\n", r"missing required field `autostart`"),
        ("autostart = true\n[processes.a]\ncmd = ['x']\nargv = ['y']\n", r"exactly one of `cmd`"),
        ("autostart = true\n[processes.a]\noptional = true\n", r"exactly one of `cmd`"),
        ("autostart = 'yes'\n[processes.a]\ncmd = ['x']\n", r"Expected `bool`"),
        ("autostart = true\n[processes.Bad]\ncmd = ['x']\n", r"matching regex .* at `key` in `\$.processes`"),
        ("autostart = true\n[stop]\ngrace = 0.0\n[processes.a]\ncmd = ['x']\n", r"grace"),
        ("autostart = true\nprocesses = {}\n", r"at least one"),
    ],
)
def test_profile_validation_errors(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message) as info:
        up.load_profile(path)
    assert str(path) in str(info.value)


def test_unknown_profile_names_the_available_ones() -> None:
    with pytest.raises(DeployError, match=r"profile 'nope'.*hardware, hil, sim"):
        up.profile_file("nope")


def test_missing_subcommand_fails_fast_naming_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    profile = _write_profile(
        tmp_path,
        """
        autostart = true
        [processes.first]
        argv = ["${python}", "-c", "print('must not start')"]
        [processes.ghost]
        cmd = ["no-such-command", "--flag"]
        """,
    )
    code = main(["up", "--profile", str(profile), "--zenoh-config", str(_zenoh(tmp_path))])
    err = capsys.readouterr()
    assert code == 2
    assert "`archer no-such-command` (process ghost): not available in this build" in err.err
    assert "leave out with" not in err.err
    assert "registered commands:" in err.err and "up" in err.err
    assert "must not start" not in err.out


def test_rejected_arguments_fail_fast(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # `archer model` exists but takes no --zenoh-config / --robot: never launched with arguments it rejects
    profile = _write_profile(tmp_path, 'autostart = false\n[processes.model]\ncmd = ["model", "urdf"]\n')
    code = main(["up", "--profile", str(profile), "--zenoh-config", str(_zenoh(tmp_path))])
    err = capsys.readouterr().err
    assert code == 2
    assert "process model: `archer model urdf --zenoh-config" in err
    assert "unrecognized arguments" in err


def test_overrides_route_to_processes_and_placeholders_expand(tmp_path: Path) -> None:
    profile = up.load_profile(up.profile_file("sim"))
    specs = dict(
        (s.name, c)
        for s, c in _specs(profile, tmp_path, overrides=("lowlevel.lowlevel.rate_hz=500",), without=("dashboard",))
    )
    assert "dashboard" not in specs
    lowlevel = specs["lowlevel"]
    assert lowlevel[:3] == ("lowlevel", "--backend", "twin")
    assert lowlevel[lowlevel.index("--set") + 1] == "lowlevel.rate_hz=500"
    assert lowlevel[lowlevel.index("--robot") + 1] == "archer"
    assert "--set" not in specs["service"]
    recorder = specs["recorder"]
    assert recorder[recorder.index("--sessions-dir") + 1] == str(tmp_path / "sessions")
    with pytest.raises(DeployError, match="PROCESS one of service, lowlevel, dashboard, recorder"):
        _specs(profile, tmp_path, overrides=("nosuch.key=1",))
    bad = up.Profile(processes={"a": up.ProcessEntry(cmd=("x", "${nope}"))}, autostart=False)
    with pytest.raises(DeployError, match=r"bad placeholder 'nope'"):
        _specs(bad, tmp_path)


def test_up_runs_and_stops_at_duration(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # the configured dashboard port is one this test holds, so both readiness probes (the URL printed by the
    # dashboard, the port accepting connections) report the same URL whichever fires first
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    config_dir = tmp_path / "configs"
    config_dir.mkdir()
    (config_dir / "dashboard.toml").write_text(f'host = "127.0.0.1"\nport = {port}\n')
    monkeypatch.setenv("ARCHER_CONFIG_DIR", str(config_dir))
    dashboard = (
        f'import os\nprint("serving at http://127.0.0.1:{port}/", flush=True)\n'
        'print("zenoh", os.environ["ARCHER_ZENOH_CONFIG"], flush=True)\n' + textwrap.dedent(POLITE)
    )
    profile = _write_profile(
        tmp_path,
        f"""
        autostart = true
        [stop]
        grace = 5.0
        [processes.worker]
        argv = ["${{python}}", "-c", {_toml_str(POLITE)}]
        [processes.dashboard]
        argv = ["${{python}}", "-c", {_toml_str(dashboard)}]
        [processes.recorder]
        argv = ["${{python}}", "-c", "import sys; sys.exit(5)"]
        optional = true
        """,
    )
    zenoh = _zenoh(tmp_path)
    code = main(["up", "--profile", str(profile), "--zenoh-config", str(zenoh), "--duration", "1.0"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert len(re.findall(rf"^\[archer\] +dashboard: http://127.0.0.1:{port}$", out, re.MULTILINE)) == 1, out
    assert f"zenoh {zenoh.resolve()}" in out
    assert "warning: optional process recorder ended (exit code 5)" in out
    assert re.search(r"^\[archer\] +duration 1 s reached$", out, re.MULTILINE), out
    assert re.search(r"^worker +exit code 0 +[0-9.]+s +SIGINT$", out, re.MULTILINE), out
    # --no-record leaves the recorder out
    code = main(["up", "--profile", str(profile), "--zenoh-config", str(zenoh), "--duration", "0.5", "--no-record"])
    out = capsys.readouterr().out
    assert code == 0
    assert "recorder" not in out
    listener.close()


def test_up_argument_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    profile = _write_profile(tmp_path, 'autostart = false\n[processes.a]\nargv = ["true"]\n')
    assert main(["up", "--profile", str(profile), "--zenoh-config", str(tmp_path / "missing.json5")]) == 2
    assert "missing.json5 (--zenoh-config) does not exist" in capsys.readouterr().err
    assert main(["up", "--profile", str(profile), "--zenoh-config", str(_zenoh(tmp_path)), "--robot", "Bad!"]) == 2
    assert "robot_id 'Bad!'" in capsys.readouterr().err
    assert main(["up", "--profile", str(profile), "--zenoh-config", str(_zenoh(tmp_path)), "--duration", "0"]) == 2
    assert "--duration must be > 0" in capsys.readouterr().err


def test_dashboard_url_default_and_configured(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ARCHER_CONFIG_DIR", str(tmp_path))
    assert up.dashboard_url() == DEFAULT_DASHBOARD_URL
    (tmp_path / "dashboard.toml").write_text('host = "127.0.0.1"\nport = 9001\n')
    assert up.dashboard_url() == "http://127.0.0.1:9001"
    assert up.dashboard_url(("dashboard", "--port", "8093")) == "http://127.0.0.1:8093"
    (tmp_path / "dashboard.toml").write_text('port = "x"\n')
    with pytest.raises(ConfigError, match="port an integer"):
        up.dashboard_url()


# --------------------------------------------------------------------------- helpers


def _specs(
    profile: up.Profile,
    tmp_path: Path,
    *,
    autostart: bool = False,
    overrides: Sequence[str] = (),
    without: Sequence[str] = (),
) -> list[tuple[ProcessSpec, tuple[str, ...]]]:
    return up.build_specs(
        profile,
        profile_name="test",
        zenoh_config=_zenoh(tmp_path),
        robot="archer",
        sessions_dir=tmp_path / "sessions",
        autostart=autostart,
        without=without,
        overrides=overrides,
    )


def _start_up(profile: Path, tmp_path: Path) -> subprocess.Popen[str]:
    """`archer up --profile PROFILE` as a real process (its stdout and stderr merged, no colors)."""
    return subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", "up", "--profile", str(profile), "--zenoh-config", str(_zenoh(tmp_path))],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "NO_COLOR": "1"},
    )


def _read_until(proc: subprocess.Popen[str], done: Callable[[str], bool]) -> list[str]:
    """Lines of ``proc``'s output up to and including the first for which ``done`` is true."""
    assert proc.stdout is not None
    seen: list[str] = []
    for raw in proc.stdout:
        line = raw.rstrip("\n")
        seen.append(line)
        if done(line):
            return seen
    raise AssertionError("output ended before the expected line:\n" + "\n".join(seen))


def _kill(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=10)


def _write_profile(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "profile.toml"
    path.write_text(textwrap.dedent(text))
    return path


def _zenoh(tmp_path: Path) -> Path:
    path = tmp_path / "zenoh.json5"
    if not path.exists():
        path.write_text('{ mode: "peer", scouting: { multicast: { enabled: false } } }\n')
    return path


def _toml_str(text: str) -> str:
    """``text`` as a TOML multi-line literal string."""
    assert "'''" not in text
    return "'''\n" + textwrap.dedent(text).lstrip("\n") + "'''"


def _gone(pid: int, timeout: float = 10.0) -> bool:
    """True once ``pid`` no longer exists (or is a zombie awaiting its new parent), within ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().split(") ", 1)[1].startswith("Z"):
                    return True
        except FileNotFoundError:
            return True
        time.sleep(0.05)
    return False
