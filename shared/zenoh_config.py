"""The only place where zenoh configs are built and sessions opened.

Multicast and gossip scouting are always off and every endpoint is explicit (loopback by default),
because this network forbids multicast and the default config would scout 224.0.0.224.

Topology (star): ``hopper router`` runs a Python session in router mode listening on
``tcp/127.0.0.1:7447``; every service connects to it as a client.

Security (:mod:`shared.security`, docs/security.md): with a credentials folder every session logs in
with its role's username and password; a session that listens (the router, a listening peer) also
checks the others against the dictionary and enforces the access-control policy generated from the
topic registry; ``tls/`` endpoints use the deployment's CA.  A non-loopback ``tcp/`` endpoint is refused
on a secure bus, as is any other non-loopback endpoint that is not ``tls/`` (unencrypted between machines).
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import zenoh

from shared import security as bus_security
from shared.errors import ConfigError, HopperError
from shared.security import Security

DEFAULT_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
Mode = Literal["peer", "client", "router"]
_LOOPBACK_HOSTS = ("127.", "localhost", "[::1]")


def _check_endpoint(ep: str, what: str) -> str:
    if not (ep.isascii() and ep.isprintable()) or " " in ep:
        raise ConfigError(what, "must be printable ASCII with no spaces", ep)
    proto, sep, addr = ep.partition("/")
    if not sep or proto not in ("tcp", "tls", "quic", "unixsock-stream", "ws") or not addr:
        raise ConfigError(what, "must look like tcp/127.0.0.1:7447", ep)
    if proto != "unixsock-stream":
        host, colon, port = addr.rpartition(":")
        if not colon or not host:
            raise ConfigError(what, "must include a host and a port", ep)
        if not (port.isascii() and port.isdigit() and 0 <= int(port) <= 65535):
            raise ConfigError(what, "port must be a number from 0 to 65535", ep)
    return ep


def is_loopback(ep: str) -> bool:
    proto, _, addr = ep.partition("/")
    return proto == "unixsock-stream" or addr.startswith(_LOOPBACK_HOSTS)


@dataclass(frozen=True)
class ZenohSettings:
    """How a process joins the bus.

    :param mode: ``client`` (default for services), ``peer`` or ``router``.
    :param connect: endpoints to connect to (default: the router on loopback).
    :param listen: endpoints to listen on (routers and peers).
    :param security: the credentials folder (default ``$HOPPER_SECURITY_DIR``; None: an open bus).
    :param user: this process's role on a secure bus (default ``$HOPPER_ZENOH_USER``, else the
        service name given to :func:`open_session`).
    """

    mode: Mode = "client"
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    listen: tuple[str, ...] = ()
    namespace: str | None = None
    extra: tuple[tuple[str, str], ...] = field(default_factory=tuple)
    security: Security | None = field(default_factory=bus_security.from_env)
    user: str | None = field(default_factory=bus_security.user_from_env)

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise ConfigError("zenoh.mode", "must be peer, client or router", self.mode)
        for ep in self.connect:
            _check_endpoint(ep, "zenoh.connect")
        for ep in self.listen:
            _check_endpoint(ep, "zenoh.listen")
        if self.mode == "client" and not self.connect:
            raise ConfigError("zenoh.connect", "a client needs at least one endpoint", [])
        if self.mode == "router" and not self.listen:
            raise ConfigError("zenoh.listen", "a router needs at least one endpoint", [])
        if self.namespace is not None and (not self.namespace or "/" in self.namespace or "*" in self.namespace):
            raise ConfigError("zenoh.namespace", "must be one non-empty key chunk", self.namespace)
        if self.security is None:
            if any(ep.startswith("tls/") for ep in self.connect + self.listen):
                raise ConfigError("zenoh.connect", "tls/ endpoints need the credentials (--security-dir)",
                                  [*self.connect, *self.listen])
        else:
            for ep in self.connect + self.listen:
                if not ep.startswith("tls/") and not is_loopback(ep):
                    raise ConfigError("zenoh.connect", "a secure bus leaves the machine only over tls/ "
                                      "(this would carry it unencrypted)", ep)
        if self.user is not None:
            bus_security.check_role(self.user)

    @property
    def listening(self) -> bool:
        return self.mode == "router" or bool(self.listen)

    @classmethod
    def router(cls, port: int = DEFAULT_PORT, host: str = "127.0.0.1") -> ZenohSettings:
        return cls(mode="router", connect=(), listen=(f"tcp/{host}:{port}",))

    @classmethod
    def client(cls, port: int = DEFAULT_PORT, host: str = "127.0.0.1") -> ZenohSettings:
        return cls(mode="client", connect=(f"tcp/{host}:{port}",))


def config_dict(settings: ZenohSettings) -> dict[str, Any]:
    """The JSON form of the zenoh config for ``settings`` (scouting always off)."""
    cfg: dict[str, Any] = {
        "mode": settings.mode,
        "connect": {"endpoints": list(settings.connect)},
        "listen": {"endpoints": list(settings.listen)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    if settings.mode == "router":
        cfg["adminspace"] = {"enabled": True, "permissions": {"read": True, "write": False}}
        cfg["scouting"]["delay"] = 0  # nothing to scout for: open at once instead of after 0.5 s
    sec = settings.security
    if sec is not None:
        if settings.user is None:
            raise ConfigError("zenoh user", "a secure bus needs this process's role (--user ROLE or "
                              "$HOPPER_ZENOH_USER)", None)
        transport: dict[str, Any] = {"auth": sec.auth(settings.user, settings.listening)}
        if any(ep.startswith("tls/") for ep in settings.connect + settings.listen):
            transport["link"] = {"tls": sec.tls(any(ep.startswith("tls/") for ep in settings.listen))}
        cfg["transport"] = transport
        if settings.listening:  # the node others connect to enforces the policy on what they send and get
            cfg["access_control"] = bus_security.acl_config(settings.namespace)
    return cfg


# config sections that only the typed fields above may set (``extra`` cannot reach them)
_PROTECTED_SECTIONS = ("scouting", "mode", "connect", "listen", "access_control", "transport/auth",
                       "transport/link/tls")


def make_config(settings: ZenohSettings) -> zenoh.Config:
    cfg = zenoh.Config.from_json5(json.dumps(config_dict(settings)))
    for path, value in settings.extra:
        parts = [p.lower() for p in path.split("/") if p]
        if not parts or any("/".join(parts[:n]) in _PROTECTED_SECTIONS for n in (1, 2, 3)) or \
                parts in (["transport"], ["transport", "link"]):
            raise ConfigError("zenoh.extra", "scouting, mode, endpoints and security cannot be overridden", path)
        try:
            cfg.insert_json5(path, value)
        except zenoh.ZError as exc:
            raise ConfigError("zenoh.extra", f"rejected by zenoh: {exc}", f"{path}={value}") from None
    for what in ("multicast", "gossip"):  # belt and braces: whatever the extras did, scouting stays off
        if cfg.get_json(f"scouting/{what}/enabled") != "false":
            raise ConfigError("zenoh.extra", f"{what} scouting must stay disabled", dict(settings.extra))
    return cfg


def with_user(settings: ZenohSettings, name: str | None) -> ZenohSettings:
    """``settings`` with the role of the service or tool ``name`` if it has none yet (secure bus only)."""
    if settings.security is None or settings.user is not None or name is None:
        return settings
    role = bus_security.role_of(name)
    if role is None:
        raise ConfigError("zenoh user", f"{name!r} is no role of the bus: pass --user ROLE", name)
    return replace(settings, user=role)


def open_session(settings: ZenohSettings, name: str | None = None) -> zenoh.Session:
    """Open a zenoh session; with :func:`open_config` the only call sites of ``zenoh.open`` in the project.

    :param name: the service or tool opening it: its role on a secure bus if ``settings.user`` is None.
    :raises HopperError: zenoh refused (no router at a client's endpoint, a listen port in use, wrong
        credentials...).
    """
    settings = with_user(settings, name)
    try:
        return zenoh.open(make_config(settings))
    except zenoh.ZError as exc:
        eps = ",".join(settings.connect if settings.mode == "client" else settings.listen + settings.connect)
        why = str(exc).split(" at /", 1)[0].strip()  # drop the Rust source location
        hint = (f" (as {settings.user}: is this the router's deployment?)" if settings.security is not None else
                " (no router there, or it wants credentials: --security-dir DIR)")
        raise HopperError(f"cannot open a zenoh {settings.mode} session on {eps}: {why}{hint}") from None


def open_config(cfg: dict[str, Any]) -> zenoh.Session:
    """Open a session from a zenoh config dict that a tool changed after :func:`config_dict` built it (a benchmark's
    mTLS variant); multicast and gossip scouting are forced off whatever it says.

    :raises zenoh.ZError: zenoh refused the config or the connection (a caller waiting for a router retries).
    """
    return zenoh.open(zenoh.Config.from_json5(json.dumps(scouting_off(cfg))))


def scouting_off(cfg: dict[str, Any]) -> dict[str, Any]:
    """``cfg`` with multicast and gossip scouting off (its other scouting settings kept)."""
    return {**cfg, "scouting": {**cfg.get("scouting", {}), "multicast": {"enabled": False},
                                "gossip": {"enabled": False}}}


def add_zenoh_args(parser: argparse.ArgumentParser, default_mode: Mode = "client") -> None:
    """Add ``--connect/--listen/--mode/--namespace`` and ``--security-dir/--user/--insecure`` to a CLI."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"endpoint to connect to (repeatable; default {DEFAULT_ENDPOINT}, or $HOPPER_ZENOH_CONNECT)")
    g.add_argument("--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on (repeatable)")
    g.add_argument("--mode", choices=["client", "peer", "router"], default=default_mode,
                   help=f"zenoh mode (default {default_mode})")
    g.add_argument("--namespace", default=None, help="robot namespace: keys become hopper/<ns>/...")
    add_security_args(parser)


