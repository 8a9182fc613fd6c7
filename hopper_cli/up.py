"""``hopper up [SERVICES...]``: start services as separate processes, wait until all are alive, stop all on Ctrl-C.

Each service runs its own console script (``hopper-<service>``) and connects to the router on
``--connect`` (the router, if started here, listens there).  A service counts as up when its
liveliness token ``hopper/alive/<service>`` is present.  If one exits on its own, the others are
stopped and the command fails with one line naming it.  SIGINT/SIGTERM (or ``--duration``) stop
everything in reverse order, the recorder and then the router last.
"""

from __future__ import annotations

import argparse
import os
import shlex
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import FrameType

import zenoh

from hopper_cli.procs import SCRIPTS, ProcessGroup
from shared import security as bus_security
from shared.config import load_robot, resolve_robot_path
from shared.errors import ConfigError, HopperError
from shared.runtime import alive_services
from shared.service_cli import apply_overrides, describe_realtime, latency_hold
from shared.zenoh_config import DEFAULT_ENDPOINT, ZenohSettings, open_session

DEFAULT_SERVICES = ("router", "recorder", "planner", "estimator", "controller", "sim", "motor_bridge")
POLL_S = 0.1  # how often running children are checked for an unexpected exit


def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("services", nargs="*", metavar="SERVICE",
                        help=f"services to start, from {', '.join(SCRIPTS)} (default: {' '.join(DEFAULT_SERVICES)})")
    parser.add_argument("--connect", default=DEFAULT_ENDPOINT, metavar="ENDPOINT",
                        help="the router's endpoint (default %(default)s); the router started here listens on it")
    parser.add_argument("--namespace", default=None, help="robot namespace passed to every service")
    parser.add_argument("-o", "--record", default=None, metavar="FILE.mcap",
                        help="the recorder's output (default: the recorder's own, runs/<date>-<time>.mcap)")
    parser.add_argument("--robot", default=None, metavar="NAME|PATH",
                        help="robot config for every service (default: each service's own, thesis_leg_v2); its "
                             "[realtime] table sets each process's scheduling")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                        help="override a robot config field in every service, e.g. realtime.enabled=false")
    parser.add_argument("--args", action="append", default=[], metavar="SERVICE=ARGS",
                        help="extra arguments for one service, e.g. --args 'planner=--course course0' (repeatable)")
    parser.add_argument("--log-dir", default=None, metavar="DIR",
                        help="write each service's output to DIR/<service>.log (default: this terminal)")
    parser.add_argument("--timeout", type=float, default=30.0, metavar="S",
                        help="seconds to wait for every liveliness token (default %(default)s)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop everything after S seconds (default: run until Ctrl-C)")
    parser.add_argument("--security-dir", type=Path, default=None, metavar="DIR",
                        help=f"bus credentials, made there if it holds none (default ${bus_security.ENV_DIR}, "
                             f"else {bus_security.DEFAULT_DIR}); each service logs in as its own role")
    parser.add_argument("--insecure", action="store_true", help="an open bus: no login, no access control")


def _extra_args(items: list[str], services: list[str]) -> dict[str, list[str]]:
    extra: dict[str, list[str]] = {}
    for item in items:
        name, sep, rest = item.partition("=")
        if not sep or name not in services:
            raise ConfigError("--args", f"must look like SERVICE=ARGS with SERVICE one of {services}", item, "cli")
        extra.setdefault(name, []).extend(shlex.split(rest))
    return extra


def service_argv(name: str, args: argparse.Namespace, extra: dict[str, list[str]]) -> list[str]:
    """Command-line arguments for one service's console script."""
    argv = ["--listen", args.connect] if name == "router" else ["--connect", args.connect]
    if args.namespace:
        argv += ["--namespace", args.namespace]
    if name == "recorder" and args.record:
        argv += ["-o", args.record]
    if getattr(args, "robot", None):
        argv += ["--robot", args.robot]
    for o in getattr(args, "overrides", []):
        argv += ["--set", o]
    return argv + extra.get(name, [])


def _raise_if_dead(group: ProcessGroup) -> None:
    dead = group.dead()
    if dead:
        p = dead[0]
        raise HopperError(f"{p.exit_message()} ({' '.join(p.argv)})")


