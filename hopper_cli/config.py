"""``hopper config check FILE...``: validate robot and course TOML files.

Each file is loaded exactly as the services load it; the first error (file, field, bad value) is
printed on one line and the command exits 2.
"""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

from shared.config import load_course, load_robot, resolve_course_path, resolve_robot_path


def build_parser(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True, parser_class=type(parser))
    check = sub.add_parser("check", help="validate robot or course files (exit 2 on the first bad one)")
    check.add_argument("files", nargs="+", metavar="FILE",
                       help="a TOML path, or a name under config/robots or config/courses")
    check.add_argument("--kind", choices=["auto", "robot", "course"], default="auto",
                       help="file kind; auto: a file with a [geometry] table, or under config/robots, is a robot")


def _kind(path: Path) -> str:
    """``robot`` or ``course`` for ``--kind auto`` (unreadable files fall through to the loader's error)."""
    if path.parent.name == "robots":
        return "robot"
    if path.parent.name == "courses":
        return "course"
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return "robot"
    return "robot" if "geometry" in data else "course"


def check_file(name: str, kind: str) -> str:
    """Load one file; returns a one-line summary or raises :class:`~shared.errors.ConfigError`."""
    if kind == "auto":
        robot_path = resolve_robot_path(name)
        kind = _kind(robot_path) if robot_path.exists() else "course"
    if kind == "robot":
        robot = load_robot(resolve_robot_path(name))
        return f"ok: robot {robot.name!r} ({resolve_robot_path(name)})"
    course = load_course(resolve_course_path(name))
    return (f"ok: course {course.name!r}, {len(course.obstacles)} obstacles, {len(course.restricted)} restricted "
            f"areas ({resolve_course_path(name)})")


def run(args: argparse.Namespace) -> int:
    for name in args.files:
        print(check_file(name, args.kind))
    return 0
