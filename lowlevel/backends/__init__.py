"""Backends of the lowlevel loop, chosen by name (``--backend twin|canopen``).

A backend is where sensor readings come from and commands go to; the loop
(:mod:`lowlevel.loop`) runs unchanged over any of them. Each lives in its own
module, imported only when chosen, so the robot's computer never imports
MuJoCo for the ``canopen`` backend.
"""

from __future__ import annotations

import importlib
from typing import Any

from lowlevel.backends.base import Backend
from lowlevel.errors import LowlevelError

#: Backend name → ``module:factory``; the factory takes (robot, **options).
BACKENDS = {
    "twin": "lowlevel.backends.twin:TwinBackend",
    "canopen": "lowlevel.backends.canopen:open_canopen_backend",
}


def open_backend(name: str, robot: Any, **options: Any) -> Backend:
    """Instantiate backend ``name`` (see :data:`BACKENDS`) with ``options``."""
    if name not in BACKENDS:
        raise LowlevelError(f"unknown backend {name!r}; choose one of {sorted(BACKENDS)}")
    module_name, factory_name = BACKENDS[name].split(":")
    factory = getattr(importlib.import_module(module_name), factory_name)
    backend: Backend = factory(robot, **options)
    return backend


__all__ = ["BACKENDS", "Backend", "open_backend"]
