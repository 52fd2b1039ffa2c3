"""Reference tables of msgspec structs, generated from the code (``archer docs``; docs/wire.md, docs/scenarios.md).

:func:`struct_tables` renders one Markdown table per struct, a row per field: its JSON name, its
type as JSON sees it (``float[3]`` a 3-array, ``T[]`` an array of any length, ``{str: T}`` an
object, a struct name links to that struct's table), its default (``required`` when it has
none), its bounds (the field's ``msgspec.Meta`` constraints: ``≥ 0``, ``(0, 10]``, ``each in
[-1000, 1000]``) and its meaning. The meaning is the field's ``Meta(description=...)`` when it
has one, else the phrase of the struct's docstring (or a base's) that follows the field's name in
double back-quotes, up to the next field or the end of the sentence (``position`` torso [x, y, z]
world m;). Structs reached through fields are rendered too (each once), after the ones asked for;
a struct with exactly the fields of one already rendered refers to it.

:func:`wire_markdown` is docs/wire.md: the key expressions of :data:`core.topics.TOPICS` (with
:data:`core.topics.DIRECTIONS`), the command queryables and liveliness tokens, the conventions of
:mod:`core.messages`, then every message's table. Only msgspec and core are imported, so every
layer may use it. Output is deterministic (the code's order, no dates).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from typing import Any

import msgspec
from msgspec import inspect as mi

#: The command that regenerates docs/wire.md (named by the test that checks it).
WIRE_COMMAND = "archer docs wire > docs/wire.md"

_ROLE = re.compile(r":(?:class|data|func|meth|attr|mod|exc):`~?([^`]+)`")
_SPACE = re.compile(r"\s+")


def plain(text: str) -> str:
    """Docstring text as Markdown: Sphinx roles become code spans, ``x`` stays (CommonMark reads it as code)."""
    return _ROLE.sub(lambda m: f"`{m.group(1).rsplit('.', 1)[-1]}`", text)


def _num(x: float | int) -> str:
    return repr(x) if isinstance(x, float) and not float(x).is_integer() else str(int(x))


def _bare(t: mi.Type) -> mi.Type:
    """``t`` without a ``Metadata`` wrapper (a ``Meta`` with a description but no constraint)."""
    return _bare(t.type) if isinstance(t, mi.Metadata) else t


def _bounds(t: mi.Type) -> str:
    """``≥ 0``, ``[lo, hi]``, ``(lo, hi]``, ``length ≥ 1``, ``pattern …`` of one scalar type ('' if none)."""
    t = _bare(t)
    if isinstance(t, (mi.FloatType, mi.IntType)):
        lo = (f"[{_num(t.ge)}", t.ge) if t.ge is not None else (f"({_num(t.gt)}", t.gt) if t.gt is not None else None
        hi = (f"{_num(t.le)}]", t.le) if t.le is not None else (f"{_num(t.lt)})", t.lt) if t.lt is not None else None
        if lo and hi:
            return f"{lo[0]}, {hi[0]}"
        if lo:
            return ("≥ " if t.ge is not None else "> ") + _num(lo[1])
        if hi:
            return ("≤ " if t.le is not None else "< ") + _num(hi[1])
        return ""
    if isinstance(t, mi.StrType):
        parts = []
        if t.min_length is not None:
            parts.append(f"length ≥ {t.min_length}")
        if t.max_length is not None:
            parts.append(f"length ≤ {t.max_length}")
        if t.pattern is not None:
            parts.append(f"pattern `{t.pattern}`")
        return ", ".join(parts)
    return ""


def _item_bounds(t: mi.Type) -> str:
    """Bounds of a field: its own, or ``each in …`` for the items of an array or the values of an object."""
    t = _bare(t)
    own = _bounds(t)
    if own:
        return own
    if isinstance(t, mi.TupleType) and t.item_types:
        inner = {_item_bounds(i) for i in t.item_types}
        if len(inner) == 1 and (b := inner.pop()):
            return f"each {b}" if not b.startswith(("[", "(")) else f"each in {b}"
    if isinstance(t, mi.VarTupleType | mi.ListType | mi.DictType):
        item = t.value_type if isinstance(t, mi.DictType) else t.item_type
        b = _item_bounds(item)
        if b.startswith("each"):
            return b
        if b:
            return f"each in {b}" if b.startswith(("[", "(")) else f"each {b}"
    if isinstance(t, mi.UnionType):
        return "; ".join(b for b in (_item_bounds(u) for u in t.types) if b)
    return ""


def type_name(t: mi.Type) -> str:
    """The JSON type of ``t`` in the tables' notation (module docstring)."""
    t = _bare(t)
    if isinstance(t, mi.FloatType):
        return "float"
    if isinstance(t, mi.IntType):
        return "int"
    if isinstance(t, mi.BoolType):
        return "bool"
    if isinstance(t, mi.StrType):
        return "str"
    if isinstance(t, mi.NoneType):
        return "null"
    if isinstance(t, mi.LiteralType):
        return " \\| ".join(f'"{v}"' if isinstance(v, str) else str(v) for v in t.values)
    if isinstance(t, mi.StructType):
        return f"[{t.cls.__name__}](#{t.cls.__name__.lower()})"
    if isinstance(t, mi.TupleType):
        names = [type_name(i) for i in t.item_types]
        if names and len(set(names)) == 1:
            return f"{names[0]}[{len(names)}]"
        return "[" + ", ".join(names) + "]"
    if isinstance(t, mi.VarTupleType | mi.ListType):
        inner = type_name(t.item_type)
        return f"({inner})[]" if " " in inner else f"{inner}[]"
    if isinstance(t, mi.DictType):
        return f"{{{type_name(t.key_type)}: {type_name(t.value_type)}}}"
    if isinstance(t, mi.UnionType):
        return " \\| ".join(type_name(u) for u in t.types)
    return type(t).__name__.removesuffix("Type").lower()


