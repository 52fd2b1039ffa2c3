"""Errors of the robot-side drivers.

``DriverError`` derives from :class:`core.errors.CoreError` so every archer error has one
ancestor; the low-level package may re-root it under its own ``LowlevelError``.
"""

from __future__ import annotations

from core.errors import CoreError


class DriverError(CoreError):
    """Root of every error raised by ``lowlevel.drivers``."""


class FrameError(DriverError, ValueError):
    """A CAN frame does not have the layout its COB-ID promises (length, command byte)."""


class Vn100Error(DriverError, ValueError):
    """A VN-100 packet could not be encoded or decoded (unsupported group, bad length)."""
