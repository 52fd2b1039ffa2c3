"""The root exception of the `deploy` package and its specific kinds."""

from __future__ import annotations

from core.errors import CoreError


class DeployError(CoreError):
    """Root of every error raised by `deploy` (the ``archer`` command, supervisor, recorder, tools).

    Messages carry their context: the file, process, key expression or option concerned.
    """


class ZenohSessionError(DeployError):
    """A Zenoh config could not be read or a session could not be opened (names the config and endpoint)."""


class RecorderError(DeployError):
    """The recorder could not open or write its session file (names the path and the OS error)."""


class McapToolError(DeployError):
    """An MCAP file could not be read, inspected or recovered (names the file and what failed)."""
