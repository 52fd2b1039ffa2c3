"""Starting Viser safely: a port that is really ours, no public share tunnel, only our own pages' websockets.

Viser 1.1 silently moves to the next free port when the requested one is
busy, and lets any browser ask the server to open a public tunnel
(``request_share_url``) even with the share button hidden.
:func:`start_viser` refuses a busy port (checked by binding before, and by
``get_port()`` after start), and :class:`LocalViserServer` turns the share
request into a logged refusal.

Viser accepts a websocket from any page (no ``Origin`` check: any site the operator
visits could drive the dashboard from the browser) and has no TLS option, and it
exposes no hook for either: it calls ``websockets.asyncio.server.serve`` from its
server thread while the constructor waits for the bind. :func:`start_viser` lets that
one call through :func:`_serve_with` (the module attribute swapped for the constructor's
duration, under a lock), adding ``origins`` (:func:`allowed_origins`: the dashboard's own
``http(s)://host:port``, the loopback names of a loopback host, and no ``Origin`` at all —
non-browser clients send none, browsers always do) and, with ``tls``, an SSL context
(https and wss). The page itself is served by Viser's HTTP hook before the websocket
handshake, so a foreign page can still *load* the app, but its websocket is refused (403).
"""

from __future__ import annotations

import contextlib
import logging
import re
import socket
import ssl
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import viser
import websockets.asyncio.server

from dashboard.errors import DashboardError

log = logging.getLogger(__name__)

#: Host names that are this machine's loopback (a page on one may talk to a server bound to another).
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
_SERVE_LOCK = threading.Lock()


class LocalViserServer(viser.ViserServer):
    """A :class:`viser.ViserServer` that never opens a share tunnel.

    Viser dispatches every client's ``ShareUrlRequest`` message to
    ``self.request_share_url`` (looked up at call time), so overriding it here
    covers both the Python API and the websocket path.
    """

    def request_share_url(self, verbose: bool = True) -> str | None:
        log.warning("refused a request for a public share URL: the dashboard serves only where it is bound")
        return None


def check_port_free(host: str, port: int) -> None:
    """Raise :class:`DashboardError` if ``host:port`` cannot be bound now (port 0 always passes)."""
    if port == 0:
        return
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise DashboardError(f"dashboard: cannot resolve host {host!r}: {exc}") from None
    family, socktype, proto, _, addr = infos[0]
    with socket.socket(family, socktype, proto) as sock:
        # Same option as the server's own listener: a port in TIME_WAIT is free, a listening one is not.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(addr)
        except OSError as exc:
            raise DashboardError(
                f"dashboard: port {port} on {host} is already in use ({exc.strerror}); "
                "is another dashboard running? Stop it or choose another with --port"
            ) from None


def allowed_origins(host: str, port: int) -> list[re.Pattern[str] | None]:
    """The ``Origin`` values a websocket may carry: ``http(s)://<host>:<port>`` (any port when ``port`` is 0),
    every loopback name when ``host`` is one, and none (a client that is not a browser)."""
    hosts = list(LOOPBACK_HOSTS) if host in LOOPBACK_HOSTS else [host]
    names = "|".join(re.escape(f"[{h}]" if ":" in h else h) for h in hosts)
    where = str(port) if port else r"\d+"
    return [re.compile(rf"https?://({names}):{where}"), None]


def tls_context(cert: Path, key: Path) -> ssl.SSLContext:
    """A server TLS context from PEM files; :class:`DashboardError` naming the file when unusable."""
    context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    try:
        context.load_cert_chain(cert, key)
    except (OSError, ssl.SSLError) as exc:
        raise DashboardError(f"dashboard: TLS certificate {cert} / key {key}: {exc}") from None
    return context


@contextlib.contextmanager
def _serve_with(**extra: Any) -> Iterator[None]:
    """``websockets.asyncio.server.serve`` with ``extra`` keyword arguments while the block runs."""
    original: Callable[..., Any] = websockets.asyncio.server.serve

    def serve(*args: Any, **kwargs: Any) -> Any:
        return original(*args, **{**kwargs, **extra})

    with _SERVE_LOCK:
        websockets.asyncio.server.serve = serve  # type: ignore[misc,assignment]
        try:
            yield
        finally:
            websockets.asyncio.server.serve = original  # type: ignore[misc,assignment]


def start_viser(
    host: str, port: int, *, label: str | None = None, tls: tuple[Path, Path] | None = None
) -> LocalViserServer:
    """Start a :class:`LocalViserServer` on exactly ``host:port`` (``port`` 0: any free port), accepting
    websockets only from its own pages (:func:`allowed_origins`), over TLS with ``tls`` = (cert, key).

    Raises :class:`DashboardError` when the port is taken (before start, or
    when Viser ended up on another one) or the TLS files are unusable.
    """
    check_port_free(host, port)
    extra: dict[str, Any] = {"origins": allowed_origins(host, port)}
    if tls is not None:
        extra["ssl"] = tls_context(*tls)
    with _serve_with(**extra):
        server = LocalViserServer(host=host, port=port, label=label, verbose=False)
    actual = server.get_port()
    if port != 0 and actual != port:
        server.stop()
        raise DashboardError(
            f"dashboard: port {port} on {host} is already in use (the web server fell back to {actual}); "
            "refusing to serve on another port. Stop the other process or choose another with --port"
        )
    return server
