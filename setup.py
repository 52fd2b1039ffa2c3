"""The wheel's layout: the seven import packages as subpackages of one real ``archer`` package, their imports
rewritten at build time (as pip's ``vendoring`` tool rewrites vendored imports).

In the source tree (and an editable install, ``pip install -e .``: the Makefile's) the packages are top-level
``core``, ``service``, ``lowlevel``, ``hil``, ``sim``, ``dashboard`` and ``deploy``. Installed so, they would
collide with any other distribution's ``core`` or ``sim`` by import name (whichever is first on sys.path
wins), and by directory. So ``build_py`` (non-editable builds only) lays the built copy out as

- ``archer/__init__.py`` and ``archer/core/``, ``archer/service/`` ... with every absolute import of them
  rewritten by :func:`rewrite_imports` (``from core.x import y`` → ``from archer.core.x import y``),
- ``archer/configs/`` (``core.config.config_dir``, unless ``$ARCHER_CONFIG_DIR``),
- ``archer/build/native/libarcher_native.so`` when ``make native`` built it (``service.native``, unless
  ``$ARCHER_NATIVE_LIB``; linked against the building venv's Pinocchio wheels),

and ``bdist_wheel`` writes the console script as ``archer = archer.deploy.cli:main`` (:func:`qualify_entry_point`).
Nothing but ``archer`` is top-level in site-packages and nothing is added to sys.path. A module named in a
string (``python -m deploy.cli``, the backend and benchmark registries, ``importlib.import_module``) is not
rewritten here: the source passes it through ``core.module_names.qualified``, right in both layouts.
"""

from __future__ import annotations

import ast
import re
import shutil
from pathlib import Path
from typing import Any

from setuptools import setup
from setuptools.command.bdist_wheel import bdist_wheel
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
#: The root package of the installed copy; the packages below become its subpackages.
INSTALL_DIR = "archer"
PACKAGES = ("core", "service", "lowlevel", "hil", "sim", "dashboard", "deploy")
NATIVE_LIBRARY = Path("build") / "native" / "libarcher_native.so"
#: The installed root package's ``__init__.py``.
ROOT_INIT = '"""archer, installed: the packages as ``archer.core``, ``archer.service`` ... (setup.py)."""\n'

#: ``from`` and the space (or backslash-continued lines) before the module name of a ``from X import``.
_FROM = re.compile(rb"from(?:\s|\\\r?\n)+")


def _qualify_alias(alias: ast.alias, packages: tuple[str, ...], root: str) -> str:
    """One name of an ``import`` statement as statement(s) binding the same name to the rewritten module."""
    top = alias.name.split(".")[0]
    as_name = f" as {alias.asname}" if alias.asname else ""
    if top not in packages:
        return f"import {alias.name}{as_name}"
    if alias.asname:
        return f"import {root}.{alias.name}{as_name}"
    if alias.name == top:
        return f"from {root} import {top}"
    # `import core.x` binds `core` with `core.x` loaded; `import archer.core.x` would bind `archer` instead.
    return f'__import__("{root}.{alias.name}"); from {root} import {top}'