@dataclass
class _Startup:
    """Bounded start-up waits that watch the children and honour a stop request."""

    args: argparse.Namespace
    group: ProcessGroup
    stop: threading.Event
    deadline: float
    security: bus_security.Security | None = None

    def _go_on(self, what: str) -> bool:
        """False if asked to stop; raises if a child exited on its own or the deadline passed."""
        _raise_if_dead(self.group)
        if time.monotonic() >= self.deadline:
            raise HopperError(f"{what} after {self.args.timeout} s")
        return not self.stop.is_set()

    def connect(self) -> zenoh.Session | None:
        """An observer session to the router, retried until it accepts (None: asked to stop)."""
        settings = ZenohSettings(mode="client", connect=(self.args.connect,), namespace=self.args.namespace,
                                 security=self.security)
        while self._go_on(f"no router reachable at {self.args.connect}"):
            try:
                return open_session(settings, "operator")
            except HopperError:
                time.sleep(POLL_S)
        return None

    def wait_alive(self, session: zenoh.Session, names: set[str]) -> bool:
        """Wait for every liveliness token; False if asked to stop first."""
        missing = set(names)
        while self._go_on(f"not alive: {', '.join(sorted(missing))}"):
            missing = names - alive_services(session, self.args.namespace, timeout=0.5)
            if not missing:
                return True
            time.sleep(POLL_S)
        return False


def _install_stop(stop: threading.Event) -> None:
    def _handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)


def _run_until_stopped(services: list[str], args: argparse.Namespace, group: ProcessGroup,
                       stop: threading.Event) -> None:
    print(f"hopper up: {' '.join(services)} alive (router {args.connect}); Ctrl-C stops them", flush=True)
    end = None if args.duration is None else time.monotonic() + args.duration
    while not stop.wait(POLL_S):
        _raise_if_dead(group)
        if end is not None and time.monotonic() >= end:
            return


def run(args: argparse.Namespace) -> int:
    services = list(dict.fromkeys(args.services or DEFAULT_SERVICES))
    unknown = [s for s in services if s not in SCRIPTS]
    if unknown:
        raise ConfigError("SERVICE", f"unknown service (choose from {', '.join(SCRIPTS)})", unknown[0], "cli")
    extra = _extra_args(args.args, services)
    sec = None if args.insecure else bus_security.Security(
        Path(args.security_dir or os.environ.get(bus_security.ENV_DIR) or bus_security.DEFAULT_DIR))
    ZenohSettings(mode="client", connect=(args.connect,), namespace=args.namespace, security=sec)  # validate early
    if args.log_dir and not Path(args.log_dir).parent.is_dir():
        raise ConfigError("--log-dir", "parent folder does not exist", args.log_dir, source="cli")
    robot = apply_overrides(load_robot(resolve_robot_path(args.robot or "thesis_leg_v2")), args.overrides)
    print(f"hopper up: {describe_realtime(robot, services)}", flush=True)  # each service applies its own table
    if sec is not None:
        sec, made = bus_security.ensure(sec.dir)
        if made:
            print(f"hopper up: made bus credentials in {sec.dir} (hopper security init)", flush=True)
    stop = threading.Event()
    _install_stop(stop)
    log_dir = Path(args.log_dir) if args.log_dir else None
    with latency_hold(robot, "hopper up"), ProcessGroup(log_dir=log_dir, security=sec) as group:
        startup = _Startup(args, group, stop, time.monotonic() + args.timeout, sec)
        if "router" in services:
            group.start("router", service_argv("router", args, extra))
        session = startup.connect()
        if session is not None:
            with session:
                for name in services:
                    if name != "router":
                        group.start(name, service_argv(name, args, extra))
                if startup.wait_alive(session, set(services)):
                    _run_until_stopped(services, args, group, stop)
        codes = group.stop_all()
    bad = {name: rc for name, rc in codes.items() if rc not in (0, -signal.SIGTERM)}
    if bad:
        print(f"hopper up: stopped; unclean exits: {bad}", file=sys.stderr)
        return 1
    print("hopper up: all stopped", flush=True)
    return 0
