"""End to end: a flip in the running stack (`archer up`: service + lowlevel on the twin as processes over Zenoh).

The test puts a flip setpoint on ``setpoint`` as any outside tool would (raw JSON, ``t0`` left at 0: it
starts when it arrives), and reads what happened from the twin's ground truth (``truth``) and the
supervisor (``lowlevel/status``): the torso turned once about pitch (its z axis through a full circle in
the robot's sagittal plane, never far out of it), landed upright, and a few seconds later is upright and
hopping, not fallen; the supervisor never went to FAULT. The service owns the flip: it plans
the turn and its plans name the next trigger; the lowlevel boosts the hop before it on its own touchdown
(without the boost the turn does not fit in one flight) and measures the tilt limit from the plan's turning
attitude (without it the turn is a tilt FAULT).

It needs the stack to get its CPU: 1 kHz lowlevel, MPC at 100 Hz (~5 ms an update). Measured on this 2-core
machine shared with other work: all 24 runs whose MPC made ≥ 84 updates/s flipped (359.9–360.6° at the landing,
landing tilt ≤ 0.6°, 9–10 hops in the next 5 s); of 20 runs starved to 12–82 updates/s (another stack or two
simulations on the same cores) 3 flipped. Starved, the loop runs at 6–30 ms periods and the estimated contact
flickers in the prepare flight. A failure prints the stack's numbers.
"""

from __future__ import annotations

import itertools
import json
import re
from pathlib import Path

import numpy as np
import pytest
from support import ArcherUp, Inbox

from core import messages, topics
from deploy.zenoh_session import open_session
from sim.metrics import body_z_axes, flip_angle_deg, tilt_deg, yaw_rad

#: The flip, as an operator would put it (README): armed 1 s after it arrives, one boosted hop, then the turn.
FLIP = {"position": [0.0, 0.0], "trajectory": {"kind": "flip", "axis": "pitch", "at": 1.0, "height": 0.3}}
#: Robot time s after the setpoint by which the flip is over and the robot has hopped on for a few seconds
#: (armed at +1 s, the prepare flight and the boosted stance ≈ 0.6 s, the turn's flight ≈ 0.6 s).
WATCH_AFTER_S = 7.0


class Wire(Inbox):
    """Ground truth, supervisor statuses and MPC stats as they arrive."""

    def __init__(self) -> None:
        super().__init__()
        self.truth: list[messages.Truth] = []
        self.status: list[messages.LowlevelStatus] = []
        self.stats: list[messages.MpcStats] = []


