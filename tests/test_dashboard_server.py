"""The dashboard's web server accepts websockets only from its own pages, and serves TLS when given a certificate.

A real Viser server (:func:`dashboard.server.start_viser`) on a free loopback port and a real
websocket client (``websockets``): a handshake with a foreign ``Origin`` is refused with 403,
one with the dashboard's own origin (or none, as a non-browser client) is accepted, the page
itself loads; with ``tls`` the same over https/wss, certificate of a CA made here.
"""

from __future__ import annotations

import ssl
import urllib.request
from pathlib import Path

import pytest
import websockets.exceptions
import websockets.sync.client
from support import free_port

from dashboard.server import start_viser
from deploy import certs

SUBPROTOCOL = "viser-v1"  # any "viser-v*" passes Viser's subprotocol selection


def _handshake(url: str, origin: str | None, context: ssl.SSLContext | None = None) -> int:
    """101 when the websocket opened, else the HTTP status the server refused it with."""
    try:
        with websockets.sync.client.connect(
            url,
            origin=origin,
            subprotocols=[SUBPROTOCOL],
            ssl=context,
            open_timeout=10,  # type: ignore[list-item]
        ):
            return 101
    except websockets.exceptions.InvalidStatus as exc:
        return exc.response.status_code


def test_a_foreign_origin_is_refused_and_the_own_page_works() -> None:
    port = free_port()
    server = start_viser("127.0.0.1", port)
    try:
        url = f"ws://127.0.0.1:{port}"
        assert _handshake(url, "http://evil.example:8080") == 403
        assert _handshake(url, f"http://127.0.0.1:{port + 1}") == 403  # another local app's page
        assert _handshake(url, f"http://127.0.0.1:{port}") == 101
        assert _handshake(url, f"http://localhost:{port}") == 101
        assert _handshake(url, None) == 101
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as page:
            assert page.status == 200 and b"<html" in page.read().lower()
    finally:
        server.stop()


def test_tls_when_given_a_certificate(tmp_path: Path) -> None:
    ca = certs.make_ca(tmp_path / "ca", days=2)
    served = certs.issue(ca, tmp_path, "dashboard", "archer-dashboard", ip_addresses=["127.0.0.1"], days=2)
    port = free_port()
    server = start_viser("127.0.0.1", port, tls=(served.cert, served.key))
    try:
        context = ssl.create_default_context(cafile=str(ca.cert))
        assert _handshake(f"wss://127.0.0.1:{port}", f"https://127.0.0.1:{port}", context) == 101
        assert _handshake(f"wss://127.0.0.1:{port}", "https://evil.example", context) == 403
        with urllib.request.urlopen(f"https://127.0.0.1:{port}/", timeout=10, context=context) as page:
            assert page.status == 200
        with pytest.raises(OSError):  # plain HTTP is not served
            urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=5).read()
    finally:
        server.stop()
