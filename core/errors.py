"""The root exception of the `core` package and its specific kinds."""

from __future__ import annotations


class CoreError(Exception):
    """Root of every error raised by `core`."""


class ConfigError(CoreError, ValueError):
    """A configuration file or override is invalid.

    The message names the file and the offending key path (e.g. ``$.torso.mass``).
    """


class WireError(CoreError, ValueError):
    """A wire payload could not be decoded or failed validation.

    ``field`` names the offending field path when known (``$.position[1]``);
    ``key`` is the Zenoh key expression the payload came from, when known;
    ``size`` and ``limit`` the payload's size and the type's limit in bytes, when it was refused
    for its size (before parsing).
    """

    def __init__(
        self,
        message: str,
        *,
        field: str | None = None,
        key: str | None = None,
        size: int | None = None,
        limit: int | None = None,
    ):
        super().__init__(message)
        self.field = field
        self.key = key
        self.size = size
        self.limit = limit
