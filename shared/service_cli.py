"""Common command-line flags of every service process (layered config: TOML file, then ``--set``).

Every ``hopper-<service>`` accepts::

    --robot NAME|PATH   robot TOML (default thesis_leg_v2)
    --course NAME|PATH  course TOML (services that need one)
    --set FIELD=VALUE   override one robot config field, e.g. --set control.rate_hz=500 (repeatable)
    --connect/--listen/--mode/--namespace   zenoh (see shared.zenoh_config)
    --log-level LEVEL

Before the service runs, :func:`run_main` applies the robot file's ``[realtime.<service>]`` scheduling (SCHED_FIFO
priority or nice, CPU affinity, gc policy: :mod:`shared.realtime`) to the process; lockstep runs skip it unless
``realtime.in_lockstep``; in both clocks it holds the CPU wake-up latency of ``realtime.cpu_latency_us``
(:func:`shared.realtime.hold_cpu_latency`).  A process that takes no robot otherwise (router, recorder) gets the
flags from :func:`add_robot_args`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from dataclasses import dataclass

from shared import realtime
from shared.config import Course, RobotConfig, load_course, load_robot, resolve_course_path, resolve_robot_path
from shared.errors import ConfigError, HopperError
from shared.runtime import finish_process
from shared.typed_config import override_many
from shared.zenoh_config import ZenohSettings, add_zenoh_args, settings_from_args


class CliParser(argparse.ArgumentParser):
    """argparse that exits 2 with one clear line and no usage dump."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def add_robot_args(parser: argparse.ArgumentParser) -> None:
    """``--robot`` and ``--set`` (for a process that reads only the robot's ``[realtime]`` table, e.g. the router)."""
    parser.add_argument("--robot", default="thesis_leg_v2", help="robot config name or TOML path (default %(default)s)")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                        help="override a robot config field, e.g. control.rate_hz=500 (repeatable)")


LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


def add_log_level_arg(parser: argparse.ArgumentParser) -> None:
    """``--log-level`` with the levels every process takes."""
    parser.add_argument("--log-level", default="INFO", choices=LOG_LEVELS, help="log level (default %(default)s)")


def add_common_args(parser: argparse.ArgumentParser, course: bool = False) -> None:
    add_robot_args(parser)
    if course:
        parser.add_argument("--course", default="seed_parkour",
                            help="course name or TOML path (default %(default)s)")
    add_log_level_arg(parser)
    add_zenoh_args(parser)


def apply_overrides(robot: RobotConfig, overrides: list[str]) -> RobotConfig:
    """The ``--set FIELD=VALUE`` overrides, validated together (values that must agree can change at once)."""
    items = []
    for item in overrides:
        field, sep, value = item.partition("=")
        if not sep or not field:
            raise ConfigError("--set", "must look like FIELD=VALUE", item, source="cli")
        items.append((field.strip(), value.strip()))
    return override_many(robot, items) if items else robot


@dataclass(frozen=True)
class CommonArgs:
    robot: RobotConfig
    course: Course | None
    zenoh: ZenohSettings


def robot_from_args(args: argparse.Namespace) -> RobotConfig:
    """The robot of ``--robot`` with the ``--set`` overrides (loaded once per parsed namespace)."""
    cached = getattr(args, "_robot_config", None)
    if isinstance(cached, RobotConfig):
        return cached
    robot = apply_overrides(load_robot(resolve_robot_path(args.robot)), args.overrides)
    args._robot_config = robot
    return robot


def apply_realtime(service: str, robot: RobotConfig, lockstep: bool = False,
                   sched: realtime.SchedOS | None = None) -> realtime.SetupReport | None:
    """Apply ``robot.realtime``'s table for ``service`` to this process (None: it has none).  A refusal by the OS
    is one warning line on stderr, never an error."""
    rt = robot.realtime
    settings = rt.for_service(service)
    if settings is None:
        return None
    if not rt.enabled:
        return realtime.skip_process_setup(service, "realtime.enabled = false")
    realtime.hold_for_process(rt.cpu_latency_us, service)  # in both clocks: a lockstep tick is a chain of wake-ups too
    if lockstep and not rt.in_lockstep:
        return realtime.skip_process_setup(service, "lockstep (realtime.in_lockstep = false)")
    return realtime.configure_process(service, settings, sched=sched)


def latency_hold(robot: RobotConfig, who: str) -> realtime.CpuLatencyHold:
    """A launcher's hold of ``realtime.cpu_latency_us`` for as long as it runs its services (nothing asked if
    ``realtime.enabled`` is false): in lockstep the services keep the OS defaults, so the launcher asks for them."""
    rt = robot.realtime
    return realtime.hold_cpu_latency(rt.cpu_latency_us if rt.enabled else -1, who)


def describe_realtime(robot: RobotConfig, services: list[str] | tuple[str, ...], lockstep: bool = False) -> str:
    """One line for a launcher: how each service will be scheduled, and a warning if the OS refuses SCHED_FIFO."""
    rt = robot.realtime
    if not rt.enabled:
        return "scheduling: OS defaults (realtime.enabled = false)"
    latency = f"; CPU wake-up latency <= {rt.cpu_latency_us} us" if rt.cpu_latency_us >= 0 else ""
    if lockstep and not rt.in_lockstep:
        return f"scheduling: OS defaults in lockstep (realtime.in_lockstep = false){latency}"
    parts, fifo = [], []
    for name in services:
        ps = rt.for_service(name)
        if ps is None:
            continue
        what = f"FIFO {ps.priority}" if ps.policy == "fifo" else f"nice {ps.nice}"
        parts.append(f"{name} {what}{' cpus ' + ','.join(map(str, ps.cpus)) if ps.cpus else ''}")
        if ps.policy == "fifo":
            fifo.append(ps.priority)
    line = "scheduling: " + ", ".join(parts) + latency
    why = realtime.probe_fifo(max(fifo)) if fifo else ""
    if why:
        line += (f"; warning: SCHED_FIFO refused here ({why}): the control path runs at normal priority "
                 "(needs root or an RT budget)")
    return line


def service_name(prog: str) -> str:
    """``hopper-motor-bridge`` -> ``motor_bridge`` (the ``[realtime]`` table's name for it)."""
    return prog.removeprefix("hopper-").replace("-", "_")


def load_common(args: argparse.Namespace) -> CommonArgs:
    """Load the robot (with ``--set`` overrides), the course (if the parser had ``--course``) and zenoh settings."""
    robot = robot_from_args(args)
    course = load_course(resolve_course_path(args.course)) if getattr(args, "course", None) else None
    return CommonArgs(robot, course, settings_from_args(args))


def run_main(prog: str, build: Callable[[argparse.ArgumentParser], None], run: Callable[[argparse.Namespace], int],
             argv: list[str] | None = None, description: str | None = None) -> int:
    """Parse, run, and turn user errors into one line on stderr with exit code 2.

    As the process's entry (``argv`` None: the console script) the process then ends in bounded time
    (:func:`shared.runtime.finish_process`); called with ``argv`` (a test) it just returns the exit code."""
    parser = CliParser(prog=prog, description=description)
    build(parser)
    args = parser.parse_args(argv)
    try:
        if getattr(args, "robot", None) is not None and hasattr(args, "overrides"):
            apply_realtime(service_name(prog), robot_from_args(args), getattr(args, "time_mode", None) == "lockstep")
        rc = int(run(args) or 0)
    except HopperError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        rc = 2
    except KeyboardInterrupt:
        rc = 130
    return finish_process(rc) if argv is None else rc
