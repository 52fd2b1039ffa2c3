"""The packages keep their layers (docs/ARCHITECTURE.md, "Layers"; the import-linter contract in
pyproject.toml that ``make lint`` runs), and the contract fails on an upward import."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from support import ROOT

PACKAGES = ("core", "service", "lowlevel", "hil", "sim", "dashboard", "deploy")


def _lint_imports(cwd: Path) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).parent / "lint-imports"
    if not exe.exists():
        pytest.fail(f"{exe} is missing: install the dev extras (`make venv` installs requirements.lock)")
    # lint-imports puts its cwd first on sys.path: the packages analysed are the ones under cwd.
    return subprocess.run(
        [str(exe), "--no-cache"],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
    )


def _copy_tree(dst: Path) -> None:
    shutil.copy(ROOT / "pyproject.toml", dst / "pyproject.toml")
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, dst / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.so", "*.o"))


def test_the_tree_keeps_the_layers_contract() -> None:
    result = _lint_imports(ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "1 kept, 0 broken" in result.stdout


def test_the_twin_backend_is_named_not_imported_by_the_lowlevel() -> None:
    """``--backend twin`` still resolves, to the module in ``sim`` (the layer above the lowlevel)."""
    from lowlevel.backends import BACKENDS, backend_class
    from sim.twin_backend import TwinBackend

    assert BACKENDS["twin"] == "sim.twin_backend:TwinBackend"
    assert backend_class("twin") is TwinBackend


@pytest.mark.parametrize(
    ("module", "statement", "expected"),
    [
        ("lowlevel/loop.py", "import sim.twin", "lowlevel is not allowed to import sim"),
        ("core/so3.py", "import service.mpc", "core is not allowed to import service"),
        ("dashboard/errors.py", "import deploy.zenoh_session", "dashboard is not allowed to import deploy"),
        ("lowlevel/errors.py", "import service.settings", "lowlevel is not allowed to import service"),
        ("hil/errors.py", "import dashboard.errors", "hil is not allowed to import dashboard"),
    ],
)
def test_the_contract_breaks_on_an_upward_or_sideways_import(
    tmp_path: Path, module: str, statement: str, expected: str
) -> None:
    _copy_tree(tmp_path)
    path = tmp_path / module
    source = path.read_text()
    lines = source.splitlines(keepends=True)
    at = next(i for i, line in enumerate(lines) if line.startswith("from __future__")) + 1
    path.write_text("".join([*lines[:at], f"{statement}  # a lazy or eager import counts the same\n", *lines[at:]]))
    result = _lint_imports(tmp_path)
    assert result.returncode != 0, result.stdout
    assert expected in result.stdout, result.stdout
