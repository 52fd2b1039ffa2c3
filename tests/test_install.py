"""``pip install .`` into a fresh venv: the packages go under ``archer/`` in site-packages (not flat, where
``core/``, ``service/`` ... would collide with other distributions), with the configs and the native kernel
beside them, and ``archer sim run`` works from a directory outside the source tree (setup.py)."""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
from pathlib import Path

import pytest
from support import ROOT

from core import config as core_config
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


def test_pip_install_into_a_fresh_venv_runs_a_scenario_outside_the_tree(tmp_path: Path) -> None:
    if not (ROOT / NATIVE).is_file():
        pytest.skip(f"{NATIVE} is not built (make native)")
    src, venv, elsewhere = tmp_path / "src", tmp_path / "venv", tmp_path / "elsewhere"
    src.mkdir()
    elsewhere.mkdir()
    _source_copy(src)
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    env = {k: v for k, v in os.environ.items() if not k.startswith("ARCHER_")}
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
    assert sorted(p.name for p in purelib.iterdir() if p.name in (*PACKAGES, "configs")) == []  # nothing flat
    assert (purelib / "archer.pth").read_text().split() == ["archer"]
    probe = "import core, hil.od, service.native as n; print(core.__file__, n.library_path(), hil.od.EDS_PATH)"
    where = subprocess.run(
        [str(python), "-c", probe],
        cwd=elsewhere,
        env=env,
        capture_output=True,
        text=True,
    )
    assert where.returncode == 0, where.stderr
    core_file, library, eds = map(Path, where.stdout.split())
    assert core_file == purelib / "archer" / "core" / "__init__.py"
    assert library == purelib / "archer" / NATIVE and library.is_file()
    assert eds.is_file()  # package data travels too

    run = subprocess.run(
        [str(venv / "bin" / "archer"), "sim", "run", "configs/scenarios/ci_hop.toml", "--json", "--quiet"],
        cwd=elsewhere,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr
    metrics = json.loads(run.stdout)
    assert list(metrics) == list(METRIC_KEYS)
    assert metrics["fell"] is False and metrics["hops"] > 0 and metrics["qp_failures"] == 0
