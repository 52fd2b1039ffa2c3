"""The interface every lowlevel backend implements.

One loop cycle is::

    t = backend.wait_next()      # block until the next period; robot time, s
    reading = backend.read()     # latest sensors (lowlevel.estimator.SensorReadingLike)
    ...                          # estimate, supervise, control
    backend.write(torques, foot_force)

``set_enabled(True)`` brings the drives to operation (CiA 402 *operation
enabled*), ``set_enabled(False)`` disables them, ``quick_stop()`` is the fault
reaction. Whatever the backend, ``write`` with torque disabled must not move a
motor. ``poll_faults()`` returns the faults seen since the last call (drive EMCY,
sensor loss, bus errors) as ``(code, message)`` pairs.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


class Backend(Protocol):
    """Sensors in, commands out, and a clock."""

    name: str
    period_s: float

    def start(self) -> None: ...

    def wait_next(self) -> float: ...

    def read(self) -> Any: ...

    def write(self, wheel_torques_nm: FloatArray, foot_force_n: float) -> None: ...

    def set_enabled(self, enabled: bool) -> None: ...

    def quick_stop(self) -> None: ...

    def poll_faults(self) -> list[tuple[str, str]]: ...

    def truth(self) -> Any | None: ...

    def close(self) -> None: ...
