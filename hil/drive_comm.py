"""The drive's CiA 301 communication objects, as a mixin of :class:`hil.drive.Drive`.

PDOs (only in OPERATIONAL): RPDOs with transmission type 0..240 are latched and applied at the
next SYNC, 254/255 at once; a short RPDO is ignored with EMCY 0x8210, a long one applied with
EMCY 0x8220 (each reported once until a correct length arrives). TPDOs are packed from the
mapped objects' current bytes. Heartbeat producer (0x1017, ms) and consumer (0x1016 subs:
node << 16 | ms; armed by the first heartbeat; a timeout is recorded as a
:class:`ConsumerExpiry` and triggers the drive's connection-loss reaction). EMCY on 0x1014
(default 0x80 + id), only in PRE-OPERATIONAL / OPERATIONAL, carrying the error register 0x1001.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import can

from hil.drive_config import EMCY_HEARTBEAT, EMCY_PDO_LENGTH, EMCY_PDO_LENGTH_EXCEEDED
from hil.od import ObjectStore, SdoAbort
from lowlevel.drivers import cia301
from lowlevel.drivers.cia301 import COB_ID_INVALID, MapEntry, NmtState


@dataclass
class _Pdo:
    number: int
    cob_id: int
    valid: bool
    trans_type: int
    event_timer_ms: int
    entries: list[tuple[int, int, int]]
    sync_count: int = 0
    next_event: float = 0.0
    last_data: bytes | None = None

    @property
    def size(self) -> int:
        return sum(n for _, _, n in self.entries)


class ConsumerExpiry(NamedTuple):
    """A heartbeat-consumer timeout seen by a drive, all in drive time (s): the monitored ``node``,
    its ``timeout``, the ``last`` heartbeat consumed, the ``previous_tick`` (still within the
    timeout) and the tick that detected the expiry (``detected``). The detection is on time when
    ``previous_tick - last <= timeout < detected - last``: the first tick past the timeout."""

    node: int
    timeout: float
    last: float
    previous_tick: float
    detected: float


@dataclass
class _Consumer:
    """A monitored heartbeat: timeout (s), drive time of the last one (None: not armed yet)."""

    timeout: float
    last: float | None = None
    expired: bool = False


class Communication:
    """PDOs, SYNC COB-ID, heartbeats and EMCY of a drive (state lives on the drive)."""

    node_id: int
    store: ObjectStore
    nmt_state: NmtState | None
    consumer_expiries: list[ConsumerExpiry]
    emcy_sent: list[int]
    rpdo_errors: int
    _t: float
    _t_prev: float
    _out: list[can.Message]
    _heartbeat_on: bool
    _hb_next: float
    _consumers: dict[int, _Consumer]
    _rpdos: list[_Pdo]
    _tpdos: list[_Pdo]
    _latched: dict[int, bytes]
    _pdo_length_reported: bool
    _rx_cobs: frozenset[int] | None

    if TYPE_CHECKING:

        def _abort_connection(self, reason: str, code: int) -> None: ...

    # --- heartbeat ---------------------------------------------------------------------------

    def _heartbeat_producer(self, t: float) -> None:
        period = self.store.get(0x1017) / 1000.0
        if period <= 0 or not self._heartbeat_on or t < self._hb_next:
            return
        assert self.nmt_state is not None
        self._out.append(cia301.heartbeat_frame(self.node_id, self.nmt_state))
        self._hb_next = self._hb_next + period if t - self._hb_next < period else t + period

    def _load_consumers(self) -> None:
        consumers: dict[int, _Consumer] = {}
        for sub in range(1, self.store.get(0x1016, 0) + 1):
            value = self.store.get(0x1016, sub)
            node, ms = (value >> 16) & 0xFF, value & 0xFFFF
            if node and ms:
                consumers[node] = _Consumer(ms / 1000.0)
        self._consumers = consumers
        self._rx_cobs = None

    def _heartbeat_received(self, node: int, t: float) -> None:
        consumer = self._consumers[node]
        consumer.last = max(t, consumer.last) if consumer.last is not None else t
        consumer.expired = False

    def _heartbeat_consumer(self, t: float) -> None:
        for node, consumer in self._consumers.items():
            if consumer.last is None or consumer.expired:
                continue
            if t - consumer.last > consumer.timeout:
                consumer.expired = True
                self.consumer_expiries.append(ConsumerExpiry(node, consumer.timeout, consumer.last, self._t_prev, t))
                self._abort_connection(f"heartbeat of node {node} lost", EMCY_HEARTBEAT)

    # --- EMCY --------------------------------------------------------------------------------

    def _emcy(self, code: int) -> None:
        cob = self.store.get(0x1014)
        if self.nmt_state not in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL) or cob & COB_ID_INVALID:
            return
        register = self.store.get(0x1001)
        self._out.append(cia301.emcy_frame(self.node_id, code, register, cob_id=cob & 0x7FF))
        self.emcy_sent.append(code)

    # --- PDOs --------------------------------------------------------------------------------

    def _load_pdos(self) -> None:
        self._rx_cobs = None
        self._rpdos = [self._read_pdo(0x1400, 0x1600, n) for n in range(4)]
        self._tpdos = [self._read_pdo(0x1800, 0x1A00, n) for n in range(4)]

    def _read_pdo(self, comm: int, mapping: int, n: int) -> _Pdo:
        cob = self.store.get(comm + n, 1)
        event_timer = self.store.get(comm + n, 5) if (comm + n, 5) in self.store else 0
        entries = []
        for sub in range(1, self.store.get(mapping + n, 0) + 1):
            entry = MapEntry.decode(self.store.get(mapping + n, sub))
            entries.append((entry.index, entry.sub, entry.bits // 8))
        return _Pdo(
            number=n + 1,
            cob_id=cob & 0x7FF,
            valid=not cob & COB_ID_INVALID and bool(entries),
            trans_type=self.store.get(comm + n, 2),
            event_timer_ms=event_timer,
            entries=entries,
            next_event=self._t,
        )

    def _pack(self, pdo: _Pdo) -> bytes:
        return b"".join(self.store.get_raw(index, sub) for index, sub, _ in pdo.entries)

    def _send_tpdo(self, pdo: _Pdo, data: bytes) -> None:
        pdo.last_data = data
        self._out.append(can.Message(arbitration_id=pdo.cob_id, data=data, is_extended_id=False))

    def _rpdo_received(self, pdo: _Pdo, data: bytes) -> None:
        if len(data) < pdo.size:
            if not self._pdo_length_reported:
                self._pdo_length_reported = True
                self._emcy(EMCY_PDO_LENGTH)
            return
        if len(data) > pdo.size and not self._pdo_length_reported:
            self._pdo_length_reported = True
            self._emcy(EMCY_PDO_LENGTH_EXCEEDED)
        elif len(data) == pdo.size:
            self._pdo_length_reported = False
        payload = data[: pdo.size]
        if pdo.trans_type <= 240:
            self._latched[pdo.number] = payload
        else:
            self._apply_rpdo(pdo, payload)

    def _apply_rpdo(self, pdo: _Pdo, payload: bytes) -> None:
        offset = 0
        for index, sub, size in pdo.entries:
            try:
                self.store.write(index, sub, payload[offset : offset + size])
            except SdoAbort:
                self.rpdo_errors += 1
            offset += size

    def _sync_cob(self) -> int:
        return int(self.store.get(0x1005)) & 0x7FF
