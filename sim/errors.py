"""The root exception of the `sim` package (the MuJoCo twin, sensors, scenarios) and its kinds."""

from __future__ import annotations

from core.errors import CoreError


class SimError(CoreError):
    """Root of every error raised by `sim`."""


class TwinError(SimError, ValueError):
    """An argument of the twin or of its sensor models is invalid (wrong shape, non-finite,
    out of range, an unknown option).

    The message names the method, the argument and what was received.
    """
