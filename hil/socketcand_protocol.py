"""The socketcand protocol (rawmode subset), pure functions: parse and format ``< … >`` elements.

- server → client on connect ``< hi >``; client ``< open CHANNEL >`` → ``< ok >``; client
  ``< rawmode >`` → ``< ok >``; ``< echo >`` → ``< echo >``;
- client → server ``< send ID DLC B0 B1 … >`` (hex; 1–3 id digits = 11-bit, 4–8 = 29-bit);
- server → client ``< frame ID SEC.USEC HEXDATA >`` (3 id digits for 11-bit, 8 for 29-bit)
  and ``< error CLASS SEC.USEC >`` for error frames.

:func:`parse_line` turns one element into a :data:`Command`, :func:`format_frame` and
:func:`format_send` produce the server's and the client's elements, :class:`LineSplitter` cuts a
TCP byte stream into elements. The server is :mod:`hil.socketcand`.
"""

from __future__ import annotations

from dataclasses import dataclass

import can

from hil.errors import ProtocolError

#: Longest protocol element accepted (a full ``< send 1FFFFFFF 8 ff … >`` is 44 characters).
MAX_ELEMENT = 200


@dataclass(frozen=True)
class Open:
    """``< open CHANNEL >``."""

    channel: str


@dataclass(frozen=True)
class Mode:
    """``< rawmode >``, ``< bcmmode >``, ``< controlmode >``, ``< isotpmode >``."""

    name: str


@dataclass(frozen=True)
class Echo:
    """``< echo >`` (keep-alive)."""


@dataclass(frozen=True)
class Send:
    """``< send ID DLC DATA… >``: a frame to put on the bus."""

    message: can.Message


Command = Open | Mode | Echo | Send

_MODES = ("rawmode", "bcmmode", "controlmode", "isotpmode")


def _hex(token: str, what: str) -> int:
    try:
        return int(token, 16)
    except ValueError as exc:
        raise ProtocolError(f"{what} {token!r} is not hexadecimal") from exc


def parse_line(line: bytes) -> Command:
    """Parse one ``< … >`` element into a command; raises :class:`ProtocolError` if malformed."""
    try:
        text = line.decode("ascii").strip()
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"non-ASCII element {line[:40]!r}") from exc
    if not (text.startswith("<") and text.endswith(">")):
        raise ProtocolError(f"element {text[:40]!r} is not enclosed in < >")
    tokens = text[1:-1].split()
    if not tokens:
        raise ProtocolError("empty element")
    verb, args = tokens[0], tokens[1:]
    if verb == "open":
        if len(args) != 1:
            raise ProtocolError(f"open takes one channel name, got {args}")
        return Open(args[0])
    if verb in _MODES:
        if args:
            raise ProtocolError(f"{verb} takes no argument, got {args}")
        return Mode(verb)
    if verb == "echo":
        return Echo()
    if verb == "send":
        return Send(_parse_send(args))
    raise ProtocolError(f"unknown command {verb!r}")


def _parse_send(args: list[str]) -> can.Message:
    if len(args) < 2:
        raise ProtocolError(f"send needs an id and a dlc, got {args}")
    id_token, dlc_token, data_tokens = args[0], args[1], args[2:]
    if not 1 <= len(id_token) <= 8:
        raise ProtocolError(f"can id {id_token!r} must have 1..8 hex digits")
    can_id = _hex(id_token, "can id")
    extended = len(id_token) > 3
    if (not extended and can_id > 0x7FF) or can_id > 0x1FFF_FFFF:
        raise ProtocolError(f"can id {id_token} out of range for a {'29' if extended else '11'}-bit id")
    dlc = _hex(dlc_token, "dlc")
    if dlc > 8:
        raise ProtocolError(f"dlc {dlc} > 8")
    if len(data_tokens) != dlc:
        raise ProtocolError(f"dlc {dlc} but {len(data_tokens)} data bytes")
    data = bytearray()
    for token in data_tokens:
        if not 1 <= len(token) <= 2:
            raise ProtocolError(f"data byte {token!r} must have 1..2 hex digits")
        data.append(_hex(token, "data byte"))
    return can.Message(arbitration_id=can_id, is_extended_id=extended, dlc=dlc, data=data)


def _stamp(timestamp: float) -> str:
    seconds = int(timestamp)
    micros = round((timestamp - seconds) * 1e6)
    if micros >= 1_000_000:
        seconds, micros = seconds + 1, micros - 1_000_000
    return f"{seconds}.{micros:06d}"


def format_frame(msg: can.Message) -> bytes:
    """The server → client element for ``msg`` (``< frame … >`` or ``< error … >``).

    An empty payload keeps the two spaces python-can's parser needs (``< frame 123 t  >``).
    """
    stamp = _stamp(msg.timestamp)
    if msg.is_error_frame:
        return f"< error {msg.arbitration_id & 0x1FFF_FFFF:03X} {stamp} >".encode("ascii")
    can_id = f"{msg.arbitration_id & 0x1FFF_FFFF:08X}" if msg.is_extended_id else f"{msg.arbitration_id & 0x7FF:03X}"
    data = bytes(msg.data[: msg.dlc]).hex().upper()
    return f"< frame {can_id} {stamp} {data} >".encode("ascii")


def format_send(msg: can.Message) -> bytes:
    """The client → server element for ``msg`` (what python-can's socketcand client sends)."""
    can_id = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    data = " ".join(f"{b:x}" for b in msg.data[: msg.dlc])
    return f"< send {can_id} {msg.dlc:X} {data} >".encode("ascii")


class LineSplitter:
    """Splits a TCP byte stream into ``< … >`` elements.

    Bytes outside elements, an element interrupted by a new ``<``, and elements longer than
    ``max_element`` are discarded; :attr:`discarded` counts the discarded chunks.
    """

    def __init__(self, max_element: int = MAX_ELEMENT):
        self.max_element = max_element
        self.discarded = 0
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        """Append ``data``; return the complete elements it finishes, in order."""
        buf = self._buffer
        buf.extend(data)
        elements: list[bytes] = []
        while buf:
            start = buf.find(b"<")
            if start < 0:
                if buf.strip():
                    self.discarded += 1
                buf.clear()
                break
            if start and buf[:start].strip():
                self.discarded += 1
            del buf[:start]
            end = buf.find(b">")
            restart = buf.find(b"<", 1)
            if 0 <= restart and (end < 0 or restart < end):
                self.discarded += 1
                del buf[:restart]
                continue
            if end < 0:
                if len(buf) > self.max_element:
                    self.discarded += 1
                    buf.clear()
                break
            elements.append(bytes(buf[: end + 1]))
            del buf[: end + 1]
        return elements