@pytest.mark.slow
def test_archer_up_flips_on_a_flip_setpoint(tmp_path: Path) -> None:
    up = ArcherUp(tmp_path, "--no-dashboard", "--no-record")
    wire = Wire()
    try:
        with open_session(up.zenoh_config) as session:
            wire.subscribe(
                session,
                truth=("truth", messages.Truth),
                status=("lowlevel_status", messages.LowlevelStatus),
                stats=("mpc_stats", messages.MpcStats),
            )
            up.wait(
                lambda: any(s.state == "RUNNING" for s in wire.status), 60.0, "the lowlevel to reach RUNNING", wire.lock
            )
            up.wait(lambda: len(wire.truth) > 400, 30.0, "2 s of hopping", wire.lock)

            def hopping() -> bool:  # tracking and in the air lately
                return wire.status[-1].state == "RUNNING" and max(m.position[2] for m in wire.truth[-200:]) > 0.3

            up.wait(hopping, 30.0, "the twin hopping (RUNNING, torso above 0.3 m)", wire.lock)
            with wire.lock:
                t_sent = wire.truth[-1].t
            session.put(topics.key("archer", "setpoint"), json.dumps(FLIP).encode())
            up.wait(
                lambda: wire.truth[-1].t >= t_sent + WATCH_AFTER_S, 60.0, f"{WATCH_AFTER_S} s after the flip", wire.lock
            )
    finally:
        up.stop()
    output = up.output()
    assert up.proc.returncode == 0, output[-3000:]
    # The service took the setpoint and owns the flip; the lowlevel fired the boost its plans named, on its own
    # touchdown (lowlevel/flip_order.py), and never saw the setpoint.
    assert re.search(r"\[service\]\s+INFO archer\.service: setpoint accepted flip", output), output[-3000:]
    assert re.search(r"\[lowlevel\]\s+INFO archer\.lowlevel: flip: boost from t = ", output), output[-3000:]
    assert not re.search(r"\[lowlevel\][^\n]*setpoint", output), output[-3000:]
    with wire.lock:
        truth = [m for m in wire.truth if m.t >= t_sent]
        statuses = list(wire.status)
        stats = [m for m in wire.stats if m.t >= t_sent]
    t = np.array([m.t for m in truth])
    quats = np.array([m.quat_wxyz for m in truth])
    contact = np.array([m.contact for m in truth])
    z = np.array([m.position[2] for m in truth])
    tilts = tilt_deg(quats)
    heading = float(yaw_rad(quats[:1])[0])
    # The turn: the body z axis's angle about the pitch axis, unwrapped, from the robot at the setpoint.
    angle = flip_angle_deg(quats, "pitch", heading)
    angle -= angle[0]
    # How the real-time stack fared, for every message below (reported, not asserted): the lowlevel's flip events,
    # MPC updates per robot second (100 by design) and solve times, RUNNING → SAFE episodes (plan late).
    stack = {
        "lowlevel_flip_log": [line.split("archer.lowlevel: ")[-1] for line in output.splitlines() if " flip:" in line],
        "mpc_updates_per_s": round(len(stats) / max(float(t[-1] - t[0]), 1e-9), 1),
        "solve_ms_p50_p99": [round(float(np.percentile([m.solve_ms for m in stats], q)), 1) for q in (50, 99)]
        if stats
        else None,
        "safe_episodes": sum(1 for a, b in itertools.pairwise(statuses) if b.state == "SAFE" and a.state != "SAFE"),
        "max_turn_deg": round(float(np.max(np.abs(angle))), 1),
    }
    faults = [(round(s.t, 3), s.reason) for s in statuses if s.state == "FAULT"]
    assert not faults, (faults[:3], stack)
    turned = np.flatnonzero(np.abs(angle) >= 330.0)
    assert turned.size, f"no flip: {stack}"
    i_turned = int(turned[0])
    landing = np.flatnonzero(contact[i_turned:])
    assert landing.size, f"no touchdown after the turn: {stack}"
    i_land = i_turned + int(landing[0])
    # About pitch, not roll: the body z axis stays near the plane of world z and the heading's forward axis.
    left = np.array([-np.sin(heading), np.cos(heading), 0.0])
    out_of_plane = np.degrees(np.arcsin(np.clip(np.abs(body_z_axes(quats[: i_land + 1]) @ left), 0.0, 1.0)))
    report = {
        "turned_deg_at_landing": round(float(angle[i_land]), 1),
        "landing_tilt_deg": round(float(tilts[i_land]), 2),
        "out_of_plane_deg_max": round(float(np.max(out_of_plane)), 1),
        "t_turn_from_setpoint": round(float(t[i_turned] - t_sent), 3),
        "hops_after": sum(1 for a, b in itertools.pairwise(contact[i_land:]) if b and not a),
        "tilt_last_s_max_deg": round(float(np.max(tilts[t >= t[-1] - 1.0])), 2),
        **stack,
    }
    print("flip:", report)
    assert 340.0 <= abs(report["turned_deg_at_landing"]) <= 380.0, report
    assert report["out_of_plane_deg_max"] < 30.0, report
    assert report["landing_tilt_deg"] < 20.0, report
    # A few seconds later: upright, hopping, never fallen (torso above 0.15 m, no tilt beyond 60° after landing).
    assert t[-1] - t[i_land] >= 3.0, report
    assert report["tilt_last_s_max_deg"] < 20.0, report
    assert float(np.max(tilts[i_land:])) < 60.0 and float(np.min(z)) > 0.15, report
    assert report["hops_after"] >= 3, report
    assert abs(angle[-1]) == pytest.approx(360.0, abs=20.0), report  # turned once: no partial turn back