def _nested_structs(t: mi.Type) -> list[type[msgspec.Struct]]:
    t = _bare(t)
    if isinstance(t, mi.StructType):
        return [t.cls]
    children: Iterable[mi.Type] = ()
    if isinstance(t, mi.TupleType):
        children = t.item_types
    elif isinstance(t, mi.VarTupleType | mi.ListType):
        children = (t.item_type,)
    elif isinstance(t, mi.DictType):
        children = (t.key_type, t.value_type)
    elif isinstance(t, mi.UnionType):
        children = t.types
    return [c for child in children for c in _nested_structs(child)]


def default_text(field: mi.Field) -> str:
    """The field's default as JSON (``required`` when it has none)."""
    if field.required:
        return "required"
    value = field.default_factory() if field.default is msgspec.NODEFAULT else field.default
    if isinstance(value, msgspec.Struct):
        return "its defaults"
    return f"`{msgspec.json.encode(value).decode()}`"


def _docs(cls: type) -> list[str]:
    """The docstrings of ``cls`` and its bases, own first, whitespace collapsed."""
    out = []
    for base in cls.__mro__:
        doc = base.__dict__.get("__doc__")
        if doc and base not in (msgspec.Struct, object):
            out.append(_SPACE.sub(" ", doc).strip())
    return out


_SENTENCE_END = re.compile(r"(?<!e\.g)(?<!i\.e)\.(?:\s+(?=[A-Z`(])|$)")
_CONNECTOR = re.compile(r"(?:[\s;,/:]|(?<!\.)\.|\band the\b|\band\b)+$")


def _is_definition(doc: str, at: int) -> bool:
    """Whether the ``name`` at ``at`` starts a field's phrase (after a start, ``;:,(.`` or "and the"),
    not a reference inside another field's phrase ("s after ``t0``")."""
    before = doc[:at].rstrip()
    return not before or before[-1] in ";:,(.=" or before.endswith(("and the", "/"))


def _definitions(doc: str, names: Sequence[str]) -> list[tuple[int, int, str]]:
    """``(start, end, name)`` of every defining occurrence of a field name in ``doc``, in order (every
    occurrence when none looks like a definition: "torso ``position`` world m, ``rpy`` rad")."""
    pattern = re.compile("``(" + "|".join(re.escape(n) for n in names) + ")``")
    found = [(m.start(), m.end(), m.group(1)) for m in pattern.finditer(doc)]
    defs = [d for d in found if _is_definition(doc, d[0])]
    return defs or found


def _unwrap(text: str) -> str:
    """``(a, b)`` → ``a, b`` when the first parenthesis closes at the end."""
    if not (text.startswith("(") and text.endswith(")")):
        return text
    depth = 0
    for i, ch in enumerate(text):
        depth += (ch == "(") - (ch == ")")
        if depth == 0:
            return text[1:-1] if i == len(text) - 1 else text
    return text


def _clause(text: str) -> str:
    """``text`` up to its first ``;`` outside brackets or an RST table's ``===`` rule."""
    depth = 0
    for i, ch in enumerate(text):
        depth += (ch in "([{") - (ch in ")]}")
        if (ch == ";" and depth <= 0) or text.startswith(" ===", i):
            return text[:i]
    return text


def field_meaning(cls: type[msgspec.Struct], name: str, names: Sequence[str]) -> str:
    """What field ``name`` of ``cls`` means: its Meta description, else its docstring phrase ('' if none)."""
    for f in msgspec.structs.fields(cls):
        if f.name == name and (desc := _meta_description(f.type)):
            return desc
    for doc in _docs(cls):
        defs = _definitions(doc, names)
        for i, (_, end, found) in enumerate(defs):
            if found != name:
                continue
            stop = defs[i + 1][0] if i + 1 < len(defs) else len(doc)
            sentence = _SENTENCE_END.search(doc, end, stop)
            text = _CONNECTOR.sub("", _clause(doc[end : sentence.start() if sentence else stop])).strip()
            if not text and i + 1 < len(defs) and doc[end:stop].strip() == "/":
                return field_meaning(cls, defs[i + 1][2], names)  # "``a`` / ``b`` meaning": a shares b's
            return plain(_unwrap(text).removeprefix("is ").strip())
    return ""


