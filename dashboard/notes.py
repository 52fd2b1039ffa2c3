"""Operator notes and markers: what the Operator tab's "Add note" / "Mark" put on ``operator/notes``.

A note carries free text (required, at most :data:`core.messages.TEXT_MAX` characters); a marker marks
a moment (its text optional). Both carry the robot time of the newest state the dashboard has, the
UTC wall time and the operator's name; the recorder records them and ``archer log report`` lists them.
"""

from __future__ import annotations

import datetime

from core.errors import WireError
from core.messages import OPERATOR_NOTE_KINDS, TEXT_MAX, OperatorNote


def build_note(kind: str, text: str, *, operator: str, robot_t: float, seq: int) -> OperatorNote | str:
    """The :class:`OperatorNote` to publish, or why not (a message naming the problem and the fix)."""
    if kind not in OPERATOR_NOTE_KINDS:
        return f"unknown note kind {kind!r}; have {list(OPERATOR_NOTE_KINDS)}"
    text = text.strip()
    if len(text) > TEXT_MAX:
        return f"note of {len(text)} characters: at most {TEXT_MAX}; shorten it"
    if kind == "note" and not text:
        return "empty note: type the note first (Mark needs no text)"
    wall = datetime.datetime.now(datetime.UTC).isoformat(timespec="milliseconds")
    try:
        return OperatorNote(seq=seq, t=robot_t, wall_time_utc=wall, operator=operator, kind=kind, text=text)  # type: ignore[arg-type]  # kind checked above
    except WireError as exc:
        return f"note not valid: {exc}"
