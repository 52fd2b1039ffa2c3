"""Secrets out of the config text a session file embeds (``archer.session``'s ``config:<path>`` entries).

What is a secret: the value of a key whose name (any component of a dotted TOML key, or the
TOML table it is in) is secret by :func:`is_secret_key` — it contains ``token``, ``password``,
``passwd``, ``secret``, ``passphrase``, ``credential``, ``private_key``, ``usrpwd`` or
``dictionary_file``, or ends with ``_key`` / ``_key_base64`` (``api_key``,
``listen_private_key``, Zenoh's inline ``*_base64`` keys). So ``operator_token``,
``transport.auth.usrpwd`` (the whole object: user, password, dictionary file), TLS private
keys and their paths go; certificates (``*_certificate``: public) stay. Any PEM private key
block (``-----BEGIN ... PRIVATE KEY-----``), under whatever key or in a comment, goes too.

How: the text is lexed (TOML or JSON5: strings, comments, nesting) and each secret value
(a string, a number, or a whole object / array) is replaced by ``"<redacted>"``
(:data:`REDACTED`), so the rest of the file — comments, layout — is kept byte for byte. An
empty string (``operator_token = ""``: "take it from the environment") is no secret and stays.
A TOML file is then parsed again: if a secret key still holds anything but the marker (a
syntax the lexer did not follow), the file is embedded instead as the JSON of its parsed,
redacted content, so a file is never lost whole and never embedded with a secret.
"""

from __future__ import annotations

import json
import re
import tomllib
from typing import Any

#: What a redacted value becomes (a quoted string in both TOML and JSON5).
REDACTED = "<redacted>"

_SECRET_PARTS = (
    "token",
    "password",
    "passwd",
    "secret",
    "passphrase",
    "credential",
    "private_key",
    "privatekey",
    "usrpwd",
    "dictionary_file",
)
_SECRET_SUFFIXES = ("_key", "_key_base64", "_key_file")
_PEM = re.compile(
    r"-----BEGIN [A-Z0-9 ]*PRIVATE KEY-----.*?(?:-----END [A-Z0-9 ]*PRIVATE KEY-----|(?=[\"'])|\Z)", re.DOTALL
)
_BARE = re.compile(r"[A-Za-z0-9_$-]+")
_WS = " \t\r\n"


def is_secret_key(name: str) -> bool:
    """Whether a config key named ``name`` holds a secret (see the module docstring); ``-`` counts as ``_``."""
    key = name.strip().lower().replace("-", "_")
    return any(p in key for p in _SECRET_PARTS) or key.endswith(_SECRET_SUFFIXES)


def redact_config(text: str, name: str) -> str:
    """``text`` of the config file ``name`` with its secrets replaced by :data:`REDACTED`.

    TOML when ``name`` ends with ``.toml``, else JSON5 (a superset of JSON).
    """
    is_toml = name.endswith(".toml")
    out = _PEM.sub(REDACTED, _Lexer(text, toml=is_toml).redact())
    if is_toml:
        return _checked_toml(text, out)
    return out


def redact_override(override: str) -> str:
    """A ``KEY=VALUE`` config override with the value redacted when the key (a dotted path) is secret."""
    key, sep, value = override.partition("=")
    if sep and any(is_secret_key(part) for part in key.split(".")) and value.strip() not in ("", '""', "''"):
        return f"{key}={REDACTED}"
    return _PEM.sub(REDACTED, override)


def _checked_toml(original: str, redacted: str) -> str:
    """``redacted`` when it parses and holds no secret; else the JSON of ``original`` parsed and redacted."""
    try:
        before = tomllib.loads(original)
    except tomllib.TOMLDecodeError:
        return redacted  # not TOML: the lexed redaction is all there is
    try:
        if not _holds_secret(tomllib.loads(redacted)):
            return redacted
    except tomllib.TOMLDecodeError:
        pass
    return (
        "# archer: this file's secrets could not be redacted in place; its parsed content, redacted, as JSON:\n"
        + json.dumps(_redact_tree(before), indent=2, default=str)
        + "\n"
    )


def _holds_secret(value: Any, secret: bool = False) -> bool:
    """Whether the parsed config ``value`` (under a secret key when ``secret``) still holds a secret."""
    if isinstance(value, dict):
        return any(_holds_secret(v, secret or is_secret_key(k)) for k, v in value.items())
    if isinstance(value, list):
        return any(_holds_secret(v, secret) for v in value)
    if isinstance(value, str):
        return value not in ("", REDACTED) if secret else _PEM.search(value) is not None
    return secret


def _redact_tree(value: Any, secret: bool = False) -> Any:
    """The parsed config ``value`` with every secret value replaced (as :meth:`_Lexer.redact` does in the text)."""
    if secret and value != "":
        return REDACTED
    if isinstance(value, dict):
        return {k: _redact_tree(v, is_secret_key(k)) for k, v in value.items()}
    if isinstance(value, list):
        return [_redact_tree(v) for v in value]
    if isinstance(value, str):
        return _PEM.sub(REDACTED, value)
    return value


