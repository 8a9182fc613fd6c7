"""The command line of ``hopper-motor-bridge`` (the common service flags, the time mode, the boom encoders, the peers
it waits for, and moteus' own transport flags)."""

from __future__ import annotations

import argparse

from services.motor_bridge import transport as moteus_transport
from shared.errors import ConfigError
from shared.lockstep import add_time_mode_arg
from shared.service_cli import add_common_args


def build_parser(parser: argparse.ArgumentParser) -> None:
    add_common_args(parser)
    add_time_mode_arg(parser, "lockstep",
                      "lockstep with the simulator's SIM_TICK (default) or realtime at control.rate_hz")
    parser.add_argument("--encoders", default="aux", metavar="SPEC",
                        help="boom encoder source: aux (moteus aux encoders per config, default), none, "
                             "or package.module:factory")
    parser.add_argument("--controller", default="controller", metavar="NAME",
                        help="service whose liveliness token must be present (default %(default)s)")
    parser.add_argument("--sim", default="sim", metavar="NAME",
                        help="lockstep: the simulator service that must be on the bus first (default %(default)s)")
    parser.add_argument("--startup-timeout", type=float, default=10.0, metavar="S",
                        help="give up if the servos do not answer and clear faults within S seconds (default 10)")
    moteus_transport.add_args(parser)


def check_args(args: argparse.Namespace) -> None:
    """Values argparse cannot check (a ConfigError naming the flag)."""
    if not args.startup_timeout > 0:
        raise ConfigError("--startup-timeout", "must be > 0", args.startup_timeout, source="cli")
