"""``archer drives``: the parameters and PDO mapping archer needs in each drive, checked, applied and stored.

Per configured drive (configs/canopen.toml), the settings of :func:`drive_settings`: the rated current
0x6075 and torque 0x6076 (the scaling of torque and current: read only, configured in the drive's
own tool), mode of operation 0x6060 = CST, max torque 0x6072 from the robot's limits profile
(:func:`lowlevel.drive_limits.max_torque_permille`), abort connection option 0x6007, consumer heartbeat
0x1016:1, producer heartbeat 0x1017, and the archer PDO mapping
(:func:`lowlevel.preflight.bus.expected_pdos`). :func:`check_drives` reads each back and lists every
:class:`Mismatch`; :func:`apply_drives` writes them with the commissioning's own functions
(:func:`~lowlevel.backends.canopen_commission.sdo_write`, :func:`~lowlevel.backends.canopen_commission.map_pdos`);
:func:`store_drives` writes the "save" signature to 0x1010:1, which keeps them over a power cycle
(CiA 301 store parameters). Everything over SDO, without an NMT command: a reset communication would
restore the stored communication parameters and hide what the drive holds now. Refused when another
master's SYNC or heartbeat is on the bus (a lowlevel runs), as ``archer preflight`` refuses.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import canopen
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from core.params import Robot
from lowlevel.backends.canopen_commission import map_pdos, sdo_write
from lowlevel.canopen_config import CanopenConfig, DriveEntry
from lowlevel.drive_limits import max_torque_permille
from lowlevel.drivers import cia301
from lowlevel.drivers.cia402 import MODE_CST
from lowlevel.errors import LowlevelError
from lowlevel.preflight.bus import expected_pdos, open_stand_network
from lowlevel.preflight.errors import PreflightError

_SDO_ERRORS = (SdoAbortedError, SdoCommunicationError, canopen.ObjectDictionaryError, KeyError)
#: Objects a drive exposes read only (set in the vendor's tool): checked, never written.
READ_ONLY = frozenset({(0x6075, 0), (0x6076, 0)})
#: COB-ID entries whose RTR bit (30) a drive may set on its own.
_COB_IDS = frozenset({(0x1400, 1), (0x1800, 1), (0x1802, 1)})


class DriveSetupError(LowlevelError):
    """The bus could not be opened, or a drive refused a write (the message names the node and object)."""


@dataclass(frozen=True)
class Setting:
    """One object archer needs: ``index``:``sub`` = ``value``, described as ``what``."""

    index: int
    sub: int
    value: int
    what: str


@dataclass(frozen=True)
class Mismatch:
    """A setting a drive does not hold: ``actual`` is None when it could not be read (``error`` says why)."""

    node: int
    setting: Setting
    actual: int | None
    error: str = ""

    def as_dict(self) -> dict[str, object]:
        s = self.setting
        out: dict[str, object] = {"node": self.node, "object": f"0x{s.index:04X}:{s.sub:02X}", "what": s.what}
        out |= {"expected": s.value, "actual": self.actual}
        if self.error:
            out["error"] = self.error
        return out

    def __str__(self) -> str:
        s = self.setting
        actual = f"unreadable ({self.error})" if self.actual is None else f"{self.actual} (0x{self.actual:X})"
        where = f"node {self.node} 0x{s.index:04X}:{s.sub:02X} {s.what}"
        return f"{where}: expected {s.value} (0x{s.value:X}), actual {actual}"


def drive_settings(robot: Robot, cfg: CanopenConfig, entry: DriveEntry) -> list[Setting]:
    """The module docstring's settings of drive ``entry``, in the order they are written."""
    consumer = (cfg.master_node_id << 16) | cfg.consumer_timeout_ms
    settings = [
        Setting(0x6075, 0, entry.rated_current_ma, "rated current (mA)"),
        Setting(0x6076, 0, entry.rated_torque_mnm, "rated torque (mN·m)"),
        Setting(0x6060, 0, MODE_CST, "modes of operation"),
        Setting(0x6072, 0, max_torque_permille(robot, entry, entry.rated_torque_mnm), "max torque (‰)"),
        Setting(0x6007, 0, cfg.abort_connection_option, "abort connection option"),
        Setting(0x1016, 1, consumer, "consumer heartbeat time"),
        Setting(0x1017, 0, cfg.drive_heartbeat_ms, "producer heartbeat time (ms)"),
    ]
    for (index, sub), value in expected_pdos(entry, cfg.wheel_position_every, cfg.telemetry_every).items():
        settings.append(Setting(index, sub, value, "PDO mapping"))
    return settings


