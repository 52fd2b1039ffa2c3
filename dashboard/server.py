"""Starting Viser safely: a port that is really ours, and no public share tunnel.

Viser 1.1 silently moves to the next free port when the requested one is
busy, and lets any browser ask the server to open a public tunnel
(``request_share_url``) even with the share button hidden.
:func:`start_viser` refuses a busy port (checked by binding before, and by
``get_port()`` after start), and :class:`LocalViserServer` turns the share
request into a logged refusal.
"""

from __future__ import annotations

import logging
import socket

import viser

from dashboard.errors import DashboardError

log = logging.getLogger(__name__)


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


def start_viser(host: str, port: int, *, label: str | None = None) -> LocalViserServer:
    """Start a :class:`LocalViserServer` on exactly ``host:port`` (``port`` 0: any free port).

    Raises :class:`DashboardError` when the port is taken (before start, or
    when Viser ended up on another one).
    """
    check_port_free(host, port)
    server = LocalViserServer(host=host, port=port, label=label, verbose=False)
    actual = server.get_port()
    if port != 0 and actual != port:
        server.stop()
        raise DashboardError(
            f"dashboard: port {port} on {host} is already in use (the web server fell back to {actual}); "
            "refusing to serve on another port. Stop the other process or choose another with --port"
        )
    return server
