"""Bus security: per-service credentials, TLS certificates and the access-control policy.

Every process on the bus logs in to the router with its own zenoh username (its *role*, one of
:data:`shared.topics.ROLES`) and password (zenoh ``transport/auth/usrpwd``); the router refuses a
wrong password, an unknown user or no credentials.  The router (and any session that listens for
others) enforces a default-deny access-control policy generated from :data:`shared.topics.ACCESS`:
a user may put, subscribe, query, answer or hold a token only where its role is listed.  Between
machines the link is TLS (``tls/HOST:PORT``) with a CA made per deployment; on one machine the
loopback TCP link carries no per-message crypto (see docs/security.md for the choice and figures).

A credentials folder (``hopper security init``; default :data:`DEFAULT_DIR`, outside the work tree)::

    <role>.password   one line, the role's password            (0600)
    router.users      the router's dictionary, user:password    (0600)
    ca.pem, ca.key    the deployment's CA (ca.key: keep it off the robot once certificates are made)
    router.pem/.key   the router's TLS certificate (names from --tls-host) and key

The folder is 0700 and every secret 0600; a secret readable by group or others is refused.
:mod:`shared.zenoh_config` is the only user of this module's config pieces.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import secrets
import stat
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from shared import topics as t
from shared.errors import ConfigError, HopperError

ENV_DIR = "HOPPER_SECURITY_DIR"  # credentials folder of this process ("" or unset: none)
ENV_USER = "HOPPER_ZENOH_USER"  # this process's role (set per child by `hopper run` / `hopper up`)
DEFAULT_DIR = Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config") / "hopper" / "security"
DEFAULT_TLS_HOSTS = ("localhost", "127.0.0.1", "router")  # "router": the compose service name
# roles of a robot deployment; "replay" (re-publishes recorded sensor data) only with --with-replay
DEPLOYMENT_ROLES = tuple(r for r in t.ROLES if r != "replay")
# the names a role's processes use for their {service} keys (status/<name>, alive/<name>): its own
# name, and for the tools the names of their sessions
SERVICE_NAMES: dict[str, tuple[str, ...]] = {
    "operator": ("operator", "run", "probe", "stop", "arm", "course"),
    "viewer": ("viewer", "status", "echo", "foxglove"),
    "replay": ("replay", "replay-$*"),
}
ACL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
                "declare_liveliness_subscriber", "liveliness_query")
CERT_DAYS = 365


def check_role(user: str) -> str:
    if user not in t.ROLES:
        raise ConfigError("zenoh user", f"must be a role of the bus ({', '.join(t.ROLES)})", user)
    return user


def role_of(name: str) -> str | None:
    """The role of a service or tool session called ``name`` (``run`` -> operator), or None."""
    if name in t.ROLES:
        return name
    for role, names in SERVICE_NAMES.items():
        if name in names or any(n.endswith("-$*") and name.startswith(n[:-2]) for n in names):
            return role
    return None


def _check_private(path: Path) -> None:
    """Refuse a secret that group or others can read (as ssh does), or a folder they can write to."""
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise HopperError(f"missing {path}: make the credentials with `hopper security init --dir "
                          f"{path.parent}`") from None
    if mode & ((stat.S_IWGRP | stat.S_IWOTH) if stat.S_ISDIR(mode) else (stat.S_IRWXG | stat.S_IRWXO)):
        raise HopperError(f"{path} is open to other users (mode {stat.S_IMODE(mode):04o}): "
                          f"chmod {'700' if path.is_dir() else '600'} it")


@dataclass(frozen=True)
class Security:
    """A credentials folder; each process reads only its own role's password from it."""

    dir: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "dir", Path(self.dir).expanduser())

    def password_file(self, user: str) -> Path:
        return self.dir / f"{check_role(user)}.password"

    @property
    def dictionary(self) -> Path:
        return self.dir / "router.users"

    @property
    def ca(self) -> Path:
        return self.dir / "ca.pem"

    @property
    def router_cert(self) -> Path:
        return self.dir / "router.pem"

    @property
    def router_key(self) -> Path:
        return self.dir / "router.key"

    def password(self, user: str) -> str:
        path = self.password_file(user)
        if user == "replay" and not path.exists():
            raise HopperError(f"no replay login in {self.dir}: a robot deployment has none (replay re-publishes "
                              "recorded sensor data); a bench's: hopper security init --with-replay")
        _check_private(self.dir)
        _check_private(path)
        pw = path.read_text().strip()
        if not pw or ":" in pw or "\n" in pw:
            raise HopperError(f"{path}: must hold one password line without ':'")
        return pw

    def auth(self, user: str, listening: bool) -> dict[str, Any]:
        """``transport/auth/usrpwd`` for ``user``; a listening session also checks others against the dictionary."""
        cfg: dict[str, Any] = {"user": user, "password": self.password(user)}
        if listening:
            _check_private(self.dictionary)
            cfg["dictionary_file"] = str(self.dictionary)
        return {"usrpwd": cfg}

    def tls(self, listening: bool) -> dict[str, Any]:
        """``transport/link/tls``: clients verify the router against the deployment's CA."""
        if not self.ca.exists():
            raise HopperError(f"missing {self.ca}: TLS endpoints need the deployment's CA (hopper security init)")
        cfg: dict[str, Any] = {"root_ca_certificate": str(self.ca)}
        if listening:
            _check_private(self.router_key)
            cfg |= {"listen_private_key": str(self.router_key), "listen_certificate": str(self.router_cert)}
        return cfg


