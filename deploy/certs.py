"""Credentials and Zenoh configs for a stack spread over machines (docs/deployment.md).

``python -m deploy.certs bundle OUT --robot-address ADDR`` writes:

- ``OUT/ca/``: the deployment's certificate authority (``ca.pem``, ``ca.key``; keep
  the key offline, it is needed only to issue more certificates);
- ``OUT/robot/``: what the robot computer needs: ``ca.pem``, ``robot.pem`` /
  ``robot.key`` (its TLS server certificate, naming ``ADDR``), ``users.txt`` (the
  user/password dictionary) and ``zenoh.json5`` (``configs/zenoh/robot.json5`` with
  the address, paths and the access-control table of :func:`deploy.acl.access_control`
  filled in, subjects by certificate *and* user name: the robot only listens);
- ``OUT/desktop/``: per role (service, operator, monitor, mocap) a certificate whose
  common name is ``archer-<role>`` (also naming 127.0.0.1: the desktop's loopback mesh
  is mutual TLS too, as on one host), and ``<role>.json5`` (``configs/zenoh/desktop.json5``
  with the robot's endpoint, the role's certificate, user name and password, and the same
  role table's access control, so every desktop peer enforces it on every other one).

One source for the policy on one host and on two: :mod:`deploy.acl`.

Certificates are made with the ``openssl`` command (ECDSA P-256 keys in PKCS#8,
X.509 v3 with subject alternative names; the ``cryptography`` package is not a
dependency). Generated configs contain only the values that differ from Zenoh's
defaults, as JSON (which is JSON5); files holding secrets are mode 0600.

``--install-dir DIR`` writes the paths as they will be once copied to ``DIR`` on each
machine (e.g. ``/etc/archer/zenoh``); by default they are the bundle's own paths.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import os
import secrets
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from core import config as core_config
from core.module_names import qualified
from deploy import acl
from deploy.errors import DeployError

#: Roles that connect to the robot (desktop processes; :data:`deploy.acl.ROLES` says what each may do).
ROLES = ("service", "operator", "monitor", "mocap")
#: The robot's own user name (it authenticates to the desktop peers that dial it).
ROBOT_USER = "robot"
#: The robot's Zenoh port.
DEFAULT_PORT = 7447
#: Certificate lifetime, days.
DEFAULT_DAYS = 825
#: Common name of a role's client certificate.
CN_PREFIX = "archer-"
#: Timeout of one openssl invocation, s.
OPENSSL_TIMEOUT_S = 30.0
#: The desktop's loopback host (its processes' mesh).
LOOPBACK = "127.0.0.1"

ROBOT_TEMPLATE = "zenoh/robot.json5"
DESKTOP_TEMPLATE = "zenoh/desktop.json5"


@dataclass(frozen=True)
class CertFiles:
    """A certificate and its private key (PEM files)."""

    cert: Path
    key: Path


@dataclass(frozen=True)
class Bundle:
    """What :func:`make_bundle` wrote: directories, files and the generated passwords."""

    root: Path
    robot_address: str
    port: int
    local_port: int
    install_dir: Path | None
    passwords: Mapping[str, str]
    robot_config: Path
    role_configs: Mapping[str, Path] = field(default_factory=dict)

    @property
    def robot_endpoint(self) -> str:
        """``tls/ADDR:PORT`` (IPv6 addresses in brackets)."""
        return tls_endpoint(self.robot_address, self.port)

    def role_config(self, role: str, *, password: str | None = None) -> dict[str, Any]:
        """The Zenoh config table of ``role`` (``password`` overrides the generated one)."""
        if role not in self.passwords or role == ROBOT_USER:
            raise DeployError(f"role {role!r}: not in this bundle (have {sorted(r for r in self.passwords)})")
        desktop = self.root / "desktop"
        where = self.install_dir if self.install_dir is not None else desktop
        loopback = tls_endpoint(LOOPBACK, self.local_port)
        values = {
            "connect/endpoints": [loopback, self.robot_endpoint],
            "listen/endpoints": [loopback],
            "transport/auth/usrpwd/user": role,
            "transport/auth/usrpwd/password": self.passwords[role] if password is None else password,
            "transport/auth/usrpwd/dictionary_file": str(where / "users.txt"),
            "transport/link/tls/root_ca_certificate": str(where / "ca.pem"),
            "transport/link/tls/connect_certificate": str(where / f"{role}.pem"),
            "transport/link/tls/connect_private_key": str(where / f"{role}.key"),
            "transport/link/tls/listen_certificate": str(where / f"{role}.pem"),
            "transport/link/tls/listen_private_key": str(where / f"{role}.key"),
            "access_control": mesh_access_control(r for r in self.passwords if r != ROBOT_USER),
        }
        return filled(core_config.config_path(DESKTOP_TEMPLATE), values)

    def write_role_config(self, role: str, path: Path, *, password: str | None = None) -> Path:
        """Write :meth:`role_config` to ``path`` (mode 0600) and return it."""
        write_secret(path, json.dumps(self.role_config(role, password=password), indent=2) + "\n")
        return path


def mesh_access_control(desktop_roles: Iterable[str], *, usernames: bool = False) -> dict[str, Any]:
    """The access control of a two-machine mesh: :func:`deploy.acl.access_control` for the robot (the
    lowlevel, role ``robot``) and ``desktop_roles``; ``usernames`` for the robot, which only listens."""
    return acl.access_control((acl.ROBOT_ROLE, *desktop_roles), usernames=usernames)


def tls_endpoint(address: str, port: int) -> str:
    """``tls/ADDR:PORT`` for an IPv4 / IPv6 address or a host name."""
    try:
        ip = ipaddress.ip_address(address)
    except ValueError:
        return f"tls/{address}:{port}"
    return f"tls/[{ip}]:{port}" if ip.version == 6 else f"tls/{ip}:{port}"


def openssl() -> str:
    """The ``openssl`` executable, or :class:`DeployError` saying it is needed."""
    found = shutil.which("openssl")
    if found is None:
        raise DeployError("the openssl command is needed to make certificates (apt-get install openssl)")
    return found


def make_ca(directory: Path, *, common_name: str = "archer-ca", days: int = DEFAULT_DAYS) -> CertFiles:
    """A self-signed certificate authority in ``directory`` (``ca.pem``, ``ca.key``)."""
    directory.mkdir(parents=True, exist_ok=True)
    files = CertFiles(directory / "ca.pem", directory / "ca.key")
    _new_key(files.key)
    _run(
        [
            "req", "-x509", "-new", "-key", str(files.key), "-subj", f"/CN={common_name}",
            "-days", str(days), "-sha256",
            "-addext", "basicConstraints=critical,CA:TRUE",
            "-addext", "keyUsage=critical,keyCertSign,cRLSign",
            "-addext", "subjectKeyIdentifier=hash",
            "-out", str(files.cert),
        ]
    )  # fmt: skip
    return files


def issue(
    ca: CertFiles,
    directory: Path,
    name: str,
    common_name: str,
    *,
    ip_addresses: Sequence[str] = (),
    dns_names: Sequence[str] = (),
    days: int = DEFAULT_DAYS,
) -> CertFiles:
    """A certificate ``directory/name.pem`` (+ ``.key``) for ``common_name``, signed by ``ca``.

    Usable for both TLS server and client authentication; the subject alternative
    names are ``ip_addresses`` and ``dns_names`` (a server is verified against them).
    """
    directory.mkdir(parents=True, exist_ok=True)
    files = CertFiles(directory / f"{name}.pem", directory / f"{name}.key")
    _new_key(files.key)
    sans = [f"IP:{ipaddress.ip_address(a)}" for a in ip_addresses] + [f"DNS:{d}" for d in dns_names]
    extensions = [
        "basicConstraints=critical,CA:FALSE",
        "keyUsage=critical,digitalSignature,keyEncipherment",
        "extendedKeyUsage=serverAuth,clientAuth",
        "subjectKeyIdentifier=hash",
        "authorityKeyIdentifier=keyid",
    ]
    if sans:
        extensions.append("subjectAltName=" + ",".join(sans))
    with tempfile.TemporaryDirectory(prefix="archer-cert-") as tmp:
        csr = Path(tmp) / "req.csr"
        ext = Path(tmp) / "ext.cnf"
        ext.write_text("\n".join(extensions) + "\n")
        _run(["req", "-new", "-key", str(files.key), "-subj", f"/CN={common_name}", "-out", str(csr)])
        _run(
            [
                "x509", "-req", "-in", str(csr), "-CA", str(ca.cert), "-CAkey", str(ca.key),
                "-set_serial", str(secrets.randbits(63)), "-days", str(days), "-sha256",
                "-extfile", str(ext), "-out", str(files.cert),
            ]
        )  # fmt: skip
    return files


def make_bundle(
    out: Path,
    robot_address: str,
    *,
    port: int = DEFAULT_PORT,
    local_port: int = DEFAULT_PORT,
    roles: Sequence[str] = ROLES,
    install_dir: Path | None = None,
    days: int = DEFAULT_DAYS,
) -> Bundle:
    """Write a deployment bundle to ``out`` (which must not exist or be empty); see the module docstring."""
    out = out.resolve()
    if out.exists() and any(out.iterdir()):
        raise DeployError(f"bundle directory {out} is not empty: choose a new one")
    unknown = sorted(set(roles) - set(ROLES))
    if unknown:
        raise DeployError(f"roles {unknown}: unknown; have {list(ROLES)}")
    for what, value in (("port", port), ("local port", local_port)):
        if not 1 <= value <= 65535:
            raise DeployError(f"{what} {value}: must be 1-65535")
    robot_dir, desktop_dir = out / "robot", out / "desktop"
    ca = make_ca(out / "ca", days=days)
    try:
        ip_addresses, dns_names = [str(ipaddress.ip_address(robot_address))], []
    except ValueError:
        ip_addresses, dns_names = [], [robot_address]
    issue(ca, robot_dir, "robot", f"{CN_PREFIX}robot", ip_addresses=ip_addresses, dns_names=dns_names, days=days)
    for role in roles:
        issue(ca, desktop_dir, role, f"{CN_PREFIX}{role}", ip_addresses=[LOOPBACK], dns_names=[f"{CN_PREFIX}{role}"],
              days=days)  # fmt: skip
    for directory in (robot_dir, desktop_dir):
        shutil.copyfile(ca.cert, directory / "ca.pem")
    passwords = {role: secrets.token_urlsafe(18) for role in (*roles, ROBOT_USER)}
    # Both sides check the other: the robot knows the roles, the desktop peers know each
    # other (their loopback links authenticate too) and the robot.
    dictionary = "".join(f"{user}:{pw}\n" for user, pw in passwords.items())
    write_secret(robot_dir / "users.txt", dictionary)
    write_secret(desktop_dir / "users.txt", dictionary)
    where = install_dir if install_dir is not None else robot_dir
    robot_values: dict[str, Any] = {
        "listen/endpoints": [tls_endpoint(robot_address, port)],
        "transport/auth/usrpwd/dictionary_file": str(where / "users.txt"),
        "transport/auth/usrpwd/user": ROBOT_USER,
        "transport/auth/usrpwd/password": passwords[ROBOT_USER],
        "transport/link/tls/root_ca_certificate": str(where / "ca.pem"),
        "transport/link/tls/listen_certificate": str(where / "robot.pem"),
        "transport/link/tls/listen_private_key": str(where / "robot.key"),
        "access_control": mesh_access_control(roles, usernames=True),
    }
    robot_config = robot_dir / "zenoh.json5"
    robot_table = filled(core_config.config_path(ROBOT_TEMPLATE), robot_values)
    write_secret(robot_config, json.dumps(robot_table, indent=2) + "\n")
    bundle = Bundle(
        root=out,
        robot_address=robot_address,
        port=port,
        local_port=local_port,
        install_dir=install_dir,
        passwords=passwords,
        robot_config=robot_config,
    )
    role_configs = {role: bundle.write_role_config(role, desktop_dir / f"{role}.json5") for role in roles}
    return Bundle(**{**bundle.__dict__, "role_configs": role_configs})


# --------------------------------------------------------------------------- internals


def _run(args: Sequence[str]) -> None:
    argv = [openssl(), *args]
    try:
        done = subprocess.run(argv, capture_output=True, text=True, timeout=OPENSSL_TIMEOUT_S, check=False)
    except subprocess.TimeoutExpired:
        raise DeployError(f"openssl {args[0]}: no answer within {OPENSSL_TIMEOUT_S:g} s") from None
    if done.returncode != 0:
        raise DeployError(f"openssl {' '.join(args[:2])} failed ({done.returncode}): {done.stderr.strip()}")


def _new_key(path: Path) -> None:
    _run(["genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", str(path)])
    path.chmod(0o600)


def write_secret(path: Path, text: str) -> None:
    """Write ``text`` to ``path``, readable by the user only (0600 from its creation on)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    path.chmod(0o600)


