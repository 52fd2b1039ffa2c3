"""Validated operator fields: text the operator types, parsed here, sent only when every field is valid.

Viser's number input (Mantine's) edits what is typed: it drops characters it does not
expect, so ``1e3`` becomes ``13`` and ``abc`` an empty field that still holds the previous
value. The dashboard therefore uses text inputs and parses them itself:
:meth:`FieldSpec.parse` accepts a finite decimal (``1e3`` is 1000) inside the field's
bounds and names the field, the text and the range otherwise. The bounds come from the
service's own checks (:class:`Workspace` from ``configs/service.toml`` ``[setpoints]``,
the trajectory limits of :mod:`core.messages` and :mod:`core.feasibility`), so a value
the dashboard accepts is not refused for its range by the service.

:class:`FieldSet` ties a group of text inputs to the buttons that send them: on every
edit each field is parsed, a bad one is marked (its label says why), every bad field is
listed in the group's note, and the group's buttons are disabled until all are valid.
What is sent is what :meth:`FieldSet.values` parsed from the displayed text.
"""

from __future__ import annotations

import html
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from core.feasibility import FLIP_AT_MAX_S, TRAJECTORY_PERIOD_MIN_S
from core.messages import TRAJECTORY_HEIGHT_MAX_M, TRAJECTORY_SIZE_MAX_M

#: Prefix of a field's label while its text is invalid.
INVALID_MARK = "⚠ "


def _fmt(v: float) -> str:
    return f"{v:g}"


@dataclass(frozen=True)
class FieldSpec:
    """A numeric field: ``name`` (with its unit, e.g. ``x (m)``), valid in ``[lo, hi]``
    (``lo`` excluded when ``lo_open``; ``hi`` may be ``inf``)."""

    name: str
    lo: float
    hi: float
    lo_open: bool = False

    @property
    def bounds(self) -> str:
        """The valid range as text: ``[-5, 5]``, ``(0, 10]``, ``≥ 1.64``."""
        if math.isinf(self.hi):
            return f"{'>' if self.lo_open else '≥'} {_fmt(self.lo)}"
        return f"{'(' if self.lo_open else '['}{_fmt(self.lo)}, {_fmt(self.hi)}]"

    @property
    def label(self) -> str:
        """The field's label: its name and range (what the operator sees next to the input)."""
        return f"{self.name} {self.bounds}"

    def parse(self, text: str) -> tuple[float | None, str | None]:
        """``(value, None)`` for valid ``text``, else ``(None, why)`` naming the field, the text and the range."""
        stripped = text.strip()
        if not stripped:
            return None, f"{self.name}: empty; enter a number in {self.bounds}"
        try:
            value = float(stripped)
        except ValueError:
            return None, f"{self.name}: {stripped!r} is not a number; enter a number in {self.bounds}"
        if not math.isfinite(value):
            return None, f"{self.name}: {stripped!r} is not finite; enter a number in {self.bounds}"
        low_ok = value > self.lo if self.lo_open else value >= self.lo
        if not (low_ok and value <= self.hi):
            return None, f"{self.name} = {value:g} is outside {self.bounds}"
        return value, None


@dataclass(frozen=True)
class Workspace:
    """The box setpoints must stay in, world m (``configs/service.toml`` ``[setpoints]``, what the service enforces)."""

    x: tuple[float, float]
    y: tuple[float, float]

    @classmethod
    def from_service_settings(cls) -> Workspace:
        """The workspace of ``configs/service.toml`` (through :func:`service.settings.load_service_settings`)."""
        from service.settings import load_service_settings

        sp = load_service_settings().setpoints
        (x_lo, x_hi), (y_lo, y_hi) = sp.workspace_x, sp.workspace_y
        return cls(x=(float(x_lo), float(x_hi)), y=(float(y_lo), float(y_hi)))

    def refusal(self, x: float, y: float, reach: float = 0.0) -> str | None:
        """Why a target at ``(x, y)`` m (a trajectory reaching ``reach`` m about it) leaves the box, else None."""
        for axis, value, (lo, hi) in (("x", x, self.x), ("y", y, self.y)):
            if not (lo <= value - reach and value + reach <= hi):
                what = f"{axis} = {value:.2f} m" + (f" ± {reach:g} m" if reach else "")
                return f"{what} is outside the workspace [{_fmt(lo)}, {_fmt(hi)}] m (configs/service.toml)"
        return None