def from_env() -> Security | None:
    """The credentials folder named by ``$HOPPER_SECURITY_DIR`` (None if unset or empty)."""
    d = os.environ.get(ENV_DIR, "")
    return Security(Path(d)) if d else None


def user_from_env() -> str | None:
    return os.environ.get(ENV_USER) or None


def child_env(sec: Security | None, user: str) -> dict[str, str]:
    """Environment for a child process of role ``user`` (``hopper run`` / ``hopper up``)."""
    return {ENV_DIR: str(sec.dir) if sec else "", ENV_USER: user}


# ------------------------------------------------------------------------------------------ policy
def _keys(topic: t.Topic, namespace: str | None, role: str | None) -> list[str]:
    """Key expressions of ``topic`` for ``role``: its own ``{service}`` names, any other placeholder."""
    if "{service}" in topic.suffix and role is not None:
        return [topic.key(namespace, service=n) for n in SERVICE_NAMES.get(role, (role,))]
    return [topic.pattern(namespace)]


def _grants(topic: t.Topic, namespace: str | None, role: str, writer: bool) -> list[tuple[str, str, str]]:
    """(flow, message, key) triples; ingress is what ``role`` may send to the node, egress what it may get."""
    if writer:  # a writer of a {service} key only on its own names
        keys = _keys(topic, namespace, role)
        msgs = {"query": ("declare_queryable", "reply"), "liveliness": ("liveliness_token",)}.get(
            topic.kind, ("put", "delete"))
        return [("ingress", msg, k) for msg in msgs for k in keys]
    key = topic.pattern(namespace)
    if topic.kind == "query":
        return [("ingress", "query", key), ("egress", "reply", key)]
    if topic.kind == "liveliness":
        return [("ingress", "declare_liveliness_subscriber", key), ("ingress", "liveliness_query", key),
                ("egress", "liveliness_token", key)]
    return [("ingress", "declare_subscriber", key), ("egress", "put", key), ("egress", "delete", key)]


def grants(namespace: str | None = None) -> dict[str, set[tuple[str, str, str]]]:
    """Every role's allowed (flow, message, key expression), from :data:`shared.topics.ACCESS`."""
    out: dict[str, set[tuple[str, str, str]]] = {r: set() for r in t.ROLES}
    for topic in t.ALL:
        access = t.ACCESS.get(topic.name)
        if access is None:
            raise ConfigError("topics.ACCESS", "every topic needs its access row", topic.name)
        for role in access.writers:
            out[check_role(role)].update(_grants(topic, namespace, role, writer=True))
        for role in access.readers:
            out[check_role(role)].update(_grants(topic, namespace, role, writer=False))
    everything = t.all_keys(namespace)
    for role in t.ROLES:  # who listens and who answers (publishers skip keys nobody subscribes to); queries
        out[role].update({("egress", "declare_subscriber", everything),  # reach queryables whatever their key
                          ("egress", "declare_queryable", everything), ("egress", "query", everything)})
    for role in t.OBSERVERS:  # read every key, query every queryable (the admin space too), watch every token
        out[role].update({("ingress", "declare_subscriber", everything), ("egress", "put", everything),
                          ("egress", "delete", everything), ("ingress", "query", everything),
                          ("egress", "reply", everything),
                          ("ingress", "declare_liveliness_subscriber", everything),
                          ("ingress", "liveliness_query", everything), ("egress", "liveliness_token", everything),
                          ("ingress", "query", "@/**"), ("egress", "reply", "@/**")})
    return out


