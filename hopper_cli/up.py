"""``hopper up [SERVICES...]``: start services as separate processes, wait until all are alive, stop all on Ctrl-C.

Each service runs its own console script (``hopper-<service>``) and connects to the router on
``--connect`` (the router, if started here, listens there).  A service counts as up when its
liveliness token ``hopper/alive/<service>`` is present.  If one exits on its own, the others are
stopped and the command fails with one line naming it.  SIGINT/SIGTERM (or ``--duration``) stop
everything in reverse order, the recorder and then the router last.
"""

from __future__ import annotations

import argparse
import shlex
import signal
import sys
import threading
import time
from pathlib import Path
from types import FrameType

import zenoh

from hopper_cli.procs import SCRIPTS, ProcessGroup
from shared.errors import ConfigError, HopperError
from shared.runtime import alive_services
from shared.zenoh_config import DEFAULT_ENDPOINT, ZenohSettings, open_session

DEFAULT_SERVICES = ("router", "recorder", "planner", "estimator", "controller", "sim")
POLL_S = 0.1  # how often running children are checked for an unexpected exit


def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("services", nargs="*", metavar="SERVICE",
                        help=f"services to start, from {', '.join(SCRIPTS)} (default: {' '.join(DEFAULT_SERVICES)})")
    parser.add_argument("--connect", default=DEFAULT_ENDPOINT, metavar="ENDPOINT",
                        help="the router's endpoint (default %(default)s); the router started here listens on it")
    parser.add_argument("--namespace", default=None, help="robot namespace passed to every service")
    parser.add_argument("-o", "--record", default=None, metavar="FILE.mcap",
                        help="the recorder's output (default: the recorder's own, runs/<date>-<time>.mcap)")
    parser.add_argument("--args", action="append", default=[], metavar="SERVICE=ARGS",
                        help="extra arguments for one service, e.g. --args 'planner=--course course0' (repeatable)")
    parser.add_argument("--log-dir", default=None, metavar="DIR",
                        help="write each service's output to DIR/<service>.log (default: this terminal)")
    parser.add_argument("--timeout", type=float, default=30.0, metavar="S",
                        help="seconds to wait for every liveliness token (default %(default)s)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop everything after S seconds (default: run until Ctrl-C)")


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
    return argv + extra.get(name, [])


def _check_children(group: ProcessGroup) -> None:
    dead = group.dead()
    if dead:
        p = dead[0]
        raise HopperError(f"{p.name} exited with code {p.popen.returncode} ({' '.join(p.argv)})")


def _connect(args: argparse.Namespace, group: ProcessGroup, deadline: float) -> zenoh.Session:
    """An observer session to the router, retried until the router accepts it or the deadline passes."""
    settings = ZenohSettings(mode="client", connect=(args.connect,), namespace=args.namespace)
    while True:
        try:
            return open_session(settings)
        except HopperError:
            _check_children(group)
            if time.monotonic() >= deadline:
                raise HopperError(f"no router reachable at {args.connect} within {args.timeout} s") from None
            time.sleep(POLL_S)


def _wait_up(session: zenoh.Session, names: set[str], args: argparse.Namespace, group: ProcessGroup,
             deadline: float) -> None:
    missing = set(names)
    while missing:
        _check_children(group)
        missing = names - alive_services(session, args.namespace, timeout=0.5)
        if missing and time.monotonic() >= deadline:
            raise HopperError(f"not alive after {args.timeout} s: {', '.join(sorted(missing))}")
        if missing:
            time.sleep(POLL_S)


def _install_stop(stop: threading.Event) -> None:
    def _handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)


def run(args: argparse.Namespace) -> int:
    services = list(dict.fromkeys(args.services or DEFAULT_SERVICES))
    unknown = [s for s in services if s not in SCRIPTS]
    if unknown:
        raise ConfigError("SERVICE", f"unknown service (choose from {', '.join(SCRIPTS)})", unknown[0], "cli")
    extra = _extra_args(args.args, services)
    ZenohSettings(mode="client", connect=(args.connect,), namespace=args.namespace)  # validate early
    if args.log_dir and not Path(args.log_dir).parent.is_dir():
        raise ConfigError("--log-dir", "parent folder does not exist", args.log_dir, source="cli")
    stop = threading.Event()
    _install_stop(stop)
    deadline = time.monotonic() + args.timeout
    with ProcessGroup(log_dir=Path(args.log_dir) if args.log_dir else None) as group:
        if "router" in services:
            group.start("router", service_argv("router", args, extra))
        with _connect(args, group, deadline) as session:
            for name in services:
                if name != "router":
                    group.start(name, service_argv(name, args, extra))
            _wait_up(session, set(services), args, group, deadline)
            print(f"hopper up: {' '.join(services)} alive (router {args.connect}); Ctrl-C stops them", flush=True)
            end = None if args.duration is None else time.monotonic() + args.duration
            while not stop.wait(POLL_S):
                _check_children(group)
                if end is not None and time.monotonic() >= end:
                    break
        codes = group.stop_all()
    bad = {name: rc for name, rc in codes.items() if rc not in (0, -signal.SIGTERM)}
    if bad:
        print(f"hopper up: stopped; unclean exits: {bad}", file=sys.stderr)
        return 1
    print("hopper up: all stopped", flush=True)
    return 0
