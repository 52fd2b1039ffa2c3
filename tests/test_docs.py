"""The reference docs in docs/ say what the code does: generated ones equal their generator's output,
hand-written ones name every key, state and fault kind the code has."""

from __future__ import annotations

import ast
import json
import re
import subprocess
import sys
from pathlib import Path
from typing import Annotated

import msgspec
from support import ROOT, documented_bench_keys

from core import docgen, messages, topics
from hil.faults import KINDS
from sim import metrics, scenario_doc

DOCS = ROOT / "docs"


def _read(name: str) -> str:
    return (DOCS / name).read_text(encoding="utf-8")


def test_wire_md_is_the_generated_contract() -> None:
    stale = f"docs/wire.md is stale: regenerate it with `{docgen.WIRE_COMMAND}`"
    assert _read("wire.md") == docgen.wire_markdown(), stale


def test_scenarios_md_is_the_generated_format() -> None:
    assert _read("scenarios.md") == scenario_doc.scenarios_markdown(), (
        f"docs/scenarios.md is stale: regenerate it with `{scenario_doc.SCENARIOS_COMMAND}`"
    )


def test_every_topic_message_and_field_is_in_wire_md() -> None:
    text = _read("wire.md")
    for topic in topics.TOPICS.values():
        assert f"| `{topic.suffix}` | [{topic.message_type.__name__}]" in text, topic.name
        assert topic.name in topics.DIRECTIONS, f"topic {topic.name!r}: add who publishes / subscribes to DIRECTIONS"
    for cls in (*messages.MESSAGE_TYPES.values(), *messages.NESTED_TYPES.values()):
        assert f"### {cls.__name__}\n" in text, cls.__name__


class _Inner(msgspec.Struct):
    """Inner thing."""

    gain: float = 2.0


class _Probe(msgspec.Struct):
    """A probe: ``speed_mps`` the speed, m/s; ``inner`` its inner part."""

    speed_mps: Annotated[float, msgspec.Meta(ge=0.0, le=3.5)]
    mode: Annotated[str, msgspec.Meta(description="what it does")] = "idle"
    inner: _Inner | None = None
    samples: tuple[Annotated[int, msgspec.Meta(ge=1)], ...] = ()


def test_the_tables_follow_a_struct_change() -> None:
    """A new field shows up with its type, default, bounds and meaning (Meta description first, then the
    docstring), and a nested struct gets its own table: the generator is generic."""

    text = docgen.struct_tables([_Probe])
    assert "| `speed_mps` | float | required | [0, 3.5] | the speed, m/s |" in text, text
    assert '| `mode` | str | `"idle"` | — | what it does |' in text, text
    assert "| `inner` | [_Inner](#_inner) \\| null | `null` | — | its inner part |" in text, text
    assert "| `samples` | int[] | `[]` | each ≥ 1 | — |" in text, text
    assert "### _Inner\n\nInner thing.\n\n| field" in text and "| `gain` | float | `2.0` |" in text, text


def test_every_metric_key_is_documented() -> None:
    text = _read("scenarios.md")
    for key in (*metrics.METRIC_KEYS, *metrics.FLIP_KEYS):
        assert f"| `{key}` | " in text, f"metrics key {key!r} is not in docs/scenarios.md"


def test_docs_check_names_the_command_when_stale(tmp_path: Path) -> None:
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "wire.md").write_text("# old\n", encoding="utf-8")
    out = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "docs", "wire", "--check"],
        cwd=tmp_path, capture_output=True, text=True, timeout=120, env={"PYTHONPATH": str(ROOT), "PATH": ""},
    )  # fmt: skip
    assert out.returncode == 1, out
    assert "archer docs wire > docs/wire.md" in out.stderr, out.stderr
    ok = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "docs", "wire", "--check"], cwd=ROOT, capture_output=True, timeout=120
    )
    assert ok.returncode == 0, ok.stderr


# --------------------------------------------------------------------------- benchmarks


def _bench(*args: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "bench", *args, "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=600, check=True,
    )  # fmt: skip
    result: dict = json.loads(out.stdout)
    return result


def test_bench_mpc_and_loop_emit_the_documented_keys() -> None:
    for target, args in (("mpc", ("--updates", "5")), ("loop", ("--seconds", "0.5"))):
        always, _ = documented_bench_keys(target)
        assert set(_bench(target, *args)) == always, target


def _returned_keys(path: Path, func: str) -> set[str]:
    """The string keys of the dict literal ``func`` in ``path`` returns."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    fn = next(n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and n.name == func)
    ret = next(n for n in ast.walk(fn) if isinstance(n, ast.Return) and isinstance(n.value, ast.Dict))
    assert isinstance(ret.value, ast.Dict)
    return {k.value for k in ret.value.keys if isinstance(k, ast.Constant) and isinstance(k.value, str)}


def test_bench_hil_and_e2e_documented_keys_are_the_returned_ones() -> None:
    """hil and e2e take seconds of processes to run (tests/test_bench_cli.py runs hil): their keys are
    read from the dict their functions return, plus the two ``archer bench`` adds."""
    for target, path, func in (
        ("hil", ROOT / "deploy" / "commands" / "bench.py", "run_hil"),
        ("e2e", ROOT / "deploy" / "e2e_bench.py", "bench_e2e"),
    ):
        always, _ = documented_bench_keys(target)
        assert _returned_keys(path, func) | {"cpus", "idle"} == always, target


def test_every_bench_target_is_documented() -> None:
    from deploy.commands.bench import TARGETS

    text = _read("benchmarks.md")
    for target in TARGETS:
        assert f"### `{target}`" in text, target


# --------------------------------------------------------------------------- safety, architecture, README


def test_safety_md_names_every_state_and_fault_kind() -> None:
    text = _read("safety.md")
    for state in messages.SUPERVISOR_STATES:
        assert f"| `{state}` |" in text, state
    for kind in KINDS:
        assert f"| `{kind}` |" in text, kind


def test_the_docs_cite_in_repo_files_only() -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    for doc in ("wire.md", "safety.md", "scenarios.md", "benchmarks.md", "ARCHITECTURE.md"):
        assert f"docs/{doc}" in readme, doc
    for path in [ROOT / "README.md", *DOCS.glob("*.md")]:
        text = path.read_text(encoding="utf-8")
        assert "DESIGN.md" not in text, path
        for target in re.findall(r"\]\(([^)#:]+)(?:#[^)]*)?\)", text):
            assert (path.parent / target).exists(), f"{path.name}: link to {target} does not exist"
    assert "make up" in readme and "make test" in readme
