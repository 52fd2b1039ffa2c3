"""The wheel's layout: the import packages under ``archer/`` in site-packages, on sys.path through ``archer.pth``.

The packages keep their top-level import names (``import core``, ``import sim`` ...: too many branches
import them to rename them now; docs/decisions.md, 2026-12-24, has the plan). Installed flat, their
directories (``core/``, ``service/``, ``deploy/`` ...) would overwrite or be overwritten by any other
distribution with the same names. Here the wheel holds them in one directory, ``archer/``, next to what
they read relative to their own files, as in the source tree:

- ``archer/configs/`` (``core.config.config_dir``, unless ``$ARCHER_CONFIG_DIR``),
- ``archer/build/native/libarcher_native.so`` when ``make native`` built it (``service.native``, unless
  ``$ARCHER_NATIVE_LIB``; linked against the building venv's Pinocchio wheels),

and ``archer.pth`` appends ``archer/`` to sys.path. Appended, not prepended: a same-named package of
another distribution is found first (ours never shadows it; only the rename removes that case).
Editable installs (``pip install -e .``, the Makefile's) are unchanged.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
#: The directory in site-packages that holds the import packages (``archer.pth`` names it).
INSTALL_DIR = "archer"
PACKAGES = ("core", "service", "lowlevel", "hil", "sim", "dashboard", "deploy")
NATIVE_LIBRARY = Path("build") / "native" / "libarcher_native.so"


class ArcherBuildPy(build_py):
    """``build_py`` that moves the built packages under :data:`INSTALL_DIR` and adds the data beside them."""

    def run(self) -> None:
        super().run()
        if self.editable_mode:
            return
        build_lib = Path(self.build_lib)
        target = build_lib / INSTALL_DIR
        target.mkdir(parents=True, exist_ok=True)
        for name in (*PACKAGES, "configs", "build"):
            shutil.rmtree(target / name, ignore_errors=True)  # a previous build's copy
        for name in PACKAGES:
            shutil.move(build_lib / name, target / name)
        shutil.copytree(ROOT / "configs", target / "configs")
        if (ROOT / NATIVE_LIBRARY).is_file():
            (target / NATIVE_LIBRARY).parent.mkdir(parents=True)
            shutil.copy2(ROOT / NATIVE_LIBRARY, target / NATIVE_LIBRARY)
        # A .pth line that is a directory path is appended to sys.path; relative to site-packages.
        (build_lib / f"{INSTALL_DIR}.pth").write_text(f"{INSTALL_DIR}\n")


setup(cmdclass={"build_py": ArcherBuildPy})
