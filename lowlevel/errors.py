"""The root exception of the `lowlevel` package (the real-time loop) and its kinds."""

from __future__ import annotations

from core.errors import CoreError


class LowlevelError(CoreError):
    """Root of every error raised by `lowlevel`."""


class LowlevelConfigError(LowlevelError, ValueError):
    """A lowlevel configuration value is inconsistent (beyond what its range metadata checks).

    The message names the key and the offending values.
    """


class PlanError(LowlevelError, ValueError):
    """A plan handed to the tracker is malformed (array shapes, non-increasing times).

    The message names the field and what was received.
    """
