"""The root exception of the `service` package (the MPC service) and its specific kinds."""

from __future__ import annotations


class ServiceError(Exception):
    """Root of every error raised by `service`."""


class ModelError(ServiceError, ValueError):
    """An argument of the model layer is invalid: a wrong shape, an unknown mode or
    impact kind, a non-unit quaternion, a non-positive time step.

    The message names the function, the argument and what was received.
    """
