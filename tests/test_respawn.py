"""``respawn``: the simulation's recovery after a fall, in the loop over the real twin backend (lockstep)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core import messages, so3
from core.params import Robot
from lowlevel.backends.mock import MockBackend
from lowlevel.config import load_lowlevel_config
from lowlevel.loop import RESPAWN_REFUSAL, LowlevelLoop
from lowlevel.supervisor import FAULT, IDLE, RUNNING, SupervisorConfig
from sim.twin_backend import TwinBackend
from tests.test_lowlevel import make_plan


def _fallen_loop(robot: Robot) -> tuple[LowlevelLoop, TwinBackend]:
    """A lockstep loop whose twin lies on its side after an E-STOP (FAULT, tilt far beyond the limit)."""
    backend = TwinBackend(robot, realtime=False)
    loop = LowlevelLoop(robot, load_lowlevel_config(), backend, supervisor_config=SupervisorConfig(safe_timeout=60.0))
    loop.start()
    backend.reset((0.2, 0.1, 0.3), so3.quat_from_rpy_wxyz(1.4, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    backend.release()
    assert loop.command("estop", messages.CommandRequest(operator="ana")).ok
    for _ in range(1500):
        loop.cycle()
    assert loop.supervisor.state == FAULT
    assert so3.tilt_angle_wxyz(backend.truth().quat_wxyz) > math.radians(60.0)
    return loop, backend


def test_respawn_stands_the_fallen_twin_up_idle_and_it_hops_again_after_arming(robot: Robot) -> None:
    """After E-STOP and a fall: ``respawn`` at (0.4, −0.3) m → IDLE, no faults; the twin upright and at
    rest there at the start height, robot time going on; arm and plans → RUNNING, released, hopping
    (touchdowns in the truth) without a fault."""
    loop, backend = _fallen_loop(robot)
    t_before = loop.t
    reply = loop.command("respawn", messages.CommandRequest(operator="ana", params={"x_m": 0.4, "y_m": -0.3}))
    assert reply.ok and reply.state == IDLE, reply
    assert loop.supervisor.faults == ()
    for _ in range(50):
        loop.cycle()
    truth = backend.truth()
    assert loop.t > t_before  # robot time did not jump back
    np.testing.assert_allclose(truth.position, (0.4, -0.3, backend.start_height_m), atol=1e-9)
    assert so3.tilt_angle_wxyz(truth.quat_wxyz) < 1e-9 and np.allclose(truth.velocity, 0.0)
    assert loop.supervisor.state == IDLE and loop.supervisor.faults == ()
    assert loop.status().audit[-1].verb == "respawn" and loop.status().audit[-1].ok

    assert loop.command("arm").ok
    contacts, states = [], []
    t_end = loop.t + 4.0
    while loop.t < t_end:
        loop.submit_plan(make_plan(loop.t, n=10, dt=0.01, deadline=loop.t + 0.03))
        states.append(loop.cycle().state)
        contacts.append(backend.truth().contact)
    c = np.array(contacts)
    touchdowns = int(np.count_nonzero(~c[:-1] & c[1:]))
    assert states[-1] == RUNNING and not backend.twin.held, loop.supervisor.reason
    assert FAULT not in states and touchdowns >= 3, (touchdowns, loop.supervisor.reason)


@pytest.mark.parametrize(
    ("params", "match"), [({"x": 1.0}, "unknown params ['x']"), ({"x_m": 1.0, "z_m": 0.5}, "unknown params ['z_m']")]
)
def test_respawn_with_an_unknown_key_is_refused_naming_it(robot: Robot, params: dict, match: str) -> None:
    loop, _ = _fallen_loop(robot)
    reply = loop.command("respawn", messages.CommandRequest(params=params))
    assert not reply.ok and match in reply.error and "x_m" in reply.error
    assert loop.supervisor.state == FAULT  # nothing changed


def test_respawn_is_refused_with_the_reason_over_a_backend_without_one(robot: Robot) -> None:
    loop = LowlevelLoop(robot, load_lowlevel_config(), MockBackend(robot))  # no can_respawn, as canopen
    loop.start()
    loop.command("estop")
    loop.cycle()
    reply = loop.command("respawn", messages.CommandRequest(params={"x_m": 0.0, "y_m": 0.0}))
    assert not reply.ok and reply.error == RESPAWN_REFUSAL and reply.state == FAULT
    assert loop.status().audit[-1].reason == RESPAWN_REFUSAL
