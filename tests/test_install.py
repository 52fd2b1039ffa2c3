"""``pip install .`` into a fresh venv: the packages become ``archer.core``, ``archer.service`` ... (not flat,
where ``core/``, ``service/`` ... collide with other distributions by directory and by import name), with the
configs and the native kernel beside them (setup.py). One venv for the module: it is installed once, beside
another distribution's top-level ``core``, ``service``, ``sim`` ... that fail on import, and ``archer``
(``sim run``, ``--help``, the command and backend registries, the children started with ``python -m``)
works from a directory outside the source tree."""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from support import ROOT, free_port, zenoh_config_on_port

from core import config as core_config
from deploy.zenoh_session import open_session
from sim.metrics import METRIC_KEYS

PACKAGES = ("core", "service", "lowlevel", "hil", "sim", "dashboard", "deploy")
NATIVE = Path("build") / "native" / "libarcher_native.so"


def _source_copy(dst: Path) -> None:
    """What a checkout holds (no venv, no caches) plus the kernel ``make native`` built."""
    ignore = shutil.ignore_patterns("__pycache__", "*.o", "*.so")
    for name in (*PACKAGES, "configs"):
        shutil.copytree(ROOT / name, dst / name, ignore=ignore)
    for name in ("pyproject.toml", "setup.py", "README.md"):
        shutil.copy(ROOT / name, dst / name)
    (dst / NATIVE).parent.mkdir(parents=True)
    shutil.copy(ROOT / NATIVE, dst / NATIVE)


def _dependency_path() -> str:
    """This venv's site directories (and those its .pth files add, e.g. cmeel's) for the fresh venv's
    PYTHONPATH: the dependencies without the network. .pth files there are not run, so this venv's
    editable archer stays out."""
    sites = site.getsitepackages()
    return os.pathsep.join(p for p in sys.path if p and Path(p).is_dir() and any(p.startswith(s) for s in sites))


def test_a_relative_configs_path_is_read_from_the_configs_dir_when_absent_here(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "shipped" / "scenarios").mkdir(parents=True)
    (tmp_path / "shipped" / "scenarios" / "a.toml").write_text("")
    monkeypatch.setenv(core_config.CONFIG_DIR_ENV, str(tmp_path / "shipped"))
    monkeypatch.chdir(tmp_path)
    assert core_config.config_file("configs/scenarios/a.toml") == tmp_path / "shipped" / "scenarios" / "a.toml"
    assert core_config.config_file("configs/scenarios/b.toml") == Path("configs/scenarios/b.toml")
    (tmp_path / "configs" / "scenarios").mkdir(parents=True)
    (tmp_path / "configs" / "scenarios" / "a.toml").write_text("")
    assert core_config.config_file("configs/scenarios/a.toml") == Path("configs/scenarios/a.toml")  # cwd's wins


@dataclass(frozen=True)
class Installed:
    """The fresh venv with archer installed and the shadowing packages beside it."""

    venv: Path
    purelib: Path
    elsewhere: Path  # a cwd outside the source tree
    env: dict[str, str]

    def run(
        self, *argv: str, timeout: float = 600, env: dict[str, str] | None = None
    ) -> subprocess.CompletedProcess[str]:
        """``argv`` with the venv's ``bin/`` for a leading ``python`` or ``archer``, from :attr:`elsewhere`."""
        program = str(self.venv / "bin" / argv[0])
        return subprocess.run(
            [program, *argv[1:]],
            cwd=self.elsewhere,
            env={**self.env, **(env or {})},
            capture_output=True,
            text=True,
            timeout=timeout,
        )


