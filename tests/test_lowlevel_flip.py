"""The lowlevel fires only what the newest plan names, on its own contact edges (lowlevel/flip_order.py).

The service's side is the real one: a :class:`core.trajectory.FlipTimer` fed the states it plans from
(every 10 ms, a few ms after the loop's own sample), its plans' ``flip_*`` fields from
:meth:`~core.trajectory.FlipTimer.plan_fields`, delivered to the loop 5 ms later. The loop runs at 1 kHz.
"""

from __future__ import annotations

from collections.abc import Callable

import msgspec

from core import messages
from core.trajectory import FlipTimer
from lowlevel.flip_order import FlipFollow

#: Armed at 1.5 s, boosted by 0.3 m.
TRAJ = messages.Trajectory(kind="flip", axis="pitch", at=0.5, t0=1.0, height=0.3)
PLAN_EVERY_MS = 10
PLAN_DELAY_MS = 5


def _plan(t: float, fields: dict[str, object]) -> messages.Plan:
    n = 4
    base = messages.Plan(
        t=t,
        times=tuple(t + 0.05 * k for k in range(n + 1)),
        modes=("flight",) * (n + 1),
        positions=((0.0, 0.0, 0.5),) * (n + 1),
        quats_wxyz=((1.0, 0.0, 0.0, 0.0),) * (n + 1),
        velocities=((0.0, 0.0, 0.0),) * (n + 1),
        angular_velocities_body=((0.0, 0.0, 0.0),) * (n + 1),
        inputs=((0.0, 0.0, 0.0),) * n,
        status="solved",
        deadline=t + 0.03,
    )
    return msgspec.structs.replace(base, **fields)


def _fly(
    contact: Callable[[int], bool],
    ms: range,
    *,
    fresh: Callable[[int], bool] = lambda k: True,
    offset_ms: int = 3,
) -> tuple[FlipFollow, FlipTimer, dict[int, str]]:
    """The loop over ``ms`` (robot ms) with the service's timer sampling at ``k % 10 == offset_ms``; the
    loop's boost phase per ms."""
    service = FlipTimer(TRAJ)
    follow = FlipFollow()
    in_flight: list[tuple[int, messages.Plan]] = []
    phases: dict[int, str] = {}
    for k in ms:
        t, c = k / 1000.0, contact(k)
        while in_flight and in_flight[0][0] <= k:
            follow.set_plan(in_flight.pop(0)[1])
        if k % PLAN_EVERY_MS == offset_ms:
            service.observe(t, c)
            in_flight.append((k + PLAN_DELAY_MS, _plan(t, service.plan_fields(t))))
        phases[k], _ = follow.boost(t, c, fresh=fresh(k))
    return follow, service, phases


def test_the_boost_starts_at_the_loops_own_touchdown_when_the_plan_names_it() -> None:
    """Stance until 1.52 s (after arming), the prepare flight until 1.80 s, the boost stance until 1.90 s, then
    the turn's flight. The loop pre-loads from its own lift-off (the plan said "prepare at lift-off"), and starts
    the boost stance at its own touchdown, 1.800 s, before the service has seen that touchdown (1.803 s)."""
    contact = lambda k: k < 1520 or 1800 <= k < 1900  # noqa: E731
    follow, service, phases = _fly(contact, range(1400, 2100))
    assert (service.t_prepare, service.t_boost, service.t_start) == (1.523, 1.803, 1.903)
    assert set(phases[k] for k in range(1400, 1520)) == {"idle"}
    assert set(phases[k] for k in range(1520, 1800)) == {"prepare"}
    assert set(phases[k] for k in range(1800, 1900)) == {"boost"}
    assert set(phases[k] for k in range(1900, 2100)) == {"idle"}  # the turn's flight: a normal pre-load
    assert list(follow.events) == [("prepare", 1.52), ("boost", 1.8)]
    order = follow.order
    assert order is not None and order.phase == "turn" and order.t_start == 1.903


def test_a_lift_off_just_before_arming_is_the_prepare_flight_once_the_plan_says_so() -> None:
    """The loop lifts off at 1.499 s, before t0 + at: it fires nothing; the service samples it at 1.503 s, after
    arming, and counts it. Its next plan (at the loop 1.508 s) says "prepare": the loop pre-loads from then, and
    the touchdown is the boost for both (no hop of disagreement)."""
    contact = lambda k: k < 1499 or 1800 <= k < 1900  # noqa: E731
    follow, service, phases = _fly(contact, range(1400, 2000))
    assert service.t_prepare == 1.503
    assert set(phases[k] for k in range(1499, 1508)) == {"idle"}
    assert set(phases[k] for k in range(1508, 1800)) == {"prepare"}
    assert set(phases[k] for k in range(1800, 1900)) == {"boost"}
    assert [name for name, _ in follow.events] == ["prepare", "boost"]


def test_no_boost_is_started_on_a_stale_plan() -> None:
    """The same hop with the plans going stale from 1.7 s (an MPC outage): the prepare flight had started, but
    the touchdown at 1.8 s starts no boost stance; the foot hops normally."""
    contact = lambda k: k < 1520 or 1800 <= k < 1900  # noqa: E731
    follow, _, phases = _fly(contact, range(1400, 2000), fresh=lambda k: k < 1700)
    assert set(phases[k] for k in range(1520, 1700)) == {"prepare"}
    assert set(phases[k] for k in range(1700, 2000)) == {"idle"}
    assert list(follow.events) == [("prepare", 1.52)]


def test_a_contact_flicker_the_service_never_counts_does_not_move_the_boost_off_the_real_touchdown() -> None:
    """In the prepare flight the estimated contact flickers (a false touchdown at 1.641 s, lift-off at 1.648 s)
    between the service's samples. The loop's foot holds the cable for those 7 ms (the plan names the boost at a
    touchdown) and pre-loads again at the flicker's lift-off; the plan still names the boost, so the real touchdown
    at 1.9 s starts it, and the lift-off at 1.99 s is the turn for the service."""
    contact = lambda k: k < 1600 or 1641 <= k < 1648 or 1900 <= k < 1990  # noqa: E731
    follow, service, phases = _fly(contact, range(1590, 2100))
    assert (service.t_prepare, service.t_boost, service.t_start) == (1.603, 1.903, 1.993)
    assert set(phases[k] for k in range(1641, 1648)) == {"boost"}
    assert set(phases[k] for k in range(1648, 1900)) == {"prepare"}
    assert set(phases[k] for k in range(1900, 1990)) == {"boost"}
    assert set(phases[k] for k in range(1990, 2100)) == {"idle"}
    assert [name for name, _ in follow.events] == ["prepare", "boost", "prepare", "boost"]


def test_a_plan_without_a_flip_fires_nothing() -> None:
    follow = FlipFollow()
    follow.set_plan(_plan(1.0, {}))
    assert follow.order is None
    for k, c in enumerate([True, False, False, True, True, False]):
        assert follow.boost(1.0 + 0.1 * k, c, fresh=True) == ("idle", 0.0)
    assert not follow.events and follow.reference_quat_wxyz(1.2) is None
