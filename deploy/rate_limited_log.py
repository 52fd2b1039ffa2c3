"""A log of failures that repeat: the first of each kind at once, then at most one line per period with the count."""

from __future__ import annotations

import logging
import time


class RateLimitedLog:
    """Logs a failure on ``logger`` the first time it happens (per place and exception type), then every ``period`` s.

    A line (after ``prefix``) says what failed, where (a topic), the exception (its text cut at 200 characters)
    and how many of the same were not logged since the previous line.
    """

    def __init__(self, logger: logging.Logger, period: float, prefix: str) -> None:
        self._logger = logger
        self._prefix = prefix
        self._period = period
        self._next: dict[tuple[str, str], float] = {}
        self._suppressed: dict[tuple[str, str], int] = {}

    def log(self, what: str, where: str, exc: BaseException) -> None:
        """Log (or count) ``exc``, which happened doing ``what`` on ``where``."""
        ident = (where, type(exc).__name__)
        now = time.monotonic()
        if now < self._next.get(ident, 0.0):
            self._suppressed[ident] = self._suppressed.get(ident, 0) + 1
            return
        self._next[ident] = now + self._period
        more = self._suppressed.pop(ident, 0)
        since = f" ({more} more since the last report)" if more else ""
        self._logger.error("%s: %s on %s: %s: %.200s%s", self._prefix, what, where, type(exc).__name__, exc, since)
