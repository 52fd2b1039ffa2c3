"""Errors of the simulated motor bus (``hil``)."""

from __future__ import annotations

from core.errors import CoreError


class HilError(CoreError):
    """Root of every error raised by ``hil``."""


class ProtocolError(HilError, ValueError):
    """A socketcand protocol line is malformed or not allowed in the client's state."""


class ObjectDictionaryError(HilError):
    """The EDS file or a drive's object dictionary is inconsistent."""
