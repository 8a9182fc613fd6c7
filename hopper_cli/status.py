"""``hopper status``: which services are alive (liveliness tokens) and what they report, as a table.

Connects as a zenoh client (no token of its own), lists ``hopper/alive/*`` and queries
``hopper/status/*``.  ``--wait NAME`` first waits (bounded by ``--timeout``) until those services are
alive; the exit code is 1 if any of them is missing.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from shared import messages as m
from shared.runtime import alive_services, query_status, wait_alive
from shared.zenoh_config import add_zenoh_args, open_session, settings_from_args


def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--timeout", type=float, default=1.0, metavar="S",
                        help="seconds to wait for replies, and for --wait (default %(default)s)")
    parser.add_argument("--wait", action="append", default=[], metavar="NAME",
                        help="wait until this service is alive first (repeatable)")
    parser.add_argument("--json", action="store_true", help="print one JSON object per service instead of a table")
    add_zenoh_args(parser)


def _row(name: str, alive: bool, st: m.ServiceStatus | None) -> dict[str, Any]:
    if st is None:
        return {"service": name, "alive": alive}
    return {"service": name, "alive": alive, "uptime_s": round(st.uptime_s, 1),
            "received": int(sum(st.received.values())), "published": int(sum(st.published.values())),
            "dropped_bad": st.dropped_bad, "last_error": st.last_error,
            "info": dict(sorted(st.info.items()))}


def format_table(rows: list[dict[str, Any]]) -> str:
    """Fixed-width table of :func:`_row` dicts (missing status shows as ``-``)."""
    cols = ["service", "alive", "uptime_s", "received", "published", "dropped_bad", "info", "last_error"]
    cells = [[_cell(r.get(c, "-")) for c in cols] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    lines = ["  ".join(c.upper().ljust(w) for c, w in zip(cols, widths)).rstrip()]
    lines += ["  ".join(v.ljust(w) for v, w in zip(row, widths)).rstrip() for row in cells]
    return "\n".join(lines)


def _cell(value: Any) -> str:
    if isinstance(value, bool):
        return "yes" if value else "NO"
    if isinstance(value, dict):
        return " ".join(f"{k}={v:g}" for k, v in value.items()) or "-"
    if isinstance(value, str):
        return value[:60] or "-"
    return str(value)


def run(args: argparse.Namespace) -> int:
    settings = settings_from_args(args)
    with open_session(settings, "status") as session:
        missing = wait_alive(session, set(args.wait), args.timeout, settings.namespace) if args.wait else set()
        alive = alive_services(session, settings.namespace, args.timeout)
        statuses = {st.service: st for st in query_status(session, settings.namespace, args.timeout)}
    rows = [_row(name, name in alive, statuses.get(name)) for name in sorted(alive | set(statuses) | missing)]
    if args.json:
        for row in rows:
            print(json.dumps(row))
    else:
        print(format_table(rows) if rows else "no hopper services on the bus")
    return 1 if missing else 0
