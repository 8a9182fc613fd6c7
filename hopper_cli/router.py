"""``hopper router``: a zenoh router inside a Python process (no zenohd needed)."""

from __future__ import annotations

import argparse
import sys

from shared.errors import ConfigError
from shared.runtime import Service, setup_logging
from shared.service_cli import add_robot_args, apply_realtime, robot_from_args
from shared.zenoh_config import DEFAULT_ENDPOINT, ZenohSettings


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog="hopper router", description=__doc__)
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"endpoint to listen on (repeatable; default {DEFAULT_ENDPOINT})")
    p.add_argument("--namespace", default=None, help="robot namespace")
    p.add_argument("--log-level", default="INFO")
    add_robot_args(p)  # the robot file's [realtime.router] scheduling
    return p


def run(args: argparse.Namespace) -> int:
    setup_logging("router", args.log_level)
    apply_realtime("router", robot_from_args(args))  # before the session: zenoh's threads inherit it
    settings = ZenohSettings(mode="router", connect=(), listen=tuple(args.listen or [DEFAULT_ENDPOINT]),
                             namespace=args.namespace)
    with Service("router", settings) as svc:
        svc.install_signal_handlers()
        svc.wait()
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except ConfigError as exc:
        print(f"hopper router: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