def acl_config(namespace: str | None = None) -> dict[str, Any]:
    """The zenoh ``access_control`` table: default deny, one subject (username) and policy per role."""
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role, triples in grants(namespace).items():
        by: dict[tuple[str, str], list[str]] = {}
        for flow, msg, key in sorted(triples):
            by.setdefault((flow, msg), []).append(key)
        ids = []
        for (flow, msg), keys in sorted(by.items()):
            ids.append(f"{role}.{flow}.{msg}")
            rules.append({"id": ids[-1], "permission": "allow", "flows": [flow], "messages": [msg],
                          "key_exprs": keys})
        if ids:
            policies.append({"id": role, "rules": ids, "subjects": [role]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": [{"id": r, "usernames": [r]} for r in t.ROLES], "policies": policies}


# ------------------------------------------------------------------------------------------ making credentials
def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)  # also when the file existed with a wider mode


def _host_names(hosts: Iterable[str]) -> list[Any]:
    from cryptography import x509

    names: list[Any] = []
    for h in hosts:
        if not h or any(c in h for c in " /:*"):
            raise ConfigError("--tls-host", "must be a host name or an IP address", h, source="cli")
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return names


def _make_tls(d: Path, hosts: Iterable[str]) -> None:
    """A CA (EC P-256) and the router's certificate for ``hosts``, valid :data:`CERT_DAYS`."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.UTC)
    pem = serialization.Encoding.PEM

    def key_bytes(k: ec.EllipticCurvePrivateKey) -> bytes:
        return k.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = name(f"hopper-ca-{secrets.token_hex(4)}")
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
          .not_valid_after(now + datetime.timedelta(days=CERT_DAYS))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (x509.CertificateBuilder().subject_name(name("router")).issuer_name(ca_name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=CERT_DAYS))
            .add_extension(x509.SubjectAlternativeName(_host_names(hosts)), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
            .sign(ca_key, hashes.SHA256()))
    _write_private(d / "ca.key", key_bytes(ca_key))
    _write_private(d / "ca.pem", ca.public_bytes(pem))
    _write_private(d / "router.key", key_bytes(key))
    _write_private(d / "router.pem", cert.public_bytes(pem))


def init(directory: Path, *, with_replay: bool = False, tls_hosts: Iterable[str] = DEFAULT_TLS_HOSTS,
         force: bool = False) -> Security:
    """Make a deployment's credentials in ``directory`` (0700): a random password per role, the router's
    dictionary, a CA and the router's TLS certificate.

    :raises HopperError: the folder already holds credentials and ``force`` is false.
    """
    d = Path(directory).expanduser()
    sec = Security(d)
    if sec.dictionary.exists() and not force:
        raise HopperError(f"{d} already holds credentials (--force makes new ones; every service then needs them)")
    d.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(d, 0o700)
    roles = t.ROLES if with_replay else DEPLOYMENT_ROLES
    if force:
        for stale in d.glob("*.password"):
            stale.unlink()
    passwords = {r: secrets.token_urlsafe(24) for r in roles}  # [A-Za-z0-9_-]: no ':' for the dictionary
    for r, pw in passwords.items():
        _write_private(sec.password_file(r), (pw + "\n").encode())
    _write_private(sec.dictionary, "".join(f"{r}:{pw}\n" for r, pw in passwords.items()).encode())
    _make_tls(d, tls_hosts)
    return sec


def ensure(directory: Path) -> tuple[Security, bool]:
    """The credentials in ``directory``, made there first if it holds none; (security, made now)."""
    sec = Security(directory)
    if sec.dictionary.exists():
        _check_private(sec.dir)
        return sec, False
    return init(directory), True
