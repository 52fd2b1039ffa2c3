"""The drive's object-dictionary rules and its SDO server (CiA 301), as a mixin of :class:`hil.drive.Drive`.

The rules (:meth:`ObjectDictionaryServer._validate`, called by :class:`hil.od.ObjectStore` before a
write) refuse values the drive cannot take with the CiA 301 abort code: PDO COB-IDs and
transmission types, mapping changes out of order or past 8 bytes, unsupported modes and
quick-stop options, consumer node ids, SYNC producer / 29-bit ids, zero rated values. The write
hook (:meth:`ObjectDictionaryServer._on_write`, called after one) applies the controlword and
reloads the PDOs, heartbeat consumers and producer. The SDO server answers expedited and
segmented upload / download requests on 0x600 + node, aborting a segmented transfer after
``sdo_timeout`` s without a segment.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import TYPE_CHECKING

import can

from hil.drive_config import DriveConfig
from hil.od import ObjectStore, SdoAbort, Value
from lowlevel.drivers import cia301
from lowlevel.drivers.cia301 import (
    COB_ID_EXTENDED,
    COB_ID_INVALID,
    AbortTransfer,
    DownloadSegment,
    InitiateDownload,
    InitiateUpload,
    MapEntry,
    SdoAbortCode,
    SdoRequestError,
    UploadSegment,
)
from lowlevel.drivers.cia402 import MODE_CST


class _SdoKind(Enum):
    DOWNLOAD = "download"
    UPLOAD = "upload"


@dataclass
class _SdoSession:
    kind: _SdoKind
    index: int
    sub: int
    t_last: float
    toggle: int = 0
    size: int | None = None
    data: bytearray = field(default_factory=bytearray)
    offset: int = 0


class ObjectDictionaryServer:
    """The object-dictionary hooks and the SDO server of a drive (state lives on the drive)."""

    node_id: int
    config: DriveConfig
    store: ObjectStore
    _t: float
    _out: list[can.Message]
    _sdo_session: _SdoSession | None
    _hb_next: float
    _rx_cobs: frozenset[int] | None
    parameter_saves: int

    if TYPE_CHECKING:

        def _apply_controlword(self, controlword: int) -> None: ...

        def _load_pdos(self) -> None: ...

        def _load_consumers(self) -> None: ...

    # --- SDO server --------------------------------------------------------------------------

    def _abort(self, index: int, sub: int, code: int) -> None:
        self._sdo_session = None
        self._out.append(cia301.sdo_abort_frame(self.node_id, index, sub, code))

    def _sdo(self, data: bytes) -> None:
        try:
            request = cia301.parse_sdo_request(data)
        except SdoRequestError as exc:
            self._abort(exc.index, exc.sub, exc.code)
            return
        if isinstance(request, AbortTransfer):
            self._sdo_session = None
            return
        session = self._sdo_session
        if isinstance(request, DownloadSegment | UploadSegment):
            expected = _SdoKind.DOWNLOAD if isinstance(request, DownloadSegment) else _SdoKind.UPLOAD
            if session is None or session.kind is not expected:
                self._abort(0, 0, SdoAbortCode.UNKNOWN_COMMAND)
            elif request.toggle != session.toggle:
                self._abort(session.index, session.sub, SdoAbortCode.TOGGLE_BIT)
            elif isinstance(request, DownloadSegment):
                self._download_segment(session, request)
            else:
                self._upload_segment(session)
            return
        self._sdo_session = None
        try:
            if isinstance(request, InitiateDownload):
                self._initiate_download(request)
            elif isinstance(request, InitiateUpload):
                self._initiate_upload(request)
        except SdoAbort as exc:
            self._abort(request.index, request.sub, exc.code)

    def _initiate_download(self, request: InitiateDownload) -> None:
        var = self.store.variable(request.index, request.sub)
        if request.expedited:
            payload = request.data
            if request.size is None and var.fixed_size:
                payload = payload[: len(self.store.get_raw(request.index, request.sub))]
            self.store.write(request.index, request.sub, payload)
            self._out.append(cia301.sdo_download_response(self.node_id, request.index, request.sub))
            return
        if not var.writable:
            raise SdoAbort(SdoAbortCode.READ_ONLY, request.index, request.sub)
        size = len(self.store.get_raw(request.index, request.sub))
        if request.size is not None and var.fixed_size and request.size != size:
            raise SdoAbort(SdoAbortCode.LENGTH_MISMATCH, request.index, request.sub)
        self._sdo_session = _SdoSession(_SdoKind.DOWNLOAD, request.index, request.sub, self._t, size=request.size)
        self._out.append(cia301.sdo_download_response(self.node_id, request.index, request.sub))

    def _download_segment(self, session: _SdoSession, request: DownloadSegment) -> None:
        session.data.extend(request.data)
        session.t_last = self._t
        if not request.last:
            if session.size is not None and len(session.data) > session.size:
                self._abort(session.index, session.sub, SdoAbortCode.LENGTH_TOO_HIGH)
                return
            self._out.append(cia301.sdo_download_segment_response(self.node_id, session.toggle))
            session.toggle ^= 1
            return
        self._sdo_session = None
        if session.size is not None and len(session.data) != session.size:
            self._abort(session.index, session.sub, SdoAbortCode.LENGTH_MISMATCH)
            return
        try:
            self.store.write(session.index, session.sub, bytes(session.data))
        except SdoAbort as exc:
            self._abort(session.index, session.sub, exc.code)
            return
        self._out.append(cia301.sdo_download_segment_response(self.node_id, session.toggle))

    def _initiate_upload(self, request: InitiateUpload) -> None:
        raw = self.store.read(request.index, request.sub)
        if 1 <= len(raw) <= 4:
            self._out.append(cia301.sdo_upload_expedited(self.node_id, request.index, request.sub, raw))
            return
        self._sdo_session = _SdoSession(
            _SdoKind.UPLOAD, request.index, request.sub, self._t, size=len(raw), data=bytearray(raw)
        )
        self._out.append(cia301.sdo_upload_segmented(self.node_id, request.index, request.sub, len(raw)))

    def _upload_segment(self, session: _SdoSession) -> None:
        chunk = bytes(session.data[session.offset : session.offset + 7])
        session.offset += len(chunk)
        last = session.offset >= len(session.data)
        self._out.append(cia301.sdo_upload_segment(self.node_id, session.toggle, chunk, last))
        session.toggle ^= 1
        session.t_last = self._t
        if last:
            self._sdo_session = None

    def _sdo_timeout(self, t: float) -> None:
        session = self._sdo_session
        if session is not None and t - session.t_last > self.config.sdo_timeout:
            self._abort(session.index, session.sub, SdoAbortCode.TIMEOUT)

    # --- object-dictionary hooks -------------------------------------------------------------

    def _validate(self, index: int, sub: int, value: Value) -> None:
        if not isinstance(value, int):
            return  # every object with a rule is an integer
        if 0x1400 <= index <= 0x1403 or 0x1800 <= index <= 0x1803:
            self._validate_pdo_comm(index, sub, int(value))
        elif 0x1600 <= index <= 0x1603 or 0x1A00 <= index <= 0x1A03:
            self._validate_pdo_map(index, sub, int(value))
        elif index == 0x1010 and value != cia301.SAVE_SIGNATURE:
            raise SdoAbort(SdoAbortCode.GENERAL, index, sub, f"0x{value:08X} is not the save signature 0x65766173")
        elif index == 0x6060 and value not in (0, MODE_CST):
            raise SdoAbort(SdoAbortCode.VALUE_RANGE, index, sub, f"mode {value} unsupported (0 or 10)")
        elif index == 0x605A and value not in (0, 1, 2, 5, 6):
            raise SdoAbort(SdoAbortCode.VALUE_RANGE, index, sub, f"quick stop option {value} unsupported")
        elif index == 0x1016 and sub >= 1 and (int(value) >> 16) & 0xFF > 127:
            raise SdoAbort(SdoAbortCode.VALUE_RANGE, index, sub, "consumer node id > 127")
        elif index == 0x1005 and int(value) & (0x4000_0000 | COB_ID_EXTENDED):
            raise SdoAbort(SdoAbortCode.VALUE_RANGE, index, sub, "the drive cannot produce SYNC or use 29-bit ids")
        elif index in (0x6075, 0x6076) and int(value) == 0:
            raise SdoAbort(SdoAbortCode.VALUE_TOO_LOW, index, sub, "rated value must be > 0")

    def _validate_pdo_comm(self, index: int, sub: int, value: int) -> None:
        if sub == 1:
            if value & COB_ID_EXTENDED:
                raise SdoAbort(SdoAbortCode.VALUE_RANGE, index, sub, "29-bit PDO COB-IDs unsupported")
            current = self.store.get(index, 1)
            valid_now, valid_new = not current & COB_ID_INVALID, not value & COB_ID_INVALID
            if valid_new and (value & 0x7FF) in (0, *range(0x700, 0x800)):
                raise SdoAbort(SdoAbortCode.VALUE_RANGE, index, sub, f"COB-ID 0x{value & 0x7FF:03X} is reserved")
            if valid_now and valid_new and (value & 0x7FF) != (current & 0x7FF):
                raise SdoAbort(SdoAbortCode.VALUE_RANGE, index, sub, "change the COB-ID of a valid PDO")
        elif sub == 2 and 240 < value < 254:
            raise SdoAbort(SdoAbortCode.VALUE_RANGE, index, sub, f"transmission type {value} unsupported")

    def _validate_pdo_map(self, index: int, sub: int, value: int) -> None:
        receive = index < 0x1A00
        comm = (0x1400 if receive else 0x1800) + (index & 0x3)
        if not self.store.get(comm, 1) & COB_ID_INVALID:
            raise SdoAbort(SdoAbortCode.DEVICE_STATE, index, sub, "disable the PDO (COB-ID bit 31) first")
        if sub == 0:
            if value > 8:
                raise SdoAbort(SdoAbortCode.PDO_LENGTH_EXCEEDED, index, sub, f"{value} entries > 8")
            entries = [MapEntry.decode(self.store.get(index, s)) for s in range(1, value + 1)]
            for s, entry in enumerate(entries, start=1):
                self._check_mappable(index, s, entry, receive)
            if sum(e.bits for e in entries) > 64:
                raise SdoAbort(SdoAbortCode.PDO_LENGTH_EXCEEDED, index, sub, "mapping exceeds 8 bytes")
            return
        if self.store.get(index, 0) != 0:
            raise SdoAbort(SdoAbortCode.DEVICE_STATE, index, sub, "set the number of mapped objects to 0 first")
        if value:
            self._check_mappable(index, sub, MapEntry.decode(value), receive)

    def _check_mappable(self, index: int, sub: int, entry: MapEntry, receive: bool) -> None:
        if (entry.index, entry.sub) not in self.store:
            raise SdoAbort(SdoAbortCode.NO_OBJECT, index, sub, f"0x{entry.index:04X}:{entry.sub:02X} does not exist")
        var = self.store.variable(entry.index, entry.sub)
        allowed = var.writable if receive else var.readable
        if not var.pdo_mappable or not allowed or not var.fixed_size or entry.bits != len(var):
            raise SdoAbort(SdoAbortCode.NOT_MAPPABLE, index, sub, f"0x{entry.index:04X}:{entry.sub:02X} not mappable")

    def _on_write(self, index: int, sub: int, value: Value) -> None:
        if index == 0x6040:
            self._apply_controlword(int(value))
        elif 0x1400 <= index <= 0x1BFF:
            self._load_pdos()
        elif index == 0x1016:
            self._load_consumers()
        elif index == 0x1017:
            self._hb_next = self._t
        elif index == 0x1005:
            self._rx_cobs = None
        elif index == 0x1010:
            self.parameter_saves += 1
            self.store.set(0x1010, sub, 1)  # reads back its capability: saves on command