def add_security_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("bus security (docs/security.md)")
    g.add_argument("--security-dir", metavar="DIR", default=None,
                   help=f"credentials folder made by `hopper security init` (default ${bus_security.ENV_DIR}; "
                        f"`hopper up` uses {bus_security.DEFAULT_DIR})")
    g.add_argument("--user", metavar="ROLE", default=None,
                   help=f"log in as this role (default ${bus_security.ENV_USER}, else the command's own role)")
    g.add_argument("--insecure", action="store_true", help="no credentials: only an open (test) router accepts")


def security_from_args(args: argparse.Namespace) -> Security | None:
    if getattr(args, "insecure", False):
        return None
    d = getattr(args, "security_dir", None)
    return Security(d) if d else bus_security.from_env()


def settings_from_args(args: argparse.Namespace) -> ZenohSettings:
    connect = args.connect
    if not connect:
        env = os.environ.get("HOPPER_ZENOH_CONNECT")
        connect = [e for e in env.split(",") if e] if env else ([DEFAULT_ENDPOINT] if args.mode != "router" else [])
    listen = args.listen or ([DEFAULT_ENDPOINT] if args.mode == "router" else [])
    return ZenohSettings(mode=args.mode, connect=tuple(connect), listen=tuple(listen), namespace=args.namespace,
                         security=security_from_args(args), user=args.user or bus_security.user_from_env())


def free_loopback_port() -> int:
    """A TCP port that was free on 127.0.0.1 a moment ago (for tests, benchmarks and ``hopper run``)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
