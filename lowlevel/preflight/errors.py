"""The preflight's root error (a :class:`~lowlevel.errors.LowlevelError`)."""

from __future__ import annotations

from lowlevel.errors import LowlevelError


class PreflightError(LowlevelError):
    """Preflight cannot run (bad bounds, a lowlevel owns the bus, a marker unreadable); the message says why."""
