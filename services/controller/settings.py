"""Controller-specific CLI flags on top of :mod:`shared.service_cli` (service and replay)."""

from __future__ import annotations

import argparse

from shared.config import RobotConfig
from shared.typed_config import override


def add_mode_args(parser: argparse.ArgumentParser) -> None:
    """``--feedback`` and ``--backflip/--no-backflip`` (shorthands for ``--set control.*``)."""
    g = parser.add_argument_group("controller modes")
    g.add_argument("--feedback", choices=["thesis", "replan", "off"], default=None,
                   help="landing feedback mode (default: control.feedback)")
    g.add_argument("--backflip", action=argparse.BooleanOptionalAction, default=None,
                   help="backflip on the final jump (default: control.backflip)")


def apply_modes(robot: RobotConfig, args: argparse.Namespace) -> RobotConfig:
    """The robot config with ``--feedback`` and ``--backflip`` applied."""
    if args.feedback is not None:
        robot = override(robot, "control.feedback", f'"{args.feedback}"')
    if args.backflip is not None:
        robot = override(robot, "control.backflip", "true" if args.backflip else "false")
    return robot
