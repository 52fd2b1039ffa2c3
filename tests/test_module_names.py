"""Our modules named in strings go through ``core.module_names.qualified`` (``deploy.cli`` in the source tree,
``archer.deploy.cli`` installed: setup.py rewrites import statements only), and setup.py's rewrite of the
import statements, on tricky inputs and on the whole tree."""

from __future__ import annotations

import ast
import importlib.util
import re
import sys
from pathlib import Path
from types import ModuleType

import pytest
from support import ROOT

from core import module_names


def _setup_module() -> ModuleType:
    """setup.py's functions (it calls ``setup()`` only as ``__main__``)."""
    spec = importlib.util.spec_from_file_location("archer_setup", ROOT / "setup.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


SETUP = _setup_module()
PACKAGES: tuple[str, ...] = SETUP.PACKAGES
rewrite_imports = SETUP.rewrite_imports
#: Registries of ``module:attr`` strings whose lookup qualifies them (file → assigned name).
QUALIFIED_REGISTRIES = {"lowlevel/backends/__init__.py": "BACKENDS", "deploy/commands/bench.py": "TARGETS"}
#: A dotted name in one of our packages (``deploy.cli``; ``module:attr``; an f-string's head ``deploy.commands.``).
#: A bare ``service.`` is a config key's prefix (``service.weights...``), not a module.
_DOTTED = re.compile(rf"(?:{'|'.join(PACKAGES)})(?:\.\w+)+\.?(?::\w+)?")


def _is_module(dotted: str) -> bool:
    path = ROOT.joinpath(*dotted.split(":")[0].rstrip(".").split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def _sources() -> list[Path]:
    return sorted(p for name in PACKAGES for p in (ROOT / name).rglob("*.py"))


def _string_sources() -> list[Path]:
    """The modules to search for module strings: all but core.module_names, which holds its own name."""
    return [p for p in _sources() if p != ROOT / "core" / "module_names.py"]


def _module_strings(source: str, relative: str) -> list[str]:
    """The string constants in ``source`` (the module at ``relative`` in the tree) naming one of our modules
    outside ``qualified(...)``, a qualified registry and docstrings (or bare string statements): each would be
    wrong in the installed copy."""
    tree = ast.parse(source)
    exempt: set[int] = set()
    registry = QUALIFIED_REGISTRIES.get(relative)
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", None)) == "qualified":
            exempt.update(id(n) for arg in node.args for n in ast.walk(arg))
        elif isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant):
            exempt.add(id(node.value))
        elif isinstance(node, (ast.Assign, ast.AnnAssign)) and registry is not None:
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            if any(getattr(t, "id", None) == registry for t in targets) and node.value is not None:
                exempt.update(id(n) for n in ast.walk(node.value))
    return [
        f"{relative}:{node.lineno}: {node.value!r}"
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant)
        and isinstance(node.value, str)
        and id(node) not in exempt
        and _DOTTED.fullmatch(node.value)
        and _is_module(node.value)
    ]


def test_no_module_is_named_by_a_string_that_bypasses_qualified() -> None:
    found = [hit for p in _string_sources() for hit in _module_strings(p.read_text(), p.relative_to(ROOT).as_posix())]
    assert found == [], "name these through core.module_names.qualified(...):\n" + "\n".join(found)


def test_the_guard_finds_a_module_string_and_an_f_string_head() -> None:
    """The guard itself: a ``-m`` argument, an import_module f-string and a registry outside the allowed ones."""
    probe = (
        '"""deploy.cli in a docstring is fine."""\n'
        'ARGV = ["-m", "deploy.cli"]\n'
        'NAME = f"deploy.commands.{1}"\n'
        'OK = qualified("lowlevel.mocap_reader")\n'
        'KEY = "lowlevel.rate_hz=1000"\n'
        'TARGETS = {"x": "deploy.e2e_bench:run_e2e"}\n'
    )
    found = _module_strings(probe, "deploy/probe.py")
    assert [hit.split(": ", 1)[1] for hit in found] == [
        "'deploy.cli'",
        "'deploy.commands.'",
        "'deploy.e2e_bench:run_e2e'",
    ]


def test_qualified_names_the_source_tree_modules_here() -> None:
    assert module_names.ROOT_PREFIX == ""  # the tests import the source tree
    assert module_names.qualified("deploy.cli") == "deploy.cli"
    assert module_names.qualified("sim.twin_backend:TwinBackend") == "sim.twin_backend:TwinBackend"
    assert module_names.import_root() == ROOT
    for bad in ("", ".core", ":main"):
        with pytest.raises(ValueError, match="expected a module name"):
            module_names.qualified(bad)


