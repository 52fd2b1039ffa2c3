"""CPU placement: ``core.affinity``, ``archer --cpus``, the profiles' ``cpus`` and the benchmarks' placement."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from core import affinity
from core.errors import ConfigError
from deploy.commands import bench, up

REPO = Path(__file__).resolve().parents[1]
TWO_CPUS = pytest.mark.skipif(len(affinity.available_cpus()) < 2, reason="needs two online CPUs")


@given(st.frozensets(st.integers(min_value=0, max_value=300), min_size=1))
def test_format_and_parse_round_trip(cpus: frozenset[int]) -> None:
    text = affinity.format_cpus(cpus)
    assert affinity.parse_cpus(text) == cpus
    assert len(text.split(",")) <= len(cpus)  # runs are written as ranges


def test_parse_reads_ranges_and_lists() -> None:
    assert affinity.parse_cpus("0-2,5") == {0, 1, 2, 5}
    assert affinity.parse_cpus(" 3 ") == {3}
    assert affinity.format_cpus({1, 3, 4}) == "1,3-4"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", r"expected numbers and ranges"),
        ("x", r"expected numbers and ranges"),
        ("1,", r"expected numbers and ranges"),
        ("-1", r"expected numbers and ranges"),
        ("3-1", r"range 3-1 runs backwards"),
        ("9000", r"CPU 9000 is beyond 8191"),
    ],
)
def test_malformed_cpu_lists_are_refused(text: str, message: str) -> None:
    with pytest.raises(affinity.AffinityError, match=message):
        affinity.parse_cpus(text)


def test_cpus_that_are_not_online_are_refused_naming_the_online_ones() -> None:
    online = affinity.available_cpus()
    beyond = max(online) + 1
    with pytest.raises(affinity.AffinityError, match=rf"CPU {beyond} is not on this machine \(online: "):
        affinity.check_cpus({beyond})
    with pytest.raises(affinity.AffinityError, match="empty CPU set"):
        affinity.check_cpus(set())


def test_pin_process_places_every_thread_and_the_ones_it_starts_later() -> None:
    # in a child process: a thread started before pinning must move too, a later one inherits
    script = textwrap.dedent(
        """
        import json, os, threading
        from core import affinity
        stop = threading.Event()
        early = threading.Thread(target=stop.wait); early.start()
        target = max(affinity.available_cpus())
        with affinity.pinned({target}):
            late = threading.Thread(target=stop.wait); late.start()
            inside = {tid: sorted(os.sched_getaffinity(int(tid))) for tid in os.listdir("/proc/self/task")}
            stop.set(); early.join(); late.join()
        after = sorted(os.sched_getaffinity(0))
        print(json.dumps({"target": target, "inside": inside, "after": after}))
        """
    )
    out = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert len(result["inside"]) >= 3  # main, early, late
    assert all(cpus == [result["target"]] for cpus in result["inside"].values())
    assert result["after"] == sorted(os.sched_getaffinity(0))  # restored to the child's start placement


# --------------------------------------------------------------------------- profiles


def test_profile_cpus_validate(tmp_path: Path) -> None:
    cases = [
        ("autostart = true\n[processes.a]\nargv = ['x']\ncpus = [0]\n", r"`cpus` apply to `cmd` processes only"),
        ("autostart = true\n[processes.a]\ncmd = ['x']\ncpus = [-1]\n", r"Expected `int` >= 0"),
        ("autostart = true\n[processes.a]\ncmd = ['x']\ncpus = '1'\n", r"Expected `array`"),
    ]
    for text, message in cases:
        path = tmp_path / "bad.toml"
        path.write_text(text)
        with pytest.raises(ConfigError, match=message):
            up.load_profile(path)


def _profile(tmp_path: Path, text: str) -> up.Profile:
    path = tmp_path / "p.toml"
    path.write_text(textwrap.dedent(text))
    return up.load_profile(path)


def _commands(profile: up.Profile, tmp_path: Path, available: frozenset[int]) -> dict[str, tuple[str, ...]]:
    zenoh = tmp_path / "zenoh.json5"
    zenoh.write_text("{}")
    specs = up.build_specs(
        profile,
        profile_name="p",
        zenoh_config=zenoh,
        robot="archer",
        sessions_dir=tmp_path,
        autostart=False,
        available_cpus=available,
    )
    return {spec.name: spec.argv for spec, _ in specs}


PLACED_PROFILE = """
autostart = false
limits = "sim"
[processes.service]
cmd = ["service"]
cpus = [1]
[processes.lowlevel]
cmd = ["lowlevel", "--backend", "twin"]
cpus = [0, 2, 3]
[processes.dashboard]
cmd = ["dashboard"]
nice = 10
"""


def test_profile_cpus_become_archer_cpus_before_the_subcommand(tmp_path: Path) -> None:
    profile = _profile(tmp_path, PLACED_PROFILE)
    argv = _commands(profile, tmp_path, frozenset({0, 1, 2, 3}))
    cli = argv["service"].index("deploy.cli")
    assert argv["service"][cli + 1 : cli + 4] == ("--cpus", "1", "service")
    assert argv["lowlevel"][argv["lowlevel"].index("deploy.cli") + 1 :][:3] == ("--cpus", "0,2-3", "lowlevel")
    assert "--cpus" not in argv["dashboard"]
    assert up.placement_warnings(profile, frozenset({0, 1, 2, 3})) == []


def test_cpus_a_machine_lacks_are_dropped_with_a_warning(tmp_path: Path) -> None:
    profile = _profile(tmp_path, PLACED_PROFILE)
    one_cpu = frozenset({0})
    argv = _commands(profile, tmp_path, one_cpu)
    assert "--cpus" not in argv["service"]
    assert argv["lowlevel"][argv["lowlevel"].index("--cpus") + 1] == "0"
    warnings = up.placement_warnings(profile, one_cpu)
    assert len(warnings) == 2
    assert warnings[0].startswith("process service: CPU 1 of its cpus is not on this machine (online: 0)")
    assert warnings[0].endswith("it runs unpinned")
    assert warnings[1].startswith("process lowlevel: CPU 2-3 of its cpus")
    assert warnings[1].endswith("it runs on CPU 0 only")


@TWO_CPUS
def test_shipped_profiles_give_the_mpc_a_core_the_real_time_loops_do_not_use() -> None:
    for name in ("sim", "hil"):
        service = up.profile_cpus(name, "service")
        assert service, name
        assert not service & up.profile_cpus(name, "lowlevel"), name
        if name == "hil":
            assert not service & up.profile_cpus(name, "hil")


# --------------------------------------------------------------------------- archer --cpus, benchmarks


def test_benchmarks_run_where_the_profiles_place_what_they_measure() -> None:
    args = argparse.Namespace(cpus=None)
    assert bench.placement(args, "mpc") == (up.profile_cpus("sim", "service") or None)
    assert bench.placement(args, "loop") == (up.profile_cpus("sim", "lowlevel") or None)
    assert bench.placement(args, "hil") == (up.profile_cpus("hil", "lowlevel") or None)
    assert bench.placement(args, "e2e") is None  # it places its children itself
    sim_polling = frozenset(up.load_profile(up.profile_file("sim")).poll_idle_cpus) & affinity.available_cpus()
    assert bench.idle_cpus("mpc", frozenset({1})) == sim_polling & {1}  # the measured process's CPUs only
    assert bench.idle_cpus("e2e", frozenset({0})) == sim_polling  # the stack: all of the profile's
    assert bench.placement(argparse.Namespace(cpus=frozenset({0})), "mpc") is None  # archer --cpus wins


def _bench_mpc(*global_args: str) -> subprocess.CompletedProcess[str]:
    """``archer [global_args] bench mpc`` with OPENBLAS_NUM_THREADS=2 in the environment, so it
    re-runs itself in a child with one BLAS thread, which must keep the global options."""
    argv = [sys.executable, "-m", "deploy.cli", *global_args, "bench", "mpc", "--updates", "2", "--json"]
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "2"}
    return subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=300, env=env)


@TWO_CPUS
def test_archer_cpus_pins_the_command_and_bench_mpc_defaults_to_the_service_placement() -> None:
    pinned = _bench_mpc("--cpus", "0")
    assert pinned.returncode == 0, pinned.stderr
    assert json.loads(pinned.stdout)["cpus"] == "0"
    default = _bench_mpc()
    assert default.returncode == 0, default.stderr
    result = json.loads(default.stdout)
    service = up.profile_cpus("sim", "service")
    assert result["cpus"] == affinity.format_cpus(service)
    if all(_can_set_idle(cpu) for cpu in service):
        assert result["idle"] == f"idle polling on CPU {affinity.format_cpus(service)} (PM QoS resume latency n/a)"


def test_archer_cpus_refuses_bad_lists_before_running_anything() -> None:
    beyond = max(affinity.available_cpus()) + 1
    out = _bench_mpc("--cpus", str(beyond))
    assert out.returncode == 2
    assert f"CPU {beyond} is not on this machine" in out.stderr
    assert out.stdout == ""
    out = _bench_mpc("--cpus", "one")
    assert out.returncode == 2
    assert "argument --cpus: CPU list 'one'" in out.stderr


# --------------------------------------------------------------------------- idle polling


def _latency_file(cpu: int) -> Path:
    return affinity.CPU_SYSFS / f"cpu{cpu}" / "power" / "pm_qos_resume_latency_us"


def _can_set_idle(cpu: int) -> bool:
    return _latency_file(cpu).is_file() and os.access(_latency_file(cpu), os.W_OK)


def _idle_usage(cpu: int) -> tuple[int, int] | None:
    """Entries into cpuidle's POLL state and into every deeper state on ``cpu`` so far (None without POLL)."""
    poll: int | None = None
    deeper = 0
    for state in sorted((affinity.CPU_SYSFS / f"cpu{cpu}" / "cpuidle").glob("state*")):
        usage = int((state / "usage").read_text())
        if (state / "name").read_text().strip() == "POLL":
            poll = usage
        else:
            deeper += usage
    return None if poll is None else (poll, deeper)


