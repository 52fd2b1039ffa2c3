r"""What one MPC update computes from its reference before the SQP, kept across updates while
it stays the same: the references of a constant orientation (:class:`ConstantOrientation`).

A hold or a setpoint samples the same unit orientation q̄ at every knot, so its knots' orientations
(N+1, 4), body rates ω_ref = 0 and chart bases (``"per_node"``: q̄ at every knot, no chart change)
depend only on q̄ and N. They are computed once per (q̄, N) and shared, read-only, by the updates
that sample that q̄ (a new setpoint or a new horizon computes them again).
"""

from __future__ import annotations

import numpy as np


class ConstantOrientation:
    """The knots' orientations (N+1, 4; q̄ normalized) and body rates (N+1, 3; zero) of a reference
    whose sampled orientation is the same q̄ (w, x, y, z) at every knot, cached for the last
    (q̄, N); the arrays are read-only (shared between updates)."""

    def __init__(self) -> None:
        self._key: tuple[bytes, int] | None = None
        self._quats = np.empty((0, 4))
        self._rates = np.empty((0, 3))
        #: how often the arrays were computed (a new q̄ or N)
        self.computed = 0

    def arrays(self, quat_wxyz: np.ndarray, knots: int) -> tuple[np.ndarray, np.ndarray]:
        """``(quats (knots, 4), rates (knots, 3))`` for the constant orientation ``quat_wxyz`` (4,)."""
        key = (quat_wxyz.tobytes(), knots)
        if key != self._key:
            quats = (quat_wxyz / np.linalg.norm(quat_wxyz))[None].repeat(knots, axis=0)
            rates = np.zeros((knots, 3))
            quats.flags.writeable = False
            rates.flags.writeable = False
            self._key, self._quats, self._rates = key, quats, rates
            self.computed += 1
        return self._quats, self._rates