def rewrite_imports(source: str, packages: tuple[str, ...] = PACKAGES, root: str = INSTALL_DIR) -> str:
    """``source`` with every absolute import of ``packages`` made an import of ``root``'s subpackage.

    ``from core.x import y`` → ``from archer.core.x import y`` (only the module name is touched, so a
    parenthesised name list keeps its lines); ``import core.x as m`` → ``import archer.core.x as m``;
    ``import core`` → ``from archer import core``; ``import core.x`` → ``__import__("archer.core.x"); from
    archer import core`` (binds ``core``, as the original). Statements are found by ``ast``, so relative
    imports, other packages (``scores``, ``corelib``), attributes (``self.core``) and strings, docstrings
    and comments (``"deploy.cli"``, "see core.config") are left as they are: a module named in a string is
    the source's to qualify (``core.module_names``). Rewriting twice changes nothing more.
    """
    data = source.encode()
    starts = [0]
    for line in data.splitlines(keepends=True):  # the line breaks ast counts: \n, \r\n, \r
        starts.append(starts[-1] + len(line))
    edits: list[tuple[int, int, bytes]] = []
    for node in ast.walk(ast.parse(data)):
        if not isinstance(node, (ast.Import, ast.ImportFrom)):
            continue
        start = starts[node.lineno - 1] + node.col_offset  # ast's offsets count UTF-8 bytes
        if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").split(".")[0] in packages:
            at = _FROM.match(data, start)
            if at is None:  # the node starts with `from` by the grammar
                raise ValueError(f"line {node.lineno}: cannot find the module of {ast.unparse(node)!r}")
            edits.append((at.end(), at.end(), f"{root}.".encode()))
        elif isinstance(node, ast.Import) and any(a.name.split(".")[0] in packages for a in node.names):
            end = starts[(node.end_lineno or node.lineno) - 1] + (node.end_col_offset or 0)
            edits.append((start, end, "; ".join(_qualify_alias(a, packages, root) for a in node.names).encode()))
    for begin, end, text in sorted(edits, reverse=True):
        data = data[:begin] + text + data[end:]
    return data.decode()


def qualify_entry_point(line: str, packages: tuple[str, ...] = PACKAGES, root: str = INSTALL_DIR) -> str:
    """A line of ``entry_points.txt`` with its object reference in ``root``: ``archer = deploy.cli:main`` →
    ``archer = archer.deploy.cli:main``; section headers, blank lines and other packages' references unchanged."""
    name, sep, value = line.partition("=")
    if not sep or value.strip().split(".")[0].split(":")[0] not in packages:
        return line
    return f"{name.rstrip()} = {root}.{value.strip()}"


class ArcherBuildPy(build_py):
    """``build_py`` that moves the built packages under :data:`INSTALL_DIR`, rewrites their imports and adds
    the data beside them (editable builds: nothing, the source tree is imported as it is)."""

    def run(self) -> None:
        super().run()
        if self.editable_mode:
            return
        build_lib = Path(self.build_lib)
        target = build_lib / INSTALL_DIR
        shutil.rmtree(target, ignore_errors=True)  # a previous build's copy
        target.mkdir(parents=True)
        (target / "__init__.py").write_text(ROOT_INIT)
        for name in PACKAGES:
            shutil.move(build_lib / name, target / name)
            for module in (target / name).rglob("*.py"):
                module.write_text(rewrite_imports(module.read_text(encoding="utf-8")), encoding="utf-8")
        shutil.copytree(ROOT / "configs", target / "configs")
        if (ROOT / NATIVE_LIBRARY).is_file():
            (target / NATIVE_LIBRARY).parent.mkdir(parents=True)
            shutil.copy2(ROOT / NATIVE_LIBRARY, target / NATIVE_LIBRARY)


class ArcherBdistWheel(bdist_wheel):
    """``bdist_wheel`` whose ``entry_points.txt`` names the rewritten modules (:func:`qualify_entry_point`).

    The editable build calls :meth:`write_wheelfile` too, without :meth:`run`: its entry points stay."""

    _archer_wheel = False

    def run(self) -> None:
        self._archer_wheel = True
        super().run()

    def write_wheelfile(self, wheelfile_base: str, *args: Any, **kwargs: Any) -> None:
        entry_points = Path(wheelfile_base) / "entry_points.txt"
        if self._archer_wheel and entry_points.is_file():
            lines = entry_points.read_text().splitlines()
            entry_points.write_text("".join(qualify_entry_point(line) + "\n" for line in lines))
        super().write_wheelfile(wheelfile_base, *args, **kwargs)


if __name__ == "__main__":  # setuptools runs this file as __main__; tests import the functions above
    setup(cmdclass={"build_py": ArcherBuildPy, "bdist_wheel": ArcherBdistWheel})
