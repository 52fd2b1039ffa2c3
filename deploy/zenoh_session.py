"""Opening the Zenoh session of an archer process.

Which config: ``--zenoh-config FILE``, else ``$ARCHER_ZENOH_CONFIG``, else the
generated config of the process's role (:func:`resolve_config_path`): the one-machine
mesh is authenticated (mutual TLS, user/password, the ACL of :mod:`deploy.acl`), with
credentials made on first use by :mod:`deploy.credentials` from
``configs/zenoh/local.json5``. A file given explicitly is used as it is (tests write
unauthenticated ones on private ports).

Listen-or-connect (:func:`open_session`). Only one process can listen on a TCP
port, so every process of a machine is given the same rendezvous endpoint
(``tcp/127.0.0.1:7447``) both to listen on and to connect to, and:

1. first tries to *listen* on the config's listen endpoints, with those endpoints
   removed from its connect list (dialing oneself only costs a 0.5 s timeout);
2. if a listener cannot be created (the port is taken: Zenoh raises
   ``Can not create a new TCP listener ... Address already in use``), it listens
   on an ephemeral port of the same host instead (``tcp/127.0.0.1:0``) and
   *connects* to the original endpoints.

Zenoh peers do not forward traffic between two other peers: with only the hub's
links, two connect-only peers would not hear each other (measured). The shipped
config therefore enables gossip (multicast stays off): peers learn each other's
loopback listeners over the existing links and form a full mesh, which also
survives the hub's death (the survivors keep retrying the rendezvous endpoint; the
next process that starts takes it over).

Tests (:func:`open_session` with ``endpoint=``) get the strict loopback config the
machine's rules ask for: peer mode, the one private endpoint, multicast and gossip
off. Without gossip only processes directly linked to each other exchange data: the
first session listens, the later ones connect to it, so a test must route
everything through the first session opened (a star with that session's process at
the center) or give each session a full mesh with :func:`loopback_config`.

Always close a session (``with open_session(...) as s:`` or ``s.close()``): a
Python process that exits with a session open and a callback subscriber declared
was seen to hang at interpreter exit.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import socket
from collections.abc import Sequence
from pathlib import Path

import zenoh

from core.topics import ZENOH_CONFIG_ENV
from deploy.errors import DeployError, ZenohSessionError

#: The default config, relative to the configs directory.
DEFAULT_CONFIG_NAME = "zenoh/local.json5"

_LOG = logging.getLogger(__name__)
#: ``proto/host:port`` with optional ``#config`` / ``?metadata`` suffix.
_ENDPOINT = re.compile(r"^(?P<proto>[a-z0-9]+)/(?P<host>.+):(?P<port>\d+)(?P<rest>[#?].*)?$")
#: Substrings of the error Zenoh raises when a listener cannot be created.
_LISTEN_FAILURES = ("Can not create a new", "Address already in use", "os error 98")


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that is free now (for private endpoints of tests and benchmarks)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def resolve_config_path(option: str | Path | None = None, *, role: str | None = None) -> Path:
    """``option`` (``--zenoh-config``), else ``$ARCHER_ZENOH_CONFIG``, else ``role``'s generated config.

    ``role`` (a role of :data:`deploy.acl.ROLES`, chosen by the command) is needed only for
    the default; its credentials are generated when missing (:func:`deploy.credentials.ensure`).
    Raises :class:`ZenohSessionError` naming the source when the file does not exist or no
    role was given.
    """
    if option:
        path, source = Path(option), "--zenoh-config"
    elif os.environ.get(ZENOH_CONFIG_ENV):
        path, source = Path(os.environ[ZENOH_CONFIG_ENV]), f"${ZENOH_CONFIG_ENV}"
    elif role is None:
        raise ZenohSessionError(
            f"no Zenoh config: pass --zenoh-config FILE or set ${ZENOH_CONFIG_ENV} (this caller has no role "
            f"for the authenticated default, configs/{DEFAULT_CONFIG_NAME})"
        )
    else:
        from deploy import credentials  # imports openssl helpers: only for the default

        try:
            path, source = credentials.ensure().config(role), f"the {role} role's generated config"
        except DeployError as exc:
            raise ZenohSessionError(f"Zenoh credentials: {exc}") from None
    if not path.is_file():
        raise ZenohSessionError(f"Zenoh config {path} ({source}) does not exist")
    return path.resolve()


def loopback_config(listen: Sequence[str], connect: Sequence[str]) -> zenoh.Config:
    """A strict loopback peer config: these endpoints only, multicast and gossip scouting off."""
    for endpoint in (*listen, *connect):
        _check_loopback(endpoint)
    table = {
        "mode": "peer",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    return zenoh.Config.from_json5(json.dumps(table))


def ephemeral_endpoint(endpoint: str) -> str:
    """``tcp/127.0.0.1:7447`` → ``tcp/127.0.0.1:0``: the same protocol and host, a port the OS picks."""
    m = _ENDPOINT.match(endpoint)
    if m is None:
        raise ZenohSessionError(f"Zenoh endpoint {endpoint!r}: expected PROTO/HOST:PORT")
    return f"{m.group('proto')}/{m.group('host')}:0{m.group('rest') or ''}"


def open_session(
    config_file: str | Path | None = None, *, endpoint: str | None = None, role: str | None = None
) -> zenoh.Session:
    """Open a Zenoh session, listening on the rendezvous endpoint if free, else connecting to it.

    ``config_file`` and ``role`` as for :func:`resolve_config_path`. ``endpoint`` (tests):
    ignore the file's endpoints and scouting and use the strict loopback config
    of :func:`loopback_config` on that one endpoint (listen if free, else
    connect-only). Raises :class:`ZenohSessionError` with the config and the
    endpoints when no session can be opened.
    """
    if endpoint is not None:
        _check_loopback(endpoint)
        source = f"loopback endpoint {endpoint}"
        first = loopback_config([endpoint], [])
        fallback = loopback_config([], [endpoint])
        return _open_first(source, first, fallback, endpoint_text=endpoint)
    path = resolve_config_path(config_file, role=role)
    source = f"Zenoh config {path}"
    first = _load(path)
    listen = _endpoints(path, first, "listen/endpoints")
    connect = _endpoints(path, first, "connect/endpoints")
    if not listen:
        return _open_first(source, first, None, endpoint_text=", ".join(connect) or "no endpoints")
    first.insert_json5("connect/endpoints", json.dumps([e for e in connect if e not in listen]))
    fallback = _load(path)
    fallback.insert_json5("listen/endpoints", json.dumps([ephemeral_endpoint(e) for e in listen]))
    fallback.insert_json5("connect/endpoints", json.dumps([*connect, *(e for e in listen if e not in connect)]))
    return _open_first(source, first, fallback, endpoint_text=", ".join(listen))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--zenoh-config FILE`` (the option every long-running archer command takes)."""
    parser.add_argument(
        "--zenoh-config",
        default=None,
        metavar="FILE",
        help=f"Zenoh config (default: ${ZENOH_CONFIG_ENV}, else this command's role's authenticated config, "
        "generated on first use: deploy/credentials.py)",
    )


