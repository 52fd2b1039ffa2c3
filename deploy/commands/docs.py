"""``archer docs <doc>``: print a reference doc generated from the code (``archer docs wire > docs/wire.md``).

``wire``: :func:`core.docgen.wire_markdown` (docs/wire.md); ``scenarios``:
:func:`sim.scenario_doc.scenarios_markdown` (docs/scenarios.md). ``--check`` prints nothing and exits 1
when the file in ``docs/`` differs from what the code generates (naming the command that regenerates it).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path


def _wire() -> str:
    from core.docgen import wire_markdown

    return wire_markdown()


def _scenarios() -> str:
    from sim.scenario_doc import scenarios_markdown

    return scenarios_markdown()


#: doc name → its generator; the file is ``docs/<name>.md``.
DOCS: dict[str, Callable[[], str]] = {"wire": _wire, "scenarios": _scenarios}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("docs", help="print a reference doc generated from the code (archer docs wire > docs/wire.md)")
    p.add_argument("doc", choices=tuple(DOCS), help="which doc")
    p.add_argument("--check", action="store_true", help="exit 1 if docs/<doc>.md differs from the generated text")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    text = DOCS[args.doc]()
    if not args.check:
        sys.stdout.write(text)
        return 0
    path = Path("docs") / f"{args.doc}.md"
    current = path.read_text(encoding="utf-8") if path.is_file() else ""
    if current != text:
        print(f"archer docs: {path} is stale: regenerate it with `archer docs {args.doc} > {path}`", file=sys.stderr)
        return 1
    return 0
