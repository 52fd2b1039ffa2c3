"""``archer bench e2e``'s per-stage breakdown: the probe matches state, plan and stats by the
state's ``seq`` over real Zenoh sessions, and the summary's tail is the slowest plans'."""

from __future__ import annotations

import time

import pytest
from support import free_port, still_state

from core import messages, topics
from core.params import load_robot
from deploy.e2e_bench import STAGES, StageProbe, stage_summary
from deploy.zenoh_session import open_session
from service.bench import HoppingPlant
from service.config import load_mpc_config
from service.mpc import Mpc
from service.node import SERVICE_STAGES
from service.reference import HoldReference

ROBOT_ID = "e2eprobe"


def test_the_summary_reports_each_stage_and_the_tail_s_own_stages() -> None:
    """99 fast plans whose time is in the solve and one slow plan whose time is in the wait: the
    p50s are the fast plans', the tail's means are the slow plan's."""
    fast = {name: 0.0 for name in STAGES} | {"mpc_solve": 1.0, "transport": 0.2}
    slow = fast | {"state_wait": 9.0}
    samples = [(1.2, fast)] * 99 + [(10.2, slow)]
    percentiles, tail = stage_summary(samples)
    assert set(percentiles) == set(STAGES) == set(tail)
    assert percentiles["mpc_solve"]["p50"] == 1.0 and percentiles["state_wait"]["p50"] == 0.0
    assert tail["state_wait"] == 9.0 and tail["mpc_solve"] == 1.0
    assert stage_summary([]) == ({}, {})


def test_the_probe_matches_state_plan_and_stats_and_leaves_transport_as_the_rest() -> None:
    mpc = Mpc(load_robot("sim"), load_mpc_config())
    plant = HoppingPlant(mpc.rm)
    result = mpc.update(plant.state(), HoldReference((0.0, 0.0)))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(endpoint=endpoint) as sender, open_session(endpoint=endpoint) as bench:
        probe = StageProbe(bench, ROBOT_ID)
        try:
            probe.start()
            publishers = {name: sender.declare_publisher(topics.key(ROBOT_ID, name)) for name in ("state", "plan")}
            stats_pub = sender.declare_publisher(topics.key(ROBOT_ID, "mpc_stats"))
            service_ms = {"state_decode": 0.1, "state_wait": 0.2, "plan_encode": 0.3, "plan_put": 0.4}
            state = still_state(0.0, seq=7)
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline and not probe.samples():
                publishers["state"].put(messages.encode(state))
                time.sleep(0.05)
                publishers["plan"].put(messages.encode(messages.Plan(seq=1, state_seq=7, **result.plan_fields())))
                fields = result.stats_fields()
                fields["stages_ms"] = {**fields["stages_ms"], **service_ms}
                stats_pub.put(messages.encode(messages.MpcStats(t=0.0, seq=1, state_seq=7, **fields)))
                time.sleep(0.05)
            samples = probe.samples()
        finally:
            probe.stop()
            probe.close()
    assert len(samples) == 1, "the plan was not matched to its state"
    total, stages = samples[0]
    assert set(SERVICE_STAGES) <= set(stages) and list(stages) == list(STAGES)
    assert stages["mpc_solve"] == pytest.approx(result.solve_ms)
    assert sum(stages.values()) == pytest.approx(total)  # transport is the rest
    assert stages["transport"] == pytest.approx(total - 1.0 - result.solve_ms)