def _open_first(
    source: str, first: zenoh.Config, fallback: zenoh.Config | None, *, endpoint_text: str
) -> zenoh.Session:
    try:
        session = zenoh.open(first)
    except zenoh.ZError as exc:
        if fallback is None or not any(s in str(exc) for s in _LISTEN_FAILURES):
            raise ZenohSessionError(f"{source}: cannot open a session on {endpoint_text}: {exc}") from None
        _LOG.info("%s: %s is taken; connecting to it instead", source, endpoint_text)
        try:
            return zenoh.open(fallback)
        except zenoh.ZError as exc2:
            raise ZenohSessionError(f"{source}: cannot connect to {endpoint_text}: {exc2}") from None
    _LOG.info("%s: listening on %s", source, endpoint_text)
    return session


def _load(path: Path) -> zenoh.Config:
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise ZenohSessionError(f"Zenoh config {path}: invalid: {exc}") from None


def _endpoints(path: Path, config: zenoh.Config, key: str) -> list[str]:
    """The endpoints at ``key`` of ``config`` (a list, or a per-mode table whose ``peer`` entry is used)."""
    value = json.loads(config.get_json(key))
    if isinstance(value, dict):
        value = value.get("peer", [])
    if not isinstance(value, list) or not all(isinstance(e, str) for e in value):
        raise ZenohSessionError(f"Zenoh config {path}: {key} must be a list of endpoint strings, got {value!r}")
    return value


def _check_loopback(endpoint: str) -> None:
    m = _ENDPOINT.match(endpoint)
    if m is None or m.group("host") not in {"127.0.0.1", "localhost", "[::1]"}:
        raise ZenohSessionError(f"Zenoh endpoint {endpoint!r}: expected a loopback PROTO/127.0.0.1:PORT")
