"""``hopper echo KEY``: print the messages on a key expression (or registry topic name), decoded, live.

One line per message: ``<key> <message as JSON>``.  Payloads that do not decode are shown as
``<key> !undecodable <reason> <first bytes in hex>``.  ``--count`` stops after N messages and
``--timeout`` after S seconds (exit 1 if ``--count`` was not reached by then).
"""

from __future__ import annotations

import argparse
import difflib
import json
import queue
import sys
import time
from typing import Any

import zenoh

from shared import messages as m
from shared import topics as t
from shared.errors import ConfigError, DecodeError
from shared.zenoh_config import add_zenoh_args, open_session, settings_from_args


def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("key", metavar="KEY",
                        help=f"key expression (e.g. 'hopper/**') or topic name ({', '.join(sorted(t.BY_NAME))})")
    parser.add_argument("--count", type=int, default=None, metavar="N", help="stop after N messages")
    parser.add_argument("--timeout", type=float, default=None, metavar="S", help="stop after S seconds")
    add_zenoh_args(parser)


def resolve_key(key: str, namespace: str | None) -> str:
    """A registry topic name becomes its key pattern; anything else must be a valid key expression."""
    topic = t.BY_NAME.get(key)
    if topic is not None and topic.kind != "liveliness":
        return topic.pattern(namespace)
    try:
        expr = zenoh.KeyExpr(key)
    except zenoh.ZError as exc:
        raise ConfigError("KEY", f"not a topic name or valid key expression ({str(exc).split(' at /')[0]})", key,
                          source="cli") from None
    patterns = [zenoh.KeyExpr(tp.pattern(namespace)) for tp in t.BY_NAME.values()]
    namespaced = [zenoh.KeyExpr(tp.pattern("*")) for tp in t.BY_NAME.values()]  # another robot's namespace
    if not any(expr.intersects(p) for p in (*patterns, *namespaced)):  # a typo would print nothing for ever
        close = difflib.get_close_matches(key, [*t.BY_NAME, *(str(p) for p in patterns)], n=3, cutoff=0.5)
        hint = f"; did you mean {' or '.join(close)}?" if close else f" (topic names: {', '.join(sorted(t.BY_NAME))})"
        raise ConfigError("KEY", f"matches no hopper topic{hint}", key, source="cli")
    return str(expr)


def _json_default(obj: Any) -> Any:
    return obj.hex() if isinstance(obj, bytes) else repr(obj)


def format_sample(key: str, payload: bytes) -> str:
    """One output line for a received payload."""
    try:
        msg = m.decode(payload)
    except DecodeError as exc:
        return f"{key} !undecodable {exc} {payload[:32].hex()}"
    return f"{key} {json.dumps(m.to_dict(msg), default=_json_default)}"


def run(args: argparse.Namespace) -> int:
    if args.count is not None and args.count < 1:
        raise ConfigError("--count", "must be >= 1", args.count, source="cli")
    if args.timeout is not None and args.timeout <= 0:
        raise ConfigError("--timeout", "must be > 0", args.timeout, source="cli")
    settings = settings_from_args(args)
    key = resolve_key(args.key, settings.namespace)
    samples: queue.Queue[tuple[str, bytes]] = queue.Queue()
    deadline = None if args.timeout is None else time.monotonic() + args.timeout
    seen = 0
    with open_session(settings, "echo") as session:
        session.declare_subscriber(key, lambda s: samples.put((str(s.key_expr), s.payload.to_bytes())))
        while args.count is None or seen < args.count:
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                break
            try:
                k, payload = samples.get(timeout=remaining)
            except queue.Empty:
                break
            print(format_sample(k, payload), flush=True)
            seen += 1
    if args.count is not None and seen < args.count:
        print(f"hopper echo: got {seen} of {args.count} messages within {args.timeout} s", file=sys.stderr)
        return 1
    return 0
