"""Loading and validating the TOML configs in ``configs/``.

Precedence, lowest to highest: the file itself < a profile overlay (a table of
the same shape, e.g. ``configs/profiles/hil.toml``'s ``[lowlevel]``) < CLI
overrides (``--set lowlevel.rate_hz=500``). The merged table is converted into
a frozen ``msgspec.Struct``; unknown keys, missing keys, wrong types and
out-of-range values raise :class:`ConfigError` naming the file and key path.
"""

from __future__ import annotations

import copy
import os
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import msgspec

from core.errors import ConfigError

T = TypeVar("T")

#: Environment variable that points to another configs directory.
CONFIG_DIR_ENV = "ARCHER_CONFIG_DIR"


def config_dir() -> Path:
    """The configs directory: ``$ARCHER_CONFIG_DIR`` or the repository's ``configs/``."""
    env = os.environ.get(CONFIG_DIR_ENV)
    if env:
        return Path(env)
    return Path(__file__).resolve().parent.parent / "configs"


def config_path(name: str) -> Path:
    """Path of ``configs/<name>`` (``name`` like ``"robot.toml"``)."""
    return config_dir() / name


def config_file(path: Path | str) -> Path:
    """A config file named on a command line: ``path`` itself when it exists; else, for a relative
    ``configs/...`` path, the same file in :func:`config_dir` (so ``archer sim run
    configs/scenarios/ci_hop.toml`` runs outside the source tree, from an installed archer's
    configs). Otherwise ``path`` unchanged (loading it then names it in the missing-file error).
    """
    path = Path(path)
    if path.exists() or path.is_absolute() or not path.parts or path.parts[0] != "configs":
        return path
    shipped = config_dir().joinpath(*path.parts[1:])
    return shipped if shipped.exists() else path


def read_toml(path: Path | str) -> dict[str, Any]:
    """Parse a TOML file; a missing file or a syntax error is a :class:`ConfigError`."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None


def deep_merge(base: Mapping[str, Any], overlay: Mapping[str, Any]) -> dict[str, Any]:
    """Return ``base`` with ``overlay`` merged in; tables merge, everything else replaces."""
    out = copy.deepcopy(dict(base))
    for key, value in overlay.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse ``"a.b.c=VALUE"``; VALUE is read as a TOML value, else kept as a string."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected KEY=VALUE (e.g. mpc.horizon=20)")
    key, raw = text.split("=", 1)
    path = [p for p in key.strip().split(".") if p]
    if not path:
        raise ConfigError(f"override {text!r}: empty key")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return path, value


def apply_overrides(table: Mapping[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """Apply ``KEY=VALUE`` overrides (dotted keys) on top of ``table``."""
    out = copy.deepcopy(dict(table))
    for text in overrides:
        path, value = parse_override(text)
        node: dict[str, Any] = out
        for part in path[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"override {text!r}: {part!r} is not a table")
            node = child
        node[path[-1]] = value
    return out


def convert(table: Mapping[str, Any], cls: type[T], *, source: str) -> T:
    """Validate ``table`` into ``cls``; errors become :class:`ConfigError` with the key path."""
    try:
        return msgspec.convert(table, cls, strict=True)
    except msgspec.ValidationError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def load(
    cls: type[T],
    path: Path | str,
    *,
    overlay: Mapping[str, Any] | None = None,
    overrides: Iterable[str] = (),
) -> T:
    """Read ``path``, merge ``overlay`` then ``overrides``, validate into ``cls``."""
    table = read_toml(path)
    if overlay:
        table = deep_merge(table, overlay)
    table = apply_overrides(table, overrides)
    return convert(table, cls, source=str(path))
