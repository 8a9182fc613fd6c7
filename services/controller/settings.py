"""The controller's command line on top of :mod:`shared.service_cli`: the mode flags (service and replay) and the
service's parser."""

from __future__ import annotations

import argparse

from shared.config import RobotConfig
from shared.lockstep import add_time_mode_arg
from shared.service_cli import add_common_args, load_common
from shared.typed_config import override
from shared.zenoh_config import ZenohSettings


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


def build_parser(parser: argparse.ArgumentParser) -> None:
    """The flags of ``hopper-controller``: the common service flags, the modes, trigger, rate and time mode."""
    add_common_args(parser)
    add_mode_args(parser)
    parser.add_argument("--trigger", choices=["estimate", "rate"], default=None,
                        help="tick on every new estimate or at control.rate_hz (default: control.trigger)")
    parser.add_argument("--rate-hz", type=float, default=None, help="control rate (default: control.rate_hz)")
    add_time_mode_arg(parser, "realtime", "realtime (default: wall-clock stale watchdog) or lockstep (with the "
                                          "lockstep sim: wait for each replan's answer, so runs repeat exactly)")


def robot_from_args(args: argparse.Namespace) -> tuple[RobotConfig, ZenohSettings]:
    """Robot config (TOML, ``--set``, then the controller flags) and zenoh settings."""
    common = load_common(args)
    robot = apply_modes(common.robot, args)
    if args.trigger is not None:
        robot = override(robot, "control.trigger", f'"{args.trigger}"')
    if args.rate_hz is not None:
        robot = override(robot, "control.rate_hz", repr(args.rate_hz))
    return robot, common.zenoh
