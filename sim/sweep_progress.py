"""The sweep's progress bar on stderr: done / total, percent, elapsed, ETA, failures.

On a terminal the bar redraws in place (``\\r``); otherwise one line per finished run.
The ETA is the mean wall time per finished run of this session × the runs left.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

BAR_WIDTH = 30


def _clock(seconds: float) -> str:
    s = max(0, round(seconds))
    return f"{s // 3600:d}:{s // 60 % 60:02d}:{s % 60:02d}"


class ProgressBar:
    """``update()`` after each finished run; ``close()`` at the end. ``skipped`` runs were done before."""

    def __init__(self, total: int, *, skipped: int = 0, stream: TextIO | None = None, enabled: bool = True) -> None:
        self.total = total
        self.skipped = skipped
        self.done = skipped
        self.failed = 0
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.tty = self.stream.isatty()
        self.start = time.monotonic()

    def line(self) -> str:
        """The bar's text now."""
        frac = self.done / self.total if self.total else 1.0
        filled = round(frac * BAR_WIDTH)
        elapsed = time.monotonic() - self.start
        ran = self.done - self.skipped
        left = self.total - self.done
        eta = _clock(elapsed / ran * left) if ran else "?"
        failed = f"  {self.failed} failed" if self.failed else ""
        return (
            f"sweep [{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {self.done}/{self.total} {frac:4.0%}"
            f"  elapsed {_clock(elapsed)}  ETA {eta}{failed}"
        )

    def update(self, *, failed: bool = False) -> None:
        """One more run finished (``failed``: its row has an error)."""
        self.done += 1
        self.failed += int(failed)
        if self.enabled:
            self.stream.write(("\r" if self.tty else "") + self.line() + ("" if self.tty else "\n"))
            self.stream.flush()

    def close(self) -> None:
        """End the bar's line."""
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()
