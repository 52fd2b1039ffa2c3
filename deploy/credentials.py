"""The credentials of the one-machine mesh, generated on first use (``archer up``, any tool).

Every archer process on a machine authenticates to every other one: each listener and
each connector uses mutual TLS with a certificate of its role (common name
``archer-<role>``, signed by a CA made for this machine) and a user/password of a
dictionary, and each holds the policy of :mod:`deploy.acl` (default deny). A Zenoh peer
without them cannot open a session with any archer process: it neither commands nor
reads anything.

Where: ``$ARCHER_CREDENTIALS_DIR``, else ``$XDG_CONFIG_HOME/archer/credentials``, else
``~/.config/archer/credentials`` (:func:`credentials_dir`). The directory is mode 0700
and every file in it 0600: ``ca.pem``, ``<role>.pem`` / ``<role>.key``, ``users.txt``
and ``<role>.json5`` (``configs/zenoh/local.json5`` with the role's TLS files,
user/password and the policy). The CA's private key is deleted once the roles'
certificates are issued: nobody (not even the user) can mint another identity; delete
the directory to start over (every process of the stack must then restart).

Generation takes a lock file in the directory, so processes started together
generate once.
"""

from __future__ import annotations

import fcntl
import json
import os
import secrets
import stat
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from core import config as core_config
from deploy import acl, certs
from deploy.errors import DeployError

#: Environment variable naming the credentials directory.
CREDENTIALS_ENV = "ARCHER_CREDENTIALS_DIR"
#: The template of every role's config (its endpoints and scouting).
LOCAL_TEMPLATE = "zenoh/local.json5"
#: Host of the loopback mesh (the certificates name it).
LOOPBACK = "127.0.0.1"


@dataclass(frozen=True)
class Credentials:
    """A credentials directory and the Zenoh config file of each role in it."""

    directory: Path
    role_configs: Mapping[str, Path]

    def config(self, role: str) -> Path:
        """The Zenoh config of ``role``; :class:`DeployError` naming the roles when unknown."""
        if role not in self.role_configs:
            raise DeployError(f"Zenoh role {role!r}: unknown; roles: {', '.join(self.role_configs)}")
        return self.role_configs[role]


def credentials_dir(environ: Mapping[str, str] | None = None) -> Path:
    """``$ARCHER_CREDENTIALS_DIR``, else ``$XDG_CONFIG_HOME/archer/credentials``, else ``~/.config/...``."""
    env = os.environ if environ is None else environ
    if env.get(CREDENTIALS_ENV):
        return Path(env[CREDENTIALS_ENV]).expanduser()
    base = Path(env["XDG_CONFIG_HOME"]) if env.get("XDG_CONFIG_HOME") else Path.home() / ".config"
    return base / "archer" / "credentials"


def ensure(directory: Path | None = None, *, port: int | None = None) -> Credentials:
    """The credentials in ``directory`` (default :func:`credentials_dir`), generated when missing.

    ``port``: the mesh's TCP port when generating (default: the template's, 7447); an
    existing set keeps the port it was made with. Raises :class:`DeployError` when the
    directory or a file in it is readable by others (the fix: ``chmod``, or delete it).
    """
    where = (credentials_dir() if directory is None else directory).resolve()
    where.mkdir(mode=0o700, parents=True, exist_ok=True)
    _check_private(where, 0o077)
    with open(where / ".lock", "a+") as lock:
        os.chmod(where / ".lock", 0o600)
        fcntl.flock(lock, fcntl.LOCK_EX)
        configs = {role: where / f"{role}.json5" for role in acl.ROLES}
        if not all(path.is_file() for path in configs.values()):
            _generate(where, port)
    for path in where.iterdir():
        _check_private(path, 0o077)
    return Credentials(where, configs)


def _generate(where: Path, port: int | None) -> None:
    ca = certs.make_ca(where / "ca", common_name="archer-local-ca")
    for role in acl.ROLES:
        certs.issue(ca, where, role, acl.common_name(role), ip_addresses=[LOOPBACK], dns_names=["localhost"])
    certs.copy_private(ca.cert, where / "ca.pem")
    for path in (ca.key, ca.cert):
        path.unlink()
    (where / "ca").rmdir()
    passwords = {role: secrets.token_urlsafe(18) for role in acl.ROLES}
    certs.write_secret(where / "users.txt", "".join(f"{user}:{pw}\n" for user, pw in passwords.items()))
    template = core_config.config_path(LOCAL_TEMPLATE)
    policy = acl.access_control()
    for role in acl.ROLES:
        values: dict[str, Any] = {
            "transport/auth/usrpwd/user": role,
            "transport/auth/usrpwd/password": passwords[role],
            "transport/auth/usrpwd/dictionary_file": str(where / "users.txt"),
            "transport/link/tls/root_ca_certificate": str(where / "ca.pem"),
            "transport/link/tls/listen_certificate": str(where / f"{role}.pem"),
            "transport/link/tls/listen_private_key": str(where / f"{role}.key"),
            "transport/link/tls/connect_certificate": str(where / f"{role}.pem"),
            "transport/link/tls/connect_private_key": str(where / f"{role}.key"),
            "access_control": policy,
        }
        if port is not None:
            endpoint = f"tls/{LOOPBACK}:{port}"
            values |= {"listen/endpoints": [endpoint], "connect/endpoints": [endpoint]}
        table = certs.filled(template, values)
        certs.write_secret(where / f"{role}.json5", json.dumps(table, indent=2) + "\n")
    for path in where.iterdir():
        path.chmod(0o600)


def _check_private(path: Path, others: int) -> None:
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & others:
        raise DeployError(
            f"credentials {path}: mode {mode:04o} lets others read it; `chmod go-rwx {path}` or delete "
            f"{path.parent if path.is_file() else path} to regenerate"
        )
