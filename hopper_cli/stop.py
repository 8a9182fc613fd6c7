"""``hopper stop``: the e-stop from any terminal.

Publishes a :class:`~shared.messages.StopRequest` on ``topics.STOP`` (``hopper/control/stop``, REAL_TIME,
express), to which the controller answers by holding the leg safe; it waits (bounded by ``--timeout``) until
the stop key has a subscriber, so that the request is not published into the void, and repeats it
``--repeat`` times.  Exit code 0 once delivered to at least one subscriber, 1 if nobody listened.
"""

from __future__ import annotations

import argparse
import time

from shared import messages as m
from shared import topics as t
from shared.errors import ConfigError
from shared.runtime import Service
from shared.zenoh_config import add_zenoh_args, settings_from_args

POLL_S = 0.02  # how often the subscriber match is re-checked while waiting


def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--reason", default="hopper stop (operator)", help="why (logged by every service)")
    parser.add_argument("--timeout", type=float, default=3.0, metavar="S",
                        help="wait at most S seconds for a subscriber of the stop key (default %(default)s)")
    parser.add_argument("--repeat", type=int, default=3, metavar="N",
                        help="publish the request N times, 20 ms apart (default %(default)s)")
    add_zenoh_args(parser)


def send_stop(svc: Service, reason: str, timeout_s: float, repeat: int = 3) -> bool:
    """Publish a StopRequest ``repeat`` times once the stop key has a subscriber; False if none came in time."""
    pub = svc.publisher(t.STOP)
    deadline = time.monotonic() + timeout_s
    while not pub.has_subscribers() and time.monotonic() < deadline:
        time.sleep(POLL_S)
    listened = pub.has_subscribers()
    for _ in range(max(1, repeat)):
        pub.put(m.StopRequest(stamp_ns=time.monotonic_ns(), seq=pub.next_seq(), reason=reason))
        time.sleep(POLL_S)
    return listened


def run(args: argparse.Namespace) -> int:
    if not args.timeout > 0:
        raise ConfigError("--timeout", "must be > 0", args.timeout, source="cli")
    settings = settings_from_args(args)
    with Service("stop", settings) as svc:  # the operator role's e-stop session on a secure bus
        delivered = send_stop(svc, args.reason, args.timeout, args.repeat)
    if delivered:
        print(f"hopper stop: StopRequest sent on {t.STOP.key(settings.namespace)} ({args.reason})")
        return 0
    print(f"hopper stop: nobody subscribes to {t.STOP.key(settings.namespace)} within {args.timeout:g} s "
          "(is the stack running, on this --connect endpoint?); the request was sent anyway", flush=True)
    return 1
