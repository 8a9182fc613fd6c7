"""``hopper security``: the bus's credentials and access-control policy (docs/security.md).

    hopper security init [--dir DIR] [--tls-host NAME ...] [--with-replay] [--force]
        make a deployment's credentials: one password per role, the router's dictionary, a CA and the
        router's TLS certificate (default DIR: ~/.config/hopper/security, outside the work tree; 0700/0600)
    hopper security policy [--namespace NS] [--role ROLE]
        print what each role may do on the bus (generated from the topic registry, as the router enforces it)
    hopper security zenoh-config --user ROLE [--dir DIR] [--connect EP] [-o FILE]
        write a zenoh config file for zenoh-cli (`zenoh --config FILE ...`): this role's login, scouting off
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from shared import security
from shared import topics as t
from shared.errors import ConfigError
from shared.zenoh_config import DEFAULT_ENDPOINT, ZenohSettings, config_dict


def build_parser(p: argparse.ArgumentParser) -> None:
    p.description = __doc__
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    i = sub.add_parser("init", help="make a deployment's credentials")
    i.add_argument("--dir", type=Path, default=security.DEFAULT_DIR, help="credentials folder (default %(default)s)")
    i.add_argument("--tls-host", action="append", default=None, metavar="NAME",
                   help="a name or IP the router's TLS certificate is valid for, as the clients dial it "
                        f"(repeatable; default {' '.join(security.DEFAULT_TLS_HOSTS)})")
    i.add_argument("--with-replay", action="store_true",
                   help="also a replay identity (re-publishes recorded sensor data: for a bench, not a robot)")
    i.add_argument("--force", action="store_true", help="replace existing credentials")
    pol = sub.add_parser("policy", help="print the access-control policy")
    pol.add_argument("--namespace", default=None)
    pol.add_argument("--role", choices=t.ROLES, default=None, help="only this role")
    pol.add_argument("--json", action="store_true", help="the zenoh access_control table as JSON")
    z = sub.add_parser("zenoh-config", help="a zenoh config file for zenoh-cli with a role's login")
    z.add_argument("--user", required=True, choices=t.ROLES, help="the role to log in as (viewer to look only)")
    z.add_argument("--dir", type=Path, default=None,
                   help=f"credentials folder (default ${security.ENV_DIR}, else {security.DEFAULT_DIR})")
    z.add_argument("--connect", default=DEFAULT_ENDPOINT, help="router endpoint (default %(default)s)")
    z.add_argument("-o", "--output", type=Path, default=None, help="file to write (0600; default: stdout)")


def run(args: argparse.Namespace) -> int:
    if args.action == "init":
        hosts = tuple(args.tls_host or security.DEFAULT_TLS_HOSTS)
        sec = security.init(args.dir, with_replay=args.with_replay, tls_hosts=hosts, force=args.force)
        roles = t.ROLES if args.with_replay else security.DEPLOYMENT_ROLES
        print(f"hopper security: credentials for {', '.join(roles)} in {sec.dir} (0700); "
              f"TLS certificate for {', '.join(hosts)}; keep {sec.dir / 'ca.key'} off the robot")
        return 0
    if args.action == "policy":
        if args.json:
            print(json.dumps(security.acl_config(args.namespace), indent=2))
            return 0
        for role, grants in security.grants(args.namespace).items():
            if args.role in (None, role):
                print(f"{role}:")
                for flow, msg, key in sorted(grants, key=lambda g: (g[2], g[0], g[1])):
                    print(f"  {flow:7s} {msg:30s} {key}")
        return 0
    d = args.dir or security.from_env() or security.DEFAULT_DIR
    sec = d if isinstance(d, security.Security) else security.Security(d)
    settings = ZenohSettings(mode="client", connect=(args.connect,), security=sec, user=args.user)
    text = json.dumps(config_dict(settings), indent=2) + "\n"
    if args.output is None:
        print(text, end="")
        return 0
    if args.output.is_dir():
        raise ConfigError("-o", "must be a file path, not a folder", str(args.output), source="cli")
    fd = os.open(args.output, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(args.output, 0o600)
    print(f"hopper security: wrote {args.output} (0600, holds the {args.user} password): "
          f"zenoh --config {args.output} subscribe -k 'hopper/**'")
    return 0