@pytest.mark.skipif(not _can_set_idle(0), reason="needs root and a PM QoS resume latency file for CPU 0")
def test_poll_when_idle_makes_the_cpu_poll_and_puts_the_setting_back() -> None:
    before = _latency_file(0).read_text()
    with affinity.poll_when_idle({0}) as idle:
        assert _latency_file(0).read_text().strip() == affinity.NO_IDLE_LATENCY
        assert idle.polling == {0} and idle.refused == {}
        assert idle.describe().startswith("idle polling on CPU 0")
        # idle for a while on CPU 0: when it idles now, cpuidle polls there (on a loaded machine CPU 0
        # may not idle at all: then no count moves and there is nothing to see)
        usage_before = _idle_usage(0)
        subprocess.run(["taskset", "-c", "0", sys.executable, "-c", "import time; time.sleep(0.3)"], check=True)
        usage_inside = _idle_usage(0)
    assert _latency_file(0).read_text() == before
    if usage_before is not None and usage_inside is not None and usage_inside != usage_before:
        assert usage_inside[0] > usage_before[0], (
            f"CPU 0 idled without polling: (poll, deeper) {usage_before} → {usage_inside}"
        )


def test_poll_when_idle_reports_cpus_it_cannot_set_and_still_runs_the_block(tmp_path: Path) -> None:
    (tmp_path / "cpu0" / "power").mkdir(parents=True)
    (tmp_path / "cpu0" / "power" / "pm_qos_resume_latency_us").write_text("0\n")
    (tmp_path / "cpu1" / "power" / "pm_qos_resume_latency_us").mkdir(parents=True)  # a directory: unwritable
    ran = False
    with affinity.poll_when_idle({0, 1, 2}, root=tmp_path) as idle:
        ran = True
        assert (tmp_path / "cpu0" / "power" / "pm_qos_resume_latency_us").read_text() == "n/a"
        assert idle.polling == {0}
        assert set(idle.refused) == {1, 2}
        assert "cpu2/power/pm_qos_resume_latency_us" in idle.refused[2]
        assert "no idle polling on CPU 1-2" in idle.describe()
    assert ran
    assert (tmp_path / "cpu0" / "power" / "pm_qos_resume_latency_us").read_text() == "0"