def copy_private(source: Path, path: Path) -> None:
    """Copy ``source`` to ``path`` (mode 0600)."""
    write_secret(path, source.read_text())


def _load(path: Path) -> zenoh.Config:
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise DeployError(f"Zenoh config {path}: invalid: {exc}") from None


def filled(template: Path, values: Mapping[str, Any]) -> dict[str, Any]:
    """``template`` (a Zenoh JSON5 file) with ``values`` (``a/b/c`` → value) inserted, as the
    table of its non-default settings (validated by Zenoh on the way)."""
    config = _load(template)
    for key, value in values.items():
        try:
            config.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise DeployError(f"Zenoh config {template}: cannot set {key}: {exc}") from None
    table = _difference(json.loads(str(config)), json.loads(str(zenoh.Config())))
    if not isinstance(table, dict):
        raise DeployError(f"Zenoh config {template}: expected a table")
    return table


def _difference(value: Any, default: Any) -> Any:
    """The parts of ``value`` that differ from ``default`` (tables compared key by key)."""
    if isinstance(value, dict) and isinstance(default, dict):
        out = {}
        for k, v in value.items():
            if k not in default:
                out[k] = v
                continue
            d = _difference(v, default[k])
            if d is not _SAME:
                out[k] = d
        return out if out else _SAME
    return _SAME if value == default else value


