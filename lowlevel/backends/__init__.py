"""Backends of the lowlevel loop, chosen by name (``--backend twin|canopen``).

A backend is where sensor readings come from and commands go to; the loop
(:mod:`lowlevel.loop`) runs unchanged over any :class:`~lowlevel.backends.base.Backend`.
Each lives in its own module, imported only when chosen (:func:`backend_class`), so the
robot's computer never imports MuJoCo for the ``canopen`` backend. A backend class adds
its own ``archer lowlevel`` options and builds itself from them
(:meth:`~lowlevel.backends.base.Backend.add_arguments`,
:meth:`~lowlevel.backends.base.Backend.from_args`).

The ``twin`` backend lives with the twin it steps (:mod:`sim.twin_backend`): ``sim`` is the layer
above the lowlevel (docs/ARCHITECTURE.md, "Layers"), so this package never imports it; the name is
resolved only when a caller chooses it.
"""

from __future__ import annotations

import importlib
from typing import Any

from core.module_names import qualified
from lowlevel.backends.base import Backend, BackendContext, MocapFix, SensorReading
from lowlevel.errors import LowlevelError

#: Backend name → ``module:class`` (a :class:`Backend` subclass), relative to the packages' root
#: (:func:`core.module_names.qualified` when imported).
BACKENDS = {
    "twin": "sim.twin_backend:TwinBackend",
    "canopen": "lowlevel.backends.canopen:CanopenBackend",
}


def backend_class(name: str) -> type[Backend]:
    """The class of backend ``name`` (see :data:`BACKENDS`), its module imported now."""
    if name not in BACKENDS:
        raise LowlevelError(f"unknown backend {name!r}; choose one of {sorted(BACKENDS)}")
    module_name, class_name = qualified(BACKENDS[name]).split(":")
    cls = getattr(importlib.import_module(module_name), class_name)
    if not (isinstance(cls, type) and issubclass(cls, Backend)):
        raise LowlevelError(f"backend {name!r}: {BACKENDS[name]} is not a Backend")
    return cls


def open_backend(name: str, robot: Any, **options: Any) -> Backend:
    """Instantiate backend ``name`` (see :data:`BACKENDS`) with its constructor's ``options``."""
    factory: Any = backend_class(name)  # a concrete subclass; its constructor's signature is its own
    backend: Backend = factory(robot, **options)
    return backend


__all__ = ["BACKENDS", "Backend", "BackendContext", "MocapFix", "SensorReading", "backend_class", "open_backend"]