def _shadow(purelib: Path) -> None:
    """What another distribution with top-level ``core``, ``sim`` ... puts in site-packages: packages of the
    same names that cannot be imported (ours must never be looked up by them)."""
    for name in PACKAGES:
        (purelib / name).mkdir()
        (purelib / name / "__init__.py").write_text(
            f"raise ImportError(\"another distribution's {name}, not archer's\")\n"
        )


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Installed:
    if not (ROOT / NATIVE).is_file():
        pytest.skip(f"{NATIVE} is not built (make native)")
    tmp_path = tmp_path_factory.mktemp("install")
    src, venv, elsewhere = tmp_path / "src", tmp_path / "venv", tmp_path / "elsewhere"
    src.mkdir()
    elsewhere.mkdir()
    _source_copy(src)
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ARCHER_", "OPENBLAS_", "PYTHON"))}
    env["PYTHONPATH"] = _dependency_path()
    python = venv / "bin" / "python"
    install = subprocess.run(
        [str(python), "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation", str(src)],
        cwd=elsewhere,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert install.returncode == 0, install.stdout + install.stderr
    purelib = Path(
        subprocess.run(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    )
    _shadow(purelib)
    return Installed(venv, purelib, elsewhere, env)


def test_the_wheel_installs_one_top_level_package_and_no_path_entry(installed: Installed) -> None:
    (record,) = installed.purelib.glob("archer-*.dist-info/RECORD")
    tops = {line.split(",")[0].split("/")[0] for line in record.read_text().splitlines()}
    assert {t for t in tops if not t.startswith("..")} == {"archer", record.parent.name}  # `..`: bin/archer
    assert not list(installed.purelib.glob("*.pth"))  # nothing appended to sys.path
    entry_points = (record.parent / "entry_points.txt").read_text()
    assert "archer = archer.deploy.cli:main" in entry_points


def test_the_installed_packages_are_found_beside_a_distribution_with_the_same_top_level_names(
    installed: Installed,
) -> None:
    shadowed = installed.run("python", "-c", "import core")
    assert shadowed.returncode != 0 and "another distribution's core" in shadowed.stderr  # the shadow is real
    probe = (
        "from archer import core; from archer.hil import od; from archer.service import native as n; "
        "from archer.core import module_names as m; "
        "print(core.__file__, n.library_path(), od.EDS_PATH, m.qualified('deploy.cli'), m.import_root())"
    )
    where = installed.run("python", "-c", probe)
    assert where.returncode == 0, where.stderr
    core_file, library, eds, cli, import_root = where.stdout.split()
    assert Path(core_file) == installed.purelib / "archer" / "core" / "__init__.py"
    assert Path(library) == installed.purelib / "archer" / NATIVE and Path(library).is_file()
    assert Path(eds).is_file()  # package data travels too
    assert cli == "archer.deploy.cli" and Path(import_root) == installed.purelib


def test_archer_runs_a_scenario_outside_the_tree(installed: Installed) -> None:
    run = installed.run("archer", "sim", "run", "configs/scenarios/ci_hop.toml", "--json", "--quiet")
    assert run.returncode == 0, run.stderr
    metrics = json.loads(run.stdout)
    assert list(metrics) == list(METRIC_KEYS)
    assert metrics["fell"] is False and metrics["hops"] > 0 and metrics["qp_failures"] == 0


def test_archer_lists_its_commands_and_builds_each_backends_options(installed: Installed) -> None:
    """``--help`` imports every command module by name; ``lowlevel --help`` every backend of the registry."""
    usage = installed.run("archer", "--help", timeout=120)
    assert usage.returncode == 0, usage.stderr
    assert all(name in usage.stdout for name in ("sim", "bench", "mocap", "docs"))
    lowlevel = installed.run("archer", "lowlevel", "--help", timeout=120)
    assert lowlevel.returncode == 0, lowlevel.stderr
    assert "--backend" in lowlevel.stdout


def test_archer_bench_reruns_itself_as_a_child_of_the_installed_package(installed: Installed) -> None:
    """With OPENBLAS_NUM_THREADS other than 1, ``archer bench`` runs ``python -m <cli> bench ...`` again with
    one thread; the child resolves its target from the registry by name."""
    bench = installed.run("archer", "bench", "mpc", "--updates", "2", "--json", env={"OPENBLAS_NUM_THREADS": "2"})
    assert bench.returncode == 0, bench.stderr
    assert json.loads(bench.stdout)["cpus"]


def test_archer_mocap_starts_its_reader_child_from_the_installed_package(installed: Installed) -> None:
    """``archer mocap --check`` reads the (mock) system in a child started as ``python -m <reader>``."""
    port = free_port()
    config = zenoh_config_on_port(installed.elsewhere, port)
    with open_session(endpoint=f"tcp/127.0.0.1:{port}"):
        check = installed.run(
            "archer",
            "mocap",
            "--system",
            "mock",
            "--check",
            "--check-seconds",
            "1.5",
            "--zenoh-config",
            str(config),
            timeout=120,
        )
    assert check.returncode == 0, check.stdout + check.stderr
    assert "z +0.500 m" in check.stdout
