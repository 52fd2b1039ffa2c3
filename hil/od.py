"""The object dictionary of a simulated drive: EDS-defined objects holding live values.

The objects, types, access rights and defaults come from an EDS file (parsed with
``canopen.objectdictionary.import_od``; the default is ``hil/eds/elmo_gold_twitter.eds``).
:class:`ObjectStore` keeps each (index, subindex) as encoded bytes and implements the checks
an SDO server makes, raising :class:`SdoAbort` with the CiA 301 abort code:
0x06020000 no object, 0x06090011 no subindex, 0x06010002 read-only, 0x06010001 write-only,
0x06070010 length mismatch, 0x06090031/32 value above/below the EDS limits.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import canopen
from canopen.objectdictionary import ODArray, ODRecord, ODVariable

from hil.errors import HilError, ObjectDictionaryError
from lowlevel.drivers.cia301 import SdoAbortCode

#: The EDS of the simulated ELMO Gold Solo Twitter.
EDS_PATH = Path(__file__).with_name("eds") / "elmo_gold_twitter.eds"

Key = tuple[int, int]
Value = int | float | str | bytes | bytearray


class SdoAbort(HilError):
    """An object-dictionary access refused with SDO abort ``code`` on ``index:sub``."""

    def __init__(self, code: int, index: int, sub: int, detail: str = ""):
        super().__init__(f"SDO abort 0x{code:08X} on 0x{index:04X}:{sub:02X}{': ' + detail if detail else ''}")
        self.code = code
        self.index = index
        self.sub = sub


@dataclass
class _Entry:
    var: ODVariable
    default: bytes
    raw: bytes


class ObjectStore:
    """Live values of every object of an EDS, for one node.

    :param eds_path: EDS file; ``$NODEID`` defaults are resolved for ``node_id``.
    :param defaults: per-node factory values overriding the EDS defaults (restored on reset).
    :param validate: called as ``validate(index, sub, value)`` before an external write is
        committed; raises :class:`SdoAbort` to refuse it.
    :param on_write: called as ``on_write(index, sub, value)`` after an external write.
    """

    def __init__(
        self,
        eds_path: str | Path = EDS_PATH,
        node_id: int = 1,
        *,
        defaults: Mapping[Key, Value] | None = None,
        validate: Callable[[int, int, Value], None] | None = None,
        on_write: Callable[[int, int, Value], None] | None = None,
    ):
        try:
            od = canopen.objectdictionary.import_od(str(eds_path), node_id)
        except (OSError, ValueError, KeyError) as exc:
            raise ObjectDictionaryError(f"cannot read EDS {eds_path}: {exc}") from exc
        self.node_id = node_id
        self._entries: dict[Key, _Entry] = {}
        self._indices: set[int] = set()
        for obj in od.values():
            variables = list(obj.values()) if isinstance(obj, ODRecord | ODArray) else [obj]
            self._indices.add(obj.index)
            for var in variables:
                self._entries[(var.index, var.subindex)] = _Entry(var, b"", b"")
        for key, entry in self._entries.items():
            value = defaults[key] if defaults and key in defaults else entry.var.default
            if value is None:
                value = "" if entry.var.data_type == canopen.objectdictionary.VISIBLE_STRING else 0
            try:
                entry.default = entry.var.encode_raw(value)
            except (ValueError, TypeError) as exc:
                raise ObjectDictionaryError(f"0x{key[0]:04X}:{key[1]:02X} default {value!r}: {exc}") from exc
            entry.raw = entry.default
        for key in defaults or {}:
            if key not in self._entries:
                raise ObjectDictionaryError(f"default for 0x{key[0]:04X}:{key[1]:02X}, which the EDS does not define")
        self._validate = validate
        self._on_write = on_write
        self.providers: dict[Key, Callable[[], Value]] = {}

    # lookup

    def variable(self, index: int, sub: int) -> ODVariable:
        """The EDS description of ``index:sub`` (raises :class:`SdoAbort` if absent)."""
        return self._entry(index, sub).var

    def _entry(self, index: int, sub: int) -> _Entry:
        entry = self._entries.get((index, sub))
        if entry is None:
            code = SdoAbortCode.NO_SUBINDEX if index in self._indices else SdoAbortCode.NO_OBJECT
            raise SdoAbort(code, index, sub)
        return entry

    def __contains__(self, key: Key) -> bool:
        return key in self._entries

    # internal (device-side) access: no access-right checks

    def get(self, index: int, sub: int = 0) -> Any:
        """Decoded current value (dynamic objects are computed by their provider)."""
        provider = self.providers.get((index, sub))
        if provider is not None:
            return provider()
        entry = self._entry(index, sub)
        return entry.var.decode_raw(entry.raw)

    def get_raw(self, index: int, sub: int = 0) -> bytes:
        """Encoded current value."""
        entry = self._entry(index, sub)
        provider = self.providers.get((index, sub))
        return entry.var.encode_raw(provider()) if provider is not None else entry.raw

    def set(self, index: int, sub: int, value: Value) -> None:
        """Set a value from the device side (no access check, no hooks)."""
        entry = self._entry(index, sub)
        entry.raw = entry.var.encode_raw(value)

    def reset(self, first: int = 0x0000, last: int = 0xFFFF) -> None:
        """Restore the factory values of every object with index in ``first..last``."""
        for (index, _), entry in self._entries.items():
            if first <= index <= last:
                entry.raw = entry.default

    # external (SDO / RPDO) access: checked

    def read(self, index: int, sub: int) -> bytes:
        """Encoded value for an SDO upload; 0x06010001 if write-only."""
        entry = self._entry(index, sub)
        if not entry.var.readable:
            raise SdoAbort(SdoAbortCode.WRITE_ONLY, index, sub)
        return self.get_raw(index, sub)

    def decode_for_write(self, index: int, sub: int, data: bytes) -> Value:
        """Check access, length and EDS limits of an external write; return the decoded value."""
        entry = self._entry(index, sub)
        var = entry.var
        if not var.writable:
            raise SdoAbort(SdoAbortCode.READ_ONLY, index, sub)
        if var.fixed_size and len(data) != len(entry.default):
            raise SdoAbort(
                SdoAbortCode.LENGTH_MISMATCH, index, sub, f"{len(data)} bytes for a {len(entry.default)}-byte object"
            )
        value: Value = var.decode_raw(data)
        if isinstance(value, int | float):
            if var.max is not None and value > var.max:
                raise SdoAbort(SdoAbortCode.VALUE_TOO_HIGH, index, sub, f"{value} > {var.max}")
            if var.min is not None and value < var.min:
                raise SdoAbort(SdoAbortCode.VALUE_TOO_LOW, index, sub, f"{value} < {var.min}")
        return value

    def write(self, index: int, sub: int, data: bytes) -> Value:
        """An external write (SDO download or RPDO): checks, validation hook, commit, write hook."""
        value = self.decode_for_write(index, sub, data)
        if self._validate is not None:
            self._validate(index, sub, value)
        self._entry(index, sub).raw = bytes(data)
        if self._on_write is not None:
            self._on_write(index, sub, value)
        return value