@contextmanager
def drive_network(cfg: CanopenConfig) -> Iterator[dict[int, tuple[DriveEntry, canopen.RemoteNode]]]:
    """A master on the configured bus and each configured drive as a :class:`canopen.RemoteNode` (by node id)."""
    try:  # refused while another master (a lowlevel) drives the bus
        network = open_stand_network(cfg, "archer drives")
    except PreflightError as exc:
        raise DriveSetupError(str(exc)) from exc
    try:
        remotes = {}
        for entry in cfg.drives:
            remote = canopen.RemoteNode(entry.node, str(cfg.eds_path))
            network.add_node(remote)
            remote.sdo.RESPONSE_TIMEOUT = cfg.sdo_timeout
            remotes[entry.node] = (entry, remote)
        yield remotes
    finally:
        network.disconnect()


def _read(remote: canopen.RemoteNode, index: int, sub: int) -> int:
    obj = remote.sdo[index]
    var = obj[sub] if isinstance(obj, canopen.sdo.SdoRecord | canopen.sdo.SdoArray) else obj
    value = int(var.raw)
    return value & ~cia301.COB_ID_NO_RTR if (index, sub) in _COB_IDS else value


def check_drives(
    robot: Robot, cfg: CanopenConfig, remotes: dict[int, tuple[DriveEntry, canopen.RemoteNode]]
) -> list[Mismatch]:
    """Every setting a drive does not hold (an unreadable one, e.g. a silent node, with its error)."""
    out = []
    for node, (entry, remote) in sorted(remotes.items()):
        for setting in drive_settings(robot, cfg, entry):
            try:
                actual = _read(remote, setting.index, setting.sub)
            except _SDO_ERRORS as exc:
                out.append(Mismatch(node, setting, None, str(exc)))
                continue
            if actual != setting.value:
                out.append(Mismatch(node, setting, actual))
    return out


def apply_drives(robot: Robot, cfg: CanopenConfig, remotes: dict[int, tuple[DriveEntry, canopen.RemoteNode]]) -> None:
    """Write every writable setting (each read back) and the PDO mapping; :class:`DriveSetupError` on a refusal."""
    for node, (entry, remote) in sorted(remotes.items()):
        try:
            for s in drive_settings(robot, cfg, entry):
                if (s.index, s.sub) not in READ_ONLY and s.what != "PDO mapping":
                    sdo_write(remote, s.index, s.sub, s.value, s.what, check=True)
            map_pdos(remote, entry, wheel_position_every=cfg.wheel_position_every, telemetry_every=cfg.telemetry_every)
        except LowlevelError as exc:
            raise DriveSetupError(f"drive node {node}: {exc}") from exc
        except _SDO_ERRORS as exc:
            raise DriveSetupError(f"drive node {node} ({entry.kind}): the PDO mapping was refused: {exc}") from exc


def store_drives(remotes: dict[int, tuple[DriveEntry, canopen.RemoteNode]]) -> None:
    """0x1010:1 = "save" on every drive (its parameters kept over a power cycle); :class:`DriveSetupError`
    if one refuses."""
    for node, (_, remote) in sorted(remotes.items()):
        try:
            sdo_write(remote, 0x1010, 1, cia301.SAVE_SIGNATURE, "store parameters (save all)")
        except (LowlevelError, *_SDO_ERRORS) as exc:
            raise DriveSetupError(f"drive node {node}: storing the parameters (0x1010:1) failed: {exc}") from exc