def test_a_cpu_already_polling_is_left_to_whoever_set_it(tmp_path: Path) -> None:
    for cpu, value in ((0, "n/a"), (1, "0")):
        (tmp_path / f"cpu{cpu}" / "power").mkdir(parents=True)
        (tmp_path / f"cpu{cpu}" / "power" / "pm_qos_resume_latency_us").write_text(value)
    with affinity.poll_when_idle({0, 1}, root=tmp_path) as outer:
        assert outer.polling == {0, 1}
        with affinity.poll_when_idle({1}, root=tmp_path) as inner:  # an overlapping holder
            assert inner.polling == {1}
        # the inner holder found CPU 1 polling already: it must not have restored it
        assert (tmp_path / "cpu1" / "power" / "pm_qos_resume_latency_us").read_text() == "n/a"
    assert (tmp_path / "cpu1" / "power" / "pm_qos_resume_latency_us").read_text() == "0"
    assert (tmp_path / "cpu0" / "power" / "pm_qos_resume_latency_us").read_text() == "n/a"  # not ours to reset


def test_profile_poll_idle_cpus_validate_and_warn_about_missing_cpus(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("autostart = true\npoll_idle_cpus = [-2]\n[processes.a]\ncmd = ['x']\n")
    with pytest.raises(ConfigError, match=r"Expected `int` >= 0"):
        up.load_profile(path)
    profile = _profile(tmp_path, "autostart = true\npoll_idle_cpus = [0, 5]\n[processes.a]\ncmd = ['x']\n")
    assert up.placement_warnings(profile, frozenset({0, 1})) == [
        "poll_idle_cpus: CPU 5 is not on this machine (online: 0-1); left out"
    ]


@pytest.mark.skipif(not _can_set_idle(0), reason="needs root and a PM QoS resume latency file for CPU 0")
def test_archer_up_polls_the_profiles_cpus_while_the_stack_runs(tmp_path: Path) -> None:
    before = _latency_file(0).read_text()
    zenoh = tmp_path / "zenoh.json5"
    zenoh.write_text('{ mode: "peer", scouting: { multicast: { enabled: false } } }\n')
    read = f"print('latency', open({str(_latency_file(0))!r}).read().strip())"
    profile = tmp_path / "idle.toml"
    profile.write_text(
        f'autostart = false\npoll_idle_cpus = [0]\n[processes.probe]\nargv = ["${{python}}", "-c", "{read}"]\n'
    )
    out = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "up", "--profile", str(profile), "--zenoh-config", str(zenoh)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "NO_COLOR": "1"},
    )
    assert "idle polling on CPU 0 (PM QoS resume latency n/a)" in out.stdout, out.stdout + out.stderr
    assert "latency n/a" in out.stdout  # what the child saw
    assert _latency_file(0).read_text() == before  # put back at stop
