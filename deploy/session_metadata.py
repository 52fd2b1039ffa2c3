"""The ``archer.session`` metadata record of a session file: who recorded what, with which configs.

:func:`session_metadata`: profile, robot id, software version, git revision, host, start time
(UTC), the config overrides, and the text of every config file used (:func:`config_files`)
with its secrets redacted (:mod:`deploy.redact`: no token, password or key reaches a file).
"""

from __future__ import annotations

import importlib.metadata
import json
import platform
import socket
import subprocess
import sys
from collections.abc import Sequence
from datetime import datetime
from pathlib import Path

from core import config as core_config
from deploy.redact import redact_config, redact_override

#: Name of the session metadata record.
SESSION_METADATA = "archer.session"
#: Name of the metadata record written when a file is finished (the recorder's counters).
SESSION_END_METADATA = "archer.session.end"


def software_version() -> str:
    """The installed ``archer`` distribution's version, else "unknown"."""
    try:
        return importlib.metadata.version("archer")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def git_revision(repo: Path | None = None) -> str:
    """``git rev-parse HEAD`` of the source tree (``+dirty`` when tracked files changed), else "unknown"."""
    where = repo or Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, timeout=5.0, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=where,
            capture_output=True,
            text=True,
            timeout=5.0,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{rev}+dirty" if dirty else rev


def config_files(profile: str | None, extra: Sequence[Path] = ()) -> list[Path]:
    """The config files a session used: ``configs/*.toml``, the profile's overlay, and ``extra`` (Zenoh config)."""
    root = core_config.config_dir()
    files = sorted(root.glob("*.toml"))
    if profile:
        overlay = root / "profiles" / f"{profile}.toml"
        if overlay.is_file():
            files.append(overlay)
    files.extend(p for p in extra if p.is_file())
    return files


def session_metadata(
    *, robot_id: str, profile: str | None, files: Sequence[Path], start: datetime, overrides: Sequence[str] = ()
) -> dict[str, str]:
    """The ``archer.session`` metadata record (string → string).

    Each config file's text, secrets redacted (:func:`deploy.redact.redact_config`), is under
    ``config:<path>``; the overrides are redacted likewise.
    """
    root = core_config.config_dir()
    meta = {
        "robot_id": robot_id,
        "profile": profile or "",
        "software_version": software_version(),
        "git_revision": git_revision(),
        "host": socket.gethostname(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "start_time_utc": start.isoformat().replace("+00:00", "Z"),
        "overrides": json.dumps([redact_override(o) for o in overrides]),
        "config_files": json.dumps([_rel(p, root) for p in files]),
    }
    for path in files:
        try:
            meta[f"config:{_rel(path, root)}"] = redact_config(path.read_text(encoding="utf-8"), path.name)
        except (OSError, UnicodeDecodeError) as exc:
            meta[f"config:{_rel(path, root)}"] = f"<unreadable: {exc}>"
    return meta


def _rel(path: Path, root: Path) -> str:
    try:
        return str(path.resolve().relative_to(root.resolve()))
    except ValueError:
        return str(path)