def test_rewrite_imports_moves_our_absolute_imports_under_archer() -> None:
    source = (
        '"""Reads core.config; from core.config import x is only prose."""\n'
        "from __future__ import annotations\n"
        "import os, core.messages as m, sim\n"
        "import core.wire_base\n"
        "from core import a, b\n"
        "from core.x import (\n"
        "    y,\n"
        "    z,\n"
        ")\n"
        "if TYPE_CHECKING:\n"
        "    from service.settings import S  # from core import nothing\n"
        "    import deploy ; import lowlevel.x as lx\n"
        "def f():\n"
        "    from \\\n"
        "      dashboard import app\n"
        "s = '°'; from hil.od import EDS_PATH\n"
    )
    assert rewrite_imports(source) == (
        '"""Reads core.config; from core.config import x is only prose."""\n'
        "from __future__ import annotations\n"
        "import os; import archer.core.messages as m; from archer import sim\n"
        '__import__("archer.core.wire_base"); from archer import core\n'
        "from archer.core import a, b\n"
        "from archer.core.x import (\n"
        "    y,\n"
        "    z,\n"
        ")\n"
        "if TYPE_CHECKING:\n"
        "    from archer.service.settings import S  # from core import nothing\n"
        "    from archer import deploy ; import archer.lowlevel.x as lx\n"
        "def f():\n"
        "    from \\\n"
        "      archer.dashboard import app\n"
        "s = '°'; from archer.hil.od import EDS_PATH\n"
    )


def test_rewrite_imports_leaves_what_is_not_an_import_of_ours() -> None:
    source = (
        "from . import rel\n"
        "from .core import rel2\n"
        "from ..sim import up\n"
        "from scores import s\n"
        "from corelib.core import c\n"
        "import hardcore, simpy\n"
        "score = self.core.sim\n"
        'ARGV = ["-m", "deploy.cli"]  # strings name modules through core.module_names.qualified\n'
        'BACKEND = "sim.twin_backend:TwinBackend"\n'
    )
    assert rewrite_imports(source) == source


def test_rewrite_imports_binds_the_same_names() -> None:
    """The rewritten statements, run against modules ``archer``, ``archer.core``, ``archer.core.messages``:
    each binds what the original bound, and nothing named ``archer``."""
    source = "import core\nimport core.messages\nimport core.messages as m\nfrom core.messages import HELLO\n"
    namespace: dict[str, object] = {}
    tree = {"archer": "", "archer.core": "", "archer.core.messages": "HELLO = 'hi'\n"}
    saved = {
        name: sys.modules.pop(name) for name in list(sys.modules) if name == "archer" or name.startswith("archer.")
    }
    try:
        for name, code in tree.items():
            module = ModuleType(name)
            module.__path__ = []  # a package, so its submodules are importable attributes
            exec(code, module.__dict__)
            sys.modules[name] = module
            parent, _, child = name.rpartition(".")
            if parent:
                setattr(sys.modules[parent], child, module)
        exec(rewrite_imports(source), namespace)
    finally:
        for name in tree:
            sys.modules.pop(name, None)
        sys.modules.update(saved)
    bound = {k for k in namespace if not k.startswith("__")}
    assert bound == {"core", "m", "HELLO"}
    assert getattr(namespace["core"], "messages", None) is namespace["m"]
    assert namespace["HELLO"] == "hi"


def test_rewrite_imports_leaves_no_flat_import_in_the_tree() -> None:
    """Every module of the tree, rewritten: it compiles, imports none of the seven packages flat, and a second
    rewrite changes nothing."""
    for path in _sources():
        out = rewrite_imports(path.read_text(encoding="utf-8"))
        flat = [
            node.lineno
            for node in ast.walk(ast.parse(out))
            if (isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").split(".")[0] in PACKAGES)
            or (isinstance(node, ast.Import) and any(a.name.split(".")[0] in PACKAGES for a in node.names))
        ]
        assert flat == [], f"{path}: flat imports left on lines {flat}"
        assert rewrite_imports(out) == out, path
        assert out.count("\n") == path.read_text(encoding="utf-8").count("\n"), f"{path}: lines moved"


def test_the_wheels_entry_point_names_the_rewritten_module() -> None:
    q = SETUP.qualify_entry_point
    assert q("archer = deploy.cli:main") == "archer = archer.deploy.cli:main"
    assert q("[console_scripts]") == "[console_scripts]"
    assert q("other = coretools.cli:main") == "other = coretools.cli:main"
    assert q("") == ""
