"""Wire messages of commands: ``cmd/*`` requests and replies, injected faults, operator notes
(:mod:`core.messages` re-exports them).
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from core.wire_base import (
    ENTRIES_MAX,
    UINT32_MAX,
    Message,
    Name,
    NonEmptyStr,
    NonNeg,
    PathText,
    Probability,
    Text,
    WireStruct,
    _fail,
    _finite,
    _finite_values,
    _int_range,
    _nonneg,
    _range,
)

# --------------------------------------------------------------------------- commands


class FaultSpec(WireStruct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """A fault to inject (``cmd/inject_fault``).

    ``kind`` fault name (interpreted by the HIL bus / twin); ``node`` CANopen
    node id (0 = not node-specific); ``code`` e.g. an EMCY code; ``probability``
    per-opportunity probability in [0, 1]; ``duration`` s (0 = one shot /
    until reset).
    """

    kind: NonEmptyStr
    node: Annotated[int, msgspec.Meta(ge=0, le=127)] = 0
    code: Annotated[int, msgspec.Meta(ge=0, le=UINT32_MAX)] = 0
    probability: Probability = 1.0
    duration: NonNeg = 0.0

    def __post_init__(self) -> None:
        if not self.kind:
            raise _fail("$.kind", "must not be empty")
        _int_range("$.node", self.node, 0, 127)
        _int_range("$.code", self.code, 0, UINT32_MAX)
        _finite("$.probability", self.probability)
        _range("$.probability", self.probability, 0.0, 1.0)
        _nonneg("$.duration", self.duration)


class CommandRequest(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """The payload of a ``cmd/<verb>`` query (every field optional).

    ``operator`` who asks (recorded, not trusted); ``reason`` free text recorded with
    the transition; ``params`` name → value for ``set_params``; ``fault`` for
    ``inject_fault``; ``override_preflight`` (``arm`` on a lowlevel that requires a preflight):
    the operator's written reason to arm without a passing one, recorded with the transition.
    ``token`` is deprecated: ignored and never sent (old payloads still decode). Authorization is
    the Zenoh identity of the caller (its role's certificate and the ACL of ``deploy/acl.py``);
    the dashboard's operator token gates browsers at the dashboard and never travels on the wire.
    """

    operator: Name = ""
    token: PathText = ""
    reason: Text = ""
    params: Annotated[dict[Name, float], msgspec.Meta(max_length=ENTRIES_MAX)] = {}
    fault: FaultSpec | None = None
    override_preflight: Text = ""

    def __post_init__(self) -> None:
        super().__post_init__()
        _finite_values("$.params", self.params)


class CommandReply(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """The reply to a ``cmd/<verb>`` query.

    ``ok``; ``error`` why not; ``state`` the supervisor state after the
    command; ``detail`` extra name → value.
    """

    ok: bool
    error: Text = ""
    state: Name = ""
    detail: Annotated[dict[Name, Text | float | int | bool], msgspec.Meta(max_length=ENTRIES_MAX)] = {}

    def __post_init__(self) -> None:
        super().__post_init__()
        _finite_values("$.detail", self.detail)


#: Kinds of :class:`OperatorNote`: a free note, or a marker (a moment worth finding in the session).
OPERATOR_NOTE_KINDS = ("note", "marker")
OperatorNoteKind = Literal["note", "marker"]


class OperatorNote(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """A note or marker an operator put into the session (key ``archer/<robot>/operator/notes``; recorded).

    ``t`` the robot time (s) of the newest state the sender had; ``wall_time_utc`` ISO 8601 UTC time it
    was sent; ``operator`` who (as the dashboard knows them: not authenticated); ``kind`` "note" |
    "marker"; ``text`` free text (at most :data:`TEXT_MAX` characters; a note needs one, a marker may
    be empty). Shown escaped, like every wire string.
    """

    wall_time_utc: Name
    operator: Name = ""
    kind: OperatorNoteKind
    text: Text = ""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.kind not in OPERATOR_NOTE_KINDS:
            raise _fail("$.kind", f"must be one of {list(OPERATOR_NOTE_KINDS)}, got {self.kind!r}")
        if self.kind == "note" and not self.text.strip():
            raise _fail("$.text", "a note must not be empty (a marker may be)")
