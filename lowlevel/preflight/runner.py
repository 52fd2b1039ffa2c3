"""``run_preflight``: every check in order, as one :class:`core.messages.Preflight`.

The bus checks (:mod:`lowlevel.preflight.bus`), the mocap samples gathered meanwhile
(:mod:`lowlevel.preflight.mocap`), then the dynamic checks (:mod:`lowlevel.preflight.motion`),
which need every configured node: when ``bus.nodes`` failed they are reported not run (failed).
``passed`` iff every check passed (a skipped mocap without one configured passes).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from core.messages import Preflight, PreflightCheck
from core.params import Robot
from lowlevel.canopen_config import CanopenConfig
from lowlevel.preflight.bus import check_bus
from lowlevel.preflight.checks import not_run
from lowlevel.preflight.config import PreflightConfig
from lowlevel.preflight.mocap import MocapRecorder, mocap_check, no_mocap
from lowlevel.preflight.motion import MOTION_CHECKS, run_motion_checks


@dataclass(frozen=True)
class PreflightRun:
    """The result and the drives' serial numbers (for the marker)."""

    result: Preflight
    serials: dict[int, int]


def run_preflight(
    robot: Robot,
    cfg: CanopenConfig,
    pf: PreflightConfig,
    *,
    session: Any | None,
    robot_id: str,
    profile: str = "",
) -> PreflightRun:
    """Run every check (module docstring); ``session`` for the mocap topic (None: mocap not checked)."""
    pf.check_against(robot)
    t0 = time.monotonic()
    recorder = MocapRecorder(session, robot_id) if session is not None and cfg.mocap.source == "zenoh" else None
    try:
        findings = check_bus(cfg, pf)
        checks: list[PreflightCheck] = list(findings.checks)
        if recorder is None:
            checks.append(no_mocap())
        else:
            span = max(0.0, pf.rest_s - (time.monotonic() - recorder.started))
            time.sleep(span)  # at least rest_s of samples
            checks.append(mocap_check(*recorder.take(), pf))
    finally:
        if recorder is not None:
            recorder.close()
    if findings.answered >= {d.node for d in cfg.drives}:
        checks += run_motion_checks(robot, cfg, pf)
    else:
        checks += [not_run(name, "not run: not every configured node answered (bus.nodes)") for name in MOTION_CHECKS]
    result = Preflight(
        passed=all(c.passed for c in checks),
        checks=tuple(checks),
        profile=profile,
        duration=time.monotonic() - t0,
    )
    return PreflightRun(result, findings.serials)
