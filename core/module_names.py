"""Our modules' import names, in the source tree (``deploy.cli``) and in an installed wheel (``archer.deploy.cli``).

``pip install .`` puts the seven packages under one real ``archer`` package and rewrites their import
statements (setup.py, :func:`rewrite_imports` there), so nothing of ours is a top-level ``core``,
``sim`` ... beside other distributions'. An import statement is rewritten; a module named in a string
(``python -m deploy.cli``, a ``module:attr`` registry entry, ``importlib.import_module``) is not: it goes
through :func:`qualified`, which prefixes the root package this very module was imported under, so one
source is right in both layouts (``tests/test_module_names.py`` finds strings that bypass it).
"""

from __future__ import annotations

from pathlib import Path

#: This module's name relative to the root package: what :data:`ROOT_PREFIX` is computed from.
_OWN_NAME = "core.module_names"
#: ``""`` in the source tree and an editable install, ``"archer."`` in a wheel.
ROOT_PREFIX = __name__.removesuffix(_OWN_NAME)


def qualified(name: str) -> str:
    """``name`` (``"deploy.cli"``, ``"sim.twin_backend:TwinBackend"``), relative to the packages' root, as
    it is imported here: unchanged in the source tree, ``"archer." + name`` in an installed wheel."""
    if not name or name.startswith((".", ":")):
        raise ValueError(f"qualified({name!r}): expected a module name such as 'deploy.cli' (or 'module:attr')")
    return ROOT_PREFIX + name


def import_root() -> Path:
    """The directory on ``sys.path`` that :func:`qualified` names resolve from: the source tree's root, or
    the site-packages directory holding ``archer/`` (a child started there with ``python -m`` finds them)."""
    depth = ROOT_PREFIX.count(".") + 1  # core/ itself, then one directory per root package
    return Path(__file__).resolve().parents[depth]
