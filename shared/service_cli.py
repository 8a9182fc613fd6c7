"""Common command-line flags of every service process (layered config: TOML file, then ``--set``).

Every ``hopper-<service>`` accepts::

    --robot NAME|PATH   robot TOML (default thesis_leg_v2)
    --course NAME|PATH  course TOML (services that need one)
    --set FIELD=VALUE   override one robot config field, e.g. --set control.rate_hz=500 (repeatable)
    --connect/--listen/--mode/--namespace   zenoh (see shared.zenoh_config)
    --log-level LEVEL
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from dataclasses import dataclass

from shared.config import Course, RobotConfig, load_course, load_robot, resolve_course_path, resolve_robot_path
from shared.errors import ConfigError, HopperError
from shared.typed_config import override
from shared.zenoh_config import ZenohSettings, add_zenoh_args, settings_from_args


class CliParser(argparse.ArgumentParser):
    """argparse that exits 2 with one clear line and no usage dump."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def add_common_args(parser: argparse.ArgumentParser, course: bool = False) -> None:
    parser.add_argument("--robot", default="thesis_leg_v2", help="robot config name or TOML path (default %(default)s)")
    if course:
        parser.add_argument("--course", default="seed_parkour",
                            help="course name or TOML path (default %(default)s)")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                        help="override a robot config field, e.g. control.rate_hz=500 (repeatable)")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    add_zenoh_args(parser)


def apply_overrides(robot: RobotConfig, overrides: list[str]) -> RobotConfig:
    for item in overrides:
        field, sep, value = item.partition("=")
        if not sep or not field:
            raise ConfigError("--set", "must look like FIELD=VALUE", item, source="cli")
        robot = override(robot, field.strip(), value.strip())
    return robot


@dataclass(frozen=True)
class CommonArgs:
    robot: RobotConfig
    course: Course | None
    zenoh: ZenohSettings


def load_common(args: argparse.Namespace) -> CommonArgs:
    """Load the robot (with ``--set`` overrides), the course (if the parser had ``--course``) and zenoh settings."""
    robot = apply_overrides(load_robot(resolve_robot_path(args.robot)), args.overrides)
    course = load_course(resolve_course_path(args.course)) if getattr(args, "course", None) else None
    return CommonArgs(robot, course, settings_from_args(args))


def run_main(prog: str, build: Callable[[argparse.ArgumentParser], None], run: Callable[[argparse.Namespace], int],
             argv: list[str] | None = None, description: str | None = None) -> int:
    """Parse, run, and turn user errors into one line on stderr with exit code 2."""
    parser = CliParser(prog=prog, description=description)
    build(parser)
    args = parser.parse_args(argv)
    try:
        return int(run(args) or 0)
    except HopperError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
