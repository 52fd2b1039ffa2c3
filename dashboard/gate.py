"""The operator gate: every browser is a viewer until it proves the operator token; one operator at a time.

Pure bookkeeping (no Viser, no Zenoh), thread-safe. Clients are identified by
Viser's per-connection ``client_id``; the holder loses control when it
releases or disconnects. The token is compared in constant time.
"""

from __future__ import annotations

import hmac
import threading
from dataclasses import dataclass
from enum import Enum


class Unlock(Enum):
    """Outcome of :meth:`OperatorGate.unlock`."""

    GRANTED = "granted"
    ALREADY_HELD = "already held by you"
    BAD_TOKEN = "wrong operator token"
    NO_TOKEN_CONFIGURED = "no operator token is configured (set ARCHER_OPERATOR_TOKEN): viewer only"
    HELD_BY_OTHER = "another operator holds control"


@dataclass(frozen=True)
class Holder:
    """Who holds operator control."""

    client_id: int
    name: str


class OperatorGate:
    """One operator at a time, unlocked with ``token`` (None: nobody can operate)."""

    def __init__(self, token: str | None) -> None:
        self._token = token.encode() if token else None
        self._holder: Holder | None = None
        self._lock = threading.Lock()

    @property
    def configured(self) -> bool:
        """Whether any client can ever become operator."""
        return self._token is not None

    @property
    def holder(self) -> Holder | None:
        with self._lock:
            return self._holder

    def unlock(self, client_id: int, token: str, name: str = "") -> Unlock:
        """Give control to ``client_id`` if ``token`` is right and nobody else holds it."""
        if self._token is None:
            return Unlock.NO_TOKEN_CONFIGURED
        if not hmac.compare_digest(token.encode(), self._token):
            return Unlock.BAD_TOKEN
        with self._lock:
            if self._holder is not None and self._holder.client_id != client_id:
                return Unlock.HELD_BY_OTHER
            if self._holder is not None:
                return Unlock.ALREADY_HELD
            self._holder = Holder(client_id, name or f"client {client_id}")
            return Unlock.GRANTED

    def release(self, client_id: int) -> bool:
        """Drop control if ``client_id`` holds it (on release or disconnect); True if it did."""
        with self._lock:
            if self._holder is not None and self._holder.client_id == client_id:
                self._holder = None
                return True
            return False

    def is_operator(self, client_id: int | None) -> bool:
        """Whether ``client_id`` currently holds control (None, an unknown client, never does)."""
        if client_id is None:
            return False
        with self._lock:
            return self._holder is not None and self._holder.client_id == client_id