def operator_fields(workspace: Workspace) -> dict[str, FieldSpec]:
    """The operator's fields by key: target ``x`` / ``y`` (the workspace), trajectory ``size`` / ``period``,
    flip ``at`` / ``height`` (the service's trajectory checks)."""
    return {
        "x": FieldSpec("x (m)", *workspace.x),
        "y": FieldSpec("y (m)", *workspace.y),
        "size": FieldSpec("size (m)", 0.0, TRAJECTORY_SIZE_MAX_M, lo_open=True),
        "period": FieldSpec("period (s)", round(TRAJECTORY_PERIOD_MIN_S, 2), math.inf),
        "at": FieldSpec("flip at (s)", 0.0, FLIP_AT_MAX_S),
        "height": FieldSpec("flip height (m)", 0.0, TRAJECTORY_HEIGHT_MAX_M),
    }


def parse_fields(specs: Mapping[str, FieldSpec], texts: Mapping[str, str]) -> tuple[dict[str, float], dict[str, str]]:
    """Every field of ``texts`` parsed: ``(values, errors)`` by key; every bad field is in ``errors``."""
    values: dict[str, float] = {}
    errors: dict[str, str] = {}
    for key, text in texts.items():
        value, error = specs[key].parse(text)
        if error is not None:
            errors[key] = error
        elif value is not None:
            values[key] = value
    return values, errors


class FieldSet:
    """Text inputs (``handles`` by key, labelled from ``specs``) gating ``buttons``; ``note`` lists the errors.

    ``extra`` (optional) returns more problems (e.g. the workspace box of the parsed values) once every
    field parses. ``enabled`` says whether the controls are unlocked (the operator's).
    """

    def __init__(
        self,
        specs: Mapping[str, FieldSpec],
        handles: Mapping[str, Any],
        buttons: Iterable[Any],
        note: Any,
        extra: Callable[[dict[str, float]], list[str]] | None = None,
    ) -> None:
        self.specs = dict(specs)
        self.handles = dict(handles)
        self.buttons = list(buttons)
        self.note = note
        self.extra = extra
        self.enabled = False
        for handle in self.handles.values():
            handle.on_update(lambda _: self.refresh())

    def texts(self) -> dict[str, str]:
        return {key: str(h.value) for key, h in self.handles.items()}

    def check(self) -> tuple[dict[str, float], list[str]]:
        """The parsed values and every problem (each bad field, then the extra checks)."""
        values, errors = parse_fields(self.specs, self.texts())
        problems = list(errors.values())
        if not problems and self.extra is not None:
            problems = self.extra(values)
        return values, problems

    def values(self) -> tuple[dict[str, float] | None, list[str]]:
        """``(values, [])`` when every field is valid, else ``(None, problems)``."""
        values, problems = self.check()
        return (None if problems else values), problems

    def refresh(self) -> list[str]:
        """Mark the bad fields, list every problem in the note, enable the buttons only when there is none."""
        _, errors = parse_fields(self.specs, self.texts())
        for key, handle in self.handles.items():
            label = (INVALID_MARK if key in errors else "") + self.specs[key].label
            if handle.label != label:
                handle.label = label
        _, problems = self.check()
        text = "" if not problems else "\n".join(f"- **invalid**: {html.escape(p)}" for p in problems)
        if self.note.content != text:
            self.note.content = text
        for button in self.buttons:
            disabled = not self.enabled or bool(problems)
            if button.disabled != disabled:
                button.disabled = disabled
        return problems
