"""The root exception of the `dashboard` package."""

from __future__ import annotations

from core.errors import CoreError


class DashboardError(CoreError):
    """Root of every error raised by `dashboard` (port taken, bad config, no operator token, ...)."""