_SAME: Any = object()


def main(argv: Sequence[str] | None = None) -> int:
    prog = f"python -m {qualified('deploy.certs')}"
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("bundle", help="write a CA, certificates, passwords and Zenoh configs for robot + desktop")
    p.add_argument("out", type=Path, help="new directory for the bundle")
    p.add_argument("--robot-address", required=True, help="the robot computer's IP address or host name")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"the robot's Zenoh TLS port ({DEFAULT_PORT})")
    p.add_argument("--local-port", type=int, default=DEFAULT_PORT, help="the desktop's loopback rendezvous port")
    p.add_argument("--install-dir", type=Path, default=None, help="where the files will be on each machine")
    p.add_argument("--days", type=int, default=DEFAULT_DAYS, help=f"certificate lifetime ({DEFAULT_DAYS} days)")
    args = parser.parse_args(argv)
    try:
        bundle = make_bundle(
            args.out,
            args.robot_address,
            port=args.port,
            local_port=args.local_port,
            install_dir=args.install_dir,
            days=args.days,
        )
    except DeployError as exc:
        print(f"deploy.certs: error: {exc}", file=sys.stderr)
        return 2
    print(f"robot:   {bundle.robot_config} (listens on {bundle.robot_endpoint})")
    for role, path in bundle.role_configs.items():
        print(f"{role + ':':9}{path}")
    print(f"CA key:  {bundle.root / 'ca' / 'ca.key'} (keep it off both machines)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
