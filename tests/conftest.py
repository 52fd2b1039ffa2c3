"""Shared, session-scoped fixtures: the robot parameters and the two generated models.

- ``robot`` / ``robot_hw``: ``configs/robot.toml`` with the ``sim`` / ``hardware`` limits profile;
- ``pin_model``: the Pinocchio model (free-flyer root) built from the generated URDF, and one data;
- ``mj_model``: the MuJoCo model compiled from the generated MJCF (``sim`` profile).

The models are shared by every test of the session: never modify them in place
(``copy.copy`` of a MuJoCo model is a deep copy; build a fresh Pinocchio model for variants).
Pinocchio algorithms overwrite the shared ``data`` they are given; make your own
with ``pin_model.model.createData()`` when a test keeps results across calls.
"""

from __future__ import annotations

import core  # noqa: F401  (first: one BLAS thread per process, core/__init__.py, before numpy loads OpenBLAS)

# isort: split

from typing import NamedTuple

import mujoco
import pinocchio as pin
import pytest

from core import modelgen
from core.params import Robot, load_robot
from service.model import RobotModel


class PinModel(NamedTuple):
    """A Pinocchio model and a data for it."""

    model: pin.Model
    data: pin.Data


def build_pin_model(robot: Robot) -> PinModel:
    """Pinocchio model of ``robot`` from its generated URDF, with a free-flyer root."""
    model = pin.buildModelFromXML(modelgen.urdf(robot), pin.JointModelFreeFlyer())
    return PinModel(model, model.createData())


def build_mj_model(robot: Robot) -> mujoco.MjModel:
    """MuJoCo model of ``robot`` from its generated MJCF."""
    return mujoco.MjModel.from_xml_string(modelgen.mjcf(robot))


@pytest.fixture(scope="session")
def robot() -> Robot:
    return load_robot("sim")


@pytest.fixture(scope="session")
def robot_hw() -> Robot:
    return load_robot("hardware")


@pytest.fixture(scope="session")
def pin_model(robot: Robot) -> PinModel:
    return build_pin_model(robot)


@pytest.fixture(scope="session")
def mj_model(robot: Robot) -> mujoco.MjModel:
    return build_mj_model(robot)


@pytest.fixture(scope="module")
def rm(robot: Robot) -> RobotModel:
    """The MPC's Pinocchio robot model (one per test module: its data is scratch space)."""
    return RobotModel(robot)
