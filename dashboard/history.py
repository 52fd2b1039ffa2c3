"""Fixed-size sliding windows of samples for the tracking plots (numpy ring buffers, O(1) append)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray


class Window:
    """The last ``capacity`` rows of ``(t, v_1 .. v_k)``; :meth:`columns` returns them oldest first.

    Rows older than ``span_s`` before the newest one are left out of :meth:`columns`
    (the sliding time window); a time going backwards (a restarted robot clock)
    clears the window.
    """

    def __init__(self, n_values: int, capacity: int, span_s: float) -> None:
        self._data = np.full((capacity, n_values + 1), np.nan)
        self._capacity = capacity
        self._span = span_s
        self._next = 0
        self._size = 0

    @property
    def n_values(self) -> int:
        return self._data.shape[1] - 1

    def __len__(self) -> int:
        return self._size

    def clear(self) -> None:
        self._next = 0
        self._size = 0

    def append(self, t: float, values: Sequence[float]) -> None:
        if self._size and t < self._data[(self._next - 1) % self._capacity, 0]:
            self.clear()
        row = self._data[self._next]
        row[0] = t
        row[1:] = values
        self._next = (self._next + 1) % self._capacity
        self._size = min(self._size + 1, self._capacity)

    def columns(self) -> tuple[NDArray[np.float64], ...]:
        """``(t, v_1, ..., v_k)`` within the time window, oldest first (empty arrays when no samples)."""
        if self._size == 0:
            return tuple(np.zeros(0) for _ in range(self._data.shape[1]))
        start = (self._next - self._size) % self._capacity
        idx = (start + np.arange(self._size)) % self._capacity
        rows = self._data[idx]
        rows = rows[rows[:, 0] >= rows[-1, 0] - self._span]
        return tuple(np.ascontiguousarray(rows[:, j]) for j in range(rows.shape[1]))
