"""The preflight marker: how a ``--require-preflight`` lowlevel knows a passing preflight happened.

``archer preflight`` writes, after every run (passed or not: a failed run replaces an older pass),
``<run dir>/preflight-<robot>.json``, mode 0600 in a 0700 directory: the result, the wall time,
the host's boot id (``/proc/sys/kernel/random/boot_id``), the CAN bus it ran on and the drives'
serial numbers 0x1018:4. The run dir is ``$ARCHER_RUN_DIR``, else ``$XDG_RUNTIME_DIR/archer``,
else ``/tmp/archer-<uid>``.

:func:`preflight_refusal` — the lowlevel's arming rule — accepts the marker only if it is a regular
file of this user not readable by others, decodes, is for this robot and this bus, passed, was
written in this boot of the host and at most ``max_age_s`` ago. "This power cycle" is approximated
so: a CANopen drive exposes nothing that tells a power-up from the lowlevel's own reset
(communication), so a drive power-cycled while the computer stays up is not detected — the lab's
rule is to rerun ``archer preflight`` after any power cycle, and ``max_age_s`` bounds the rest.
"""

from __future__ import annotations

import os
import stat
import time
from pathlib import Path
from typing import Any

import msgspec

from core import topics
from lowlevel.preflight.errors import PreflightError

#: Environment variable naming the run directory.
RUN_DIR_ENV = "ARCHER_RUN_DIR"
#: Largest marker read, bytes.
MARKER_BYTES_MAX = 65536
BOOT_ID_PATH = Path("/proc/sys/kernel/random/boot_id")


class Marker(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The marker file's content."""

    robot: str
    passed: bool
    written_unix: float
    boot_id: str
    bus: str
    serials: dict[str, int] = {}
    failed: tuple[str, ...] = ()


def run_dir() -> Path:
    """``$ARCHER_RUN_DIR``, else ``$XDG_RUNTIME_DIR/archer``, else ``/tmp/archer-<uid>``."""
    if os.environ.get(RUN_DIR_ENV):
        return Path(os.environ[RUN_DIR_ENV])
    if os.environ.get("XDG_RUNTIME_DIR"):
        return Path(os.environ["XDG_RUNTIME_DIR"]) / "archer"
    return Path(f"/tmp/archer-{os.getuid()}")


def marker_path(robot_id: str, directory: Path | None = None) -> Path:
    return (directory or run_dir()) / f"preflight-{topics.validate_robot_id(robot_id)}.json"


def boot_id() -> str:
    """This boot of the host ("" where the kernel does not say)."""
    try:
        return BOOT_ID_PATH.read_text().strip()
    except OSError:
        return ""


def write_marker(marker: Marker, path: Path) -> None:
    """Write ``marker`` to ``path`` atomically, 0600 (the directory created 0700 if missing)."""
    try:
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o600)
        try:
            os.fchmod(fd, 0o600)
            os.write(fd, msgspec.json.encode(marker))
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except OSError as exc:
        raise PreflightError(f"cannot write the preflight marker {path}: {exc}") from exc


def read_marker(path: Path) -> Marker:
    """The marker at ``path``; :class:`PreflightError` saying why it cannot be trusted."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except FileNotFoundError:
        raise PreflightError(f"no preflight marker {path}") from None
    except OSError as exc:
        raise PreflightError(f"cannot open the preflight marker {path}: {exc}") from exc
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode) or info.st_uid != os.getuid() or info.st_mode & 0o077:
            raise PreflightError(
                f"the preflight marker {path} is not a file of this user with mode 0600 (mode "
                f"{stat.S_IMODE(info.st_mode):o}, uid {info.st_uid}): not trusted"
            )
        data = os.read(fd, MARKER_BYTES_MAX + 1)
    finally:
        os.close(fd)
    if len(data) > MARKER_BYTES_MAX:
        raise PreflightError(f"the preflight marker {path} is over {MARKER_BYTES_MAX} bytes: not trusted")
    try:
        return msgspec.json.decode(data, type=Marker)
    except (msgspec.DecodeError, msgspec.ValidationError) as exc:
        raise PreflightError(f"the preflight marker {path} is unreadable: {exc}") from exc


def preflight_refusal(robot_id: str, bus: str, max_age_s: float, path: Path | None = None) -> str | None:
    """None if a passing preflight of this power cycle (module docstring) allows arming, else why not —
    a sentence ending in what to do."""
    path = path or marker_path(robot_id)
    fix = f"run `archer preflight --robot {robot_id}` with the lowlevel stopped"
    try:
        marker = read_marker(path)
    except PreflightError as exc:
        return f"arming refused: no passing preflight of this power cycle ({exc}): {fix}"
    age = time.time() - marker.written_unix
    if marker.robot != robot_id or marker.bus != bus:
        why = f"the last preflight was for robot {marker.robot!r} on {marker.bus}, not {robot_id!r} on {bus}"
    elif not marker.passed:
        why = f"the last preflight failed ({', '.join(marker.failed) or 'see its result'})"
    elif marker.boot_id != boot_id():
        why = "the last passing preflight was before this computer's boot"
    elif not 0.0 <= age <= max_age_s:
        why = f"the last passing preflight is {age:.0f} s old (more than {max_age_s:g} s)"
    else:
        return None
    return f"arming refused: {why}: {fix} (or arm with override_preflight and a written reason)"


def make_marker(robot_id: str, bus: str, result: Any, serials: dict[int, int]) -> Marker:
    """The marker of a :class:`core.messages.Preflight` ``result``."""
    return Marker(
        robot=robot_id,
        passed=bool(result.passed),
        written_unix=time.time(),
        boot_id=boot_id(),
        bus=bus,
        serials={str(n): s for n, s in serials.items()},
        failed=tuple(c.name for c in result.checks if not c.passed),
    )


def bus_name(bus_kwargs: dict[str, Any]) -> str:
    """The bus as one string (``socketcand 127.0.0.1:29536 can0``, ``socketcan can0``)."""
    where = f" {bus_kwargs['host']}:{bus_kwargs['port']}" if "host" in bus_kwargs else ""
    return f"{bus_kwargs.get('interface', '')}{where} {bus_kwargs.get('channel', '')}"
