"""``hopper router``: a zenoh router inside a Python process (no zenohd needed).

With ``--security-dir`` (or ``$HOPPER_SECURITY_DIR``) it admits only the deployment's users (their
passwords are in the folder's ``router.users``) and enforces the default-deny access-control policy
generated from the topic registry (``hopper security policy`` prints it); without, the bus is open.
"""

from __future__ import annotations

import argparse
import sys

from shared.errors import HopperError
from shared.runtime import Service, finish_process, setup_logging
from shared.service_cli import add_log_level_arg, add_robot_args, apply_realtime, robot_from_args
from shared.zenoh_config import DEFAULT_ENDPOINT, ZenohSettings, add_security_args, security_from_args


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog="hopper router", description=__doc__)
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"endpoint to listen on (repeatable; default {DEFAULT_ENDPOINT})")
    p.add_argument("--namespace", default=None, help="robot namespace")
    add_log_level_arg(p)
    add_robot_args(p)  # the robot file's [realtime.router] scheduling
    add_security_args(p)
    return p


def run(args: argparse.Namespace) -> int:
    setup_logging("router", args.log_level)
    apply_realtime("router", robot_from_args(args))  # before the session: zenoh's threads inherit it
    settings = ZenohSettings(mode="router", connect=(), listen=tuple(args.listen or [DEFAULT_ENDPOINT]),
                             namespace=args.namespace, security=security_from_args(args), user="router")
    with Service("router", settings) as svc:
        if settings.security is None:
            svc.log.warning("bus security off: any local process may publish and subscribe (docs/security.md)")
        else:
            svc.log.info("bus security on: credentials %s, default-deny access control", settings.security.dir)
        svc.install_signal_handlers()
        svc.wait()
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        rc = run(args)
    except HopperError as exc:
        print(f"hopper router: error: {exc}", file=sys.stderr)
        rc = 2
    return finish_process(rc) if argv is None else rc  # the process's entry: it ends in bounded time


if __name__ == "__main__":
    sys.exit(main())