class _Lexer:
    """Walks a TOML or JSON5 text once, replacing the value of every secret key (see :func:`redact_config`)."""

    def __init__(self, text: str, *, toml: bool) -> None:
        self.text = text
        self.toml = toml
        self.sep = "=" if toml else ":"
        self.pieces: list[str] = []
        self.copied = 0
        self.section_secret = False
        self.depth = 0

    def redact(self) -> str:
        text, i, n = self.text, 0, len(self.text)
        while i < n:
            c = text[i]
            if c in _WS:
                i += 1
            elif self._comment_at(i):
                i = self._skip_comment(i)
            elif self.toml and c == "[" and self.depth == 0 and self._line_start(i):
                i = self._header(i)
            elif c in "{[":
                self.depth += 1
                i += 1
            elif c in "}]":
                self.depth = max(0, self.depth - 1)
                i += 1
            elif c in "\"'" or _BARE.match(text, i):
                i = self._key_or_value(i)
            else:
                i += 1
        self.pieces.append(text[self.copied :])
        return "".join(self.pieces)

    # ---------------------------------------------------------------- tokens

    def _comment_at(self, i: int) -> bool:
        if self.toml:
            return self.text[i] == "#"
        return self.text.startswith(("//", "/*"), i)

    def _skip_comment(self, i: int) -> int:
        if self.text.startswith("/*", i):
            end = self.text.find("*/", i + 2)
            return len(self.text) if end < 0 else end + 2
        end = self.text.find("\n", i)
        return len(self.text) if end < 0 else end

    def _line_start(self, i: int) -> bool:
        j = i - 1
        while j >= 0 and self.text[j] in " \t":
            j -= 1
        return j < 0 or self.text[j] == "\n"

    def _string_end(self, i: int) -> int:
        """Index just past the string literal starting at ``i`` (TOML multi-line and literal strings included)."""
        text = self.text
        quote = text[i]
        if self.toml and text.startswith(quote * 3, i):
            end = text.find(quote * 3, i + 3)
            while end >= 0 and quote == '"' and _escaped(text, end):
                end = text.find(quote * 3, end + 1)
            if end < 0:
                return len(text)
            end += 3
            while end < len(text) and text[end] == quote:  # up to two quotes may close the content
                end += 1
            return end
        escapes = quote == '"' or not self.toml
        j = i + 1
        while j < len(text):
            ch = text[j]
            if ch == "\\" and escapes:
                j += 2
                continue
            if ch == quote:
                return j + 1
            if ch == "\n" and self.toml:
                return j
            j += 1
        return len(text)

    def _name_end(self, i: int) -> tuple[str, int]:
        """The key name (string or bare) starting at ``i`` and the index past it."""
        if self.text[i] in "\"'":
            end = self._string_end(i)
            return self.text[i + 1 : end - 1], end
        m = _BARE.match(self.text, i)
        assert m is not None
        return m.group(), m.end()

    def _skip_ws(self, i: int, *, newlines: bool) -> int:
        chars = _WS if newlines else " \t"
        while i < len(self.text) and self.text[i] in chars:
            i += 1
        return i

    # ---------------------------------------------------------------- structure

    def _header(self, i: int) -> int:
        """A TOML ``[table]`` / ``[[array]]`` header: is it (or a parent) secret?"""
        end = self.text.find("\n", i)
        end = len(self.text) if end < 0 else end
        j = i + 1 + (self.text.startswith("[[", i))
        parts: list[str] = []
        while j < end:
            j = self._skip_ws(j, newlines=False)
            if j >= end or self.text[j] == "]":
                break
            if self.text[j] == ".":
                j += 1
                continue
            if self.text[j] in "\"'" or _BARE.match(self.text, j):
                name, j = self._name_end(j)
                parts.append(name)
            else:
                break
        self.section_secret = any(is_secret_key(p) for p in parts)
        close = self.text.find("]", j)
        return end if close < 0 else close + 1 + (self.text.startswith("]]", close))

    def _key_or_value(self, i: int) -> int:
        """A key (then its value, redacted when secret) or a bare / string value."""
        parts: list[str] = []
        j = i
        while True:
            name, j = self._name_end(j)
            parts.append(name)
            k = self._skip_ws(j, newlines=not self.toml)
            if self.toml and k < len(self.text) and self.text[k] == ".":
                k = self._skip_ws(k + 1, newlines=False)
                if k < len(self.text) and (self.text[k] in "\"'" or _BARE.match(self.text, k)):
                    j = k
                    continue
            break
        if k >= len(self.text) or self.text[k] != self.sep:
            return j  # a value, not a key
        start = self._skip_ws(k + 1, newlines=not self.toml)
        secret = any(is_secret_key(p) for p in parts) or (self.toml and self.depth == 0 and self.section_secret)
        if not secret or start >= len(self.text):
            return k + 1
        end = self._value_end(start)
        literal = self.text[start:end]
        if literal in ('""', "''"):
            return end
        self.pieces.append(self.text[self.copied : start])
        self.pieces.append(f'"{REDACTED}"')
        self.copied = end
        return end

    def _value_end(self, i: int) -> int:
        """Index just past the value starting at ``i``: a string, a balanced object / array, or a scalar."""
        text = self.text
        if text[i] in "\"'":
            return self._string_end(i)
        if text[i] in "{[":
            depth, j = 0, i
            while j < len(text):
                ch = text[j]
                if ch in "\"'":
                    j = self._string_end(j)
                    continue
                if self._comment_at(j):
                    j = self._skip_comment(j)
                    continue
                if ch in "{[":
                    depth += 1
                elif ch in "}]":
                    depth -= 1
                    if depth == 0:
                        return j + 1
                j += 1
            return len(text)
        j = i
        while j < len(text) and text[j] not in ",}]\n" and not self._comment_at(j):
            j += 1
        while j > i and text[j - 1] in " \t\r":
            j -= 1
        return j


def _escaped(text: str, i: int) -> bool:
    """The character at ``i`` is preceded by an odd number of backslashes."""
    n = 0
    while i - 1 - n >= 0 and text[i - 1 - n] == "\\":
        n += 1
    return n % 2 == 1
