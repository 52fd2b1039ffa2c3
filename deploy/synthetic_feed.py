"""``python -m deploy.synthetic_feed``: the dashboard's synthetic hopper (:mod:`dashboard.synthetic`) fed over Zenoh.

Opens the session here (the dashboard package never opens one itself: it sits below ``deploy`` in
docs/ARCHITECTURE.md's layers) and publishes the synthetic streams for ``--seconds``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

from core import topics
from core.module_names import qualified
from core.params import load_robot
from dashboard.synthetic import Feeder
from deploy.zenoh_session import add_arguments, open_session


def main(argv: Sequence[str] | None = None) -> int:
    prog = f"python -m {qualified('deploy.synthetic_feed')}"
    p = argparse.ArgumentParser(prog=prog, description="Feed synthetic hopping telemetry.")
    add_arguments(p)
    p.add_argument("--endpoint", default=None, help="strict loopback endpoint instead of the config (tests)")
    p.add_argument("--robot", default=topics.DEFAULT_ROBOT_ID)
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--state-hz", type=float, default=200.0)
    p.add_argument("--plan-hz", type=float, default=100.0)
    p.add_argument("--no-truth", action="store_true")
    args = p.parse_args(argv)
    with open_session(args.zenoh_config, endpoint=args.endpoint, role="replay") as session:
        feeder = Feeder(
            session,
            load_robot("sim"),
            args.robot,
            state_hz=args.state_hz,
            plan_hz=args.plan_hz,
            truth=not args.no_truth,
        ).start()
        time.sleep(args.seconds)
        feeder.stop()
        print(f"published {feeder.published} messages in {args.seconds:g} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