def _meta_description(annotation: Any) -> str:
    for meta in getattr(annotation, "__metadata__", ()):
        if isinstance(meta, msgspec.Meta) and meta.description:
            return meta.description
    return ""


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ") or "—"


def struct_table(cls: type[msgspec.Struct]) -> str:
    """The Markdown table of one struct's fields (module docstring)."""
    info = mi.type_info(cls)
    assert isinstance(info, mi.StructType)
    names = [f.name for f in info.fields]
    rows = ["| field | type | default | bounds | meaning |", "|---|---|---|---|---|"]
    for f in info.fields:
        meaning = field_meaning(cls, f.name, names)
        bounds = _item_bounds(f.type)
        rows.append(
            f"| `{f.encode_name}` | {type_name(f.type)} | {default_text(f)} | {_cell(bounds)} | {_cell(meaning)} |"
        )
    return "\n".join(rows)


def _signature(cls: type[msgspec.Struct]) -> tuple[tuple[str, str, str], ...]:
    info = mi.type_info(cls)
    assert isinstance(info, mi.StructType)
    return tuple((f.name, type_name(f.type), default_text(f)) for f in info.fields)


def struct_tables(structs: Iterable[type[msgspec.Struct]], *, level: str = "###") -> str:
    """A section per struct (heading, the docstring's first paragraph, the table), nested structs after."""
    queue = list(structs)
    done: list[type[msgspec.Struct]] = []
    sections = []
    while queue:
        cls = queue.pop(0)
        if cls in done:
            continue
        done.append(cls)
        doc = (cls.__doc__ or "").strip().split("\n\n", 1)[0]
        head = f"{level} {cls.__name__}\n\n{plain(_SPACE.sub(' ', doc))}\n\n" if doc else f"{level} {cls.__name__}\n\n"
        same = next((d for d in done[:-1] if _signature(d) == _signature(cls)), None)
        if same is not None:
            sections.append(f"{head}Fields: as [{same.__name__}](#{same.__name__.lower()}).")
            continue
        sections.append(head + struct_table(cls))
        info = mi.type_info(cls)
        assert isinstance(info, mi.StructType)
        queue.extend(n for f in info.fields for n in _nested_structs(f.type) if n not in done)
    return "\n\n".join(sections) + "\n"


def wire_markdown() -> str:
    """docs/wire.md (module docstring)."""
    from core import messages, topics

    rows = ["| key | message | from → to | rate | congestion |", "|---|---|---|---|---|"]
    for topic in topics.TOPICS.values():
        origin, to = topics.DIRECTIONS.get(topic.name, ("", ""))
        rate = f"{_num(topic.rate_hz)} Hz" if topic.rate_hz is not None else "on change / every update"
        cc = "DROP (latest wins)" if topic.congestion == "drop" else "BLOCK (never dropped)"
        cc += f", priority {topics.PRIORITY_NAMES[topic.congestion]}"
        msg = topic.message_type.__name__
        rows.append(f"| `{topic.suffix}` | [{msg}](#{msg.lower()}) | {_cell(origin)} → {_cell(to)} | {rate} | {cc} |")
    verbs = ", ".join(f"`{v}`" for v in topics.COMMAND_VERBS)
    req, rep = topics.COMMAND_REQUEST_TYPE.__name__, topics.COMMAND_REPLY_TYPE.__name__
    on_topics = [t.message_type for t in topics.TOPICS.values()]
    order = [*on_topics, *messages.MESSAGE_TYPES.values(), *messages.NESTED_TYPES.values()]
    return f"""# Wire contract

<!-- Generated by `{WIRE_COMMAND}` from core/topics.py and core/messages.py: do not edit by hand. -->

Every process talks over Zenoh only. Every key lives under `{topics.KEY_ROOT}/<robot_id>/` (robot id
1–{topics.NAME_MAX_LENGTH} characters of `[a-z0-9_-]`, default `{topics.DEFAULT_ROBOT_ID}`). Local processes meet at
`{topics.DEFAULT_ZENOH_ENDPOINT}` (`configs/zenoh/local.json5`; `--zenoh-config FILE` or
`{topics.ZENOH_CONFIG_ENV}` replaces it).

## Keys

{chr(10).join(rows)}
| `cmd/<verb>` | [{req}](#{req.lower()}) → [{rep}](#{rep.lower()}) | client → queryable | on demand | — |
| `alive/<process>` | liveliness token | each process → all | while alive | — |

Command verbs: {verbs}.

## Conventions

{plain(messages.__doc__ or "").strip()}

## Messages

{struct_tables(order)}"""
