"""Robot-config flags shared by the controller's CLIs (service and replay)."""

from __future__ import annotations

import argparse

from shared.config import RobotConfig, load_robot, resolve_robot_path
from shared.errors import ConfigError
from shared.typed_config import override


def add_robot_args(parser: argparse.ArgumentParser) -> None:
    """``--robot``, ``--set KEY=VALUE``, ``--feedback``, ``--backflip/--no-backflip``."""
    g = parser.add_argument_group("robot config")
    g.add_argument("--robot", default="thesis_leg_v2", help="robot config name or path (default thesis_leg_v2)")
    g.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a robot config field, e.g. control.rate_hz=500 (repeatable)")
    g.add_argument("--feedback", choices=["thesis", "replan", "off"], default=None,
                   help="landing feedback mode (default: control.feedback)")
    g.add_argument("--backflip", action=argparse.BooleanOptionalAction, default=None,
                   help="backflip on the final jump (default: control.backflip)")


def robot_from_args(args: argparse.Namespace, **extra: str) -> RobotConfig:
    """The robot config with ``--set``, ``--feedback``, ``--backflip`` and ``extra`` (dotted -> TOML value)."""
    robot = load_robot(resolve_robot_path(args.robot))
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError("--set", "must look like KEY=VALUE", item, source="cli")
        robot = override(robot, key.strip(), value.strip())
    if args.feedback is not None:
        robot = override(robot, "control.feedback", f'"{args.feedback}"')
    if args.backflip is not None:
        robot = override(robot, "control.backflip", "true" if args.backflip else "false")
    for key, value in extra.items():
        robot = override(robot, key, value)
    return robot
