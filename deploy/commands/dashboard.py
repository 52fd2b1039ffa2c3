"""``archer dashboard``: serve the Viser web dashboard for one robot (see :mod:`dashboard.app`).

Binds 127.0.0.1:8080 unless told otherwise and refuses to start when that port
is taken. The operator token is read from ``$ARCHER_OPERATOR_TOKEN`` (or
``operator_token`` in ``configs/dashboard.toml``); without one every browser
is a viewer (E-STOP still works). ``--tls-cert FILE --tls-key FILE`` (PEM) serve https / wss
(:func:`dashboard.server.start_viser`); only with both may ``--host`` be beyond loopback (then with a
warning: the dashboard is reachable from the network, its operator token is what guards it).
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from pathlib import Path
from types import FrameType

from core.params import LIMITS_PROFILES, load_robot
from dashboard.app import DashboardApp
from dashboard.config import OPERATOR_TOKEN_ENV, load_dashboard_config, resolve_operator_token, tuning_defaults
from dashboard.server import LOOPBACK_HOSTS, check_port_free, tls_context
from deploy.errors import DeployError
from deploy.zenoh_session import add_arguments, open_session

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dashboard", help="serve the web dashboard (Viser) for a robot")
    p.add_argument("--host", default=None, help="address to bind (default: 127.0.0.1 from configs/dashboard.toml)")
    p.add_argument("--port", type=int, default=None, help="port to bind (default: 8080); a taken port is an error")
    p.add_argument("--robot", default=None, help="robot id: keys under archer/<robot>/ (default: archer)")
    p.add_argument("--config", default=None, help="dashboard TOML (default: configs/dashboard.toml)")
    p.add_argument("--robot-config", default=None, help="robot TOML (default: configs/robot.toml)")
    p.add_argument(
        "--limits", choices=LIMITS_PROFILES, default=None, help="limits profile drawn (default: dashboard.toml's)"
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a dashboard.toml value, e.g. --set rates.scene_hz=20",
    )
    p.add_argument("--tls-cert", type=Path, default=None, metavar="FILE", help="PEM certificate: serve https/wss")
    p.add_argument("--tls-key", type=Path, default=None, metavar="FILE", help="PEM private key of --tls-cert")
    p.add_argument("--endpoint", default=None, help="strict loopback Zenoh endpoint instead of the config (tests)")
    add_arguments(p)
    p.set_defaults(func=run)


def serving_tls(host: str, cert: Path | None, key: Path | None) -> tuple[Path, Path] | None:
    """The (cert, key) to serve with, None for plain http; :class:`DeployError` for one without the other, or
    for a ``host`` beyond loopback without TLS. Beyond loopback with TLS is allowed, with a warning."""
    if (cert is None) != (key is None):
        given, missing = ("--tls-cert", "--tls-key") if key is None else ("--tls-key", "--tls-cert")
        raise DeployError(f"dashboard: {given} without {missing}: give both PEM files (certificate and its key)")
    tls = None if cert is None or key is None else (cert, key)
    if host in LOOPBACK_HOSTS:
        return tls
    if tls is None:
        raise DeployError(
            f"dashboard: host {host}: refusing to serve beyond loopback without TLS (the operator's gate "
            "and setpoints would cross the network in clear); give --tls-cert and --tls-key, or bind 127.0.0.1 "
            "and put a TLS reverse proxy or an SSH tunnel in front of it "
            "(docs/deployment.md, 'The dashboard from another machine')"
        )
    log.warning(
        "dashboard: serving on %s, beyond loopback, over TLS (%s): reachable from the network, the operator "
        "token is what guards control",
        host,
        cert,
    )
    return tls


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    cfg = load_dashboard_config(
        args.config, overrides=tuple(args.overrides), host=args.host, port=args.port, robot_id=args.robot
    )
    token = resolve_operator_token(cfg)
    robot = load_robot(args.limits or cfg.limits, args.robot_config)
    if token is None:
        log.warning("no operator token (set $%s): every browser is a read-only viewer", OPERATOR_TOKEN_ENV)
    tls = serving_tls(cfg.host, args.tls_cert, args.tls_key)
    check_port_free(cfg.host, cfg.port)  # fail before touching Zenoh; start() checks again
    if tls is not None:
        tls_context(*tls)  # unusable files fail here too, naming them
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    with open_session(args.zenoh_config, endpoint=args.endpoint, role="operator") as session:
        app = DashboardApp(
            session, cfg, robot, operator_token=token, tuning_values=tuning_defaults(cfg.tuning), tls=tls
        )
        app.start()
        previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
        try:
            print(f"archer dashboard: serving {app.url} (robot {cfg.robot_id})", flush=True)
            stop.wait()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            app.stop()
    return 0
