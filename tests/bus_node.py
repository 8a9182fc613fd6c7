"""A tiny two-role bus process for tests/test_bus.py (run as a script, not collected by pytest).

``pong``: answers every JointState with a JointCommand whose ``source_seq`` is the state's seq.
``ping``: handshakes with pong, sends ``--count`` states with ``--bad`` malformed payloads mixed in,
waits for every answer, prints one JSON result line on stdout, then stays alive until SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import time
from typing import Any

from shared import messages as m
from shared import topics as t
from shared.runtime import Publisher, Service, setup_logging
from shared.zenoh_config import add_zenoh_args, settings_from_args

PROBE_SEQ_BASE = 1 << 40  # handshake probes use seqs far above the burst's
BAD_PAYLOADS = (
    b"",
    b"\xff\xfe garbage",
    m.encode(m.StopRequest(1, 1, "a StopRequest on the joint_state key")),
    b"\x82\xa4type\xaaJointState\xa1v\x01",  # envelope with every field missing
)


def state(seq: int) -> m.JointState:
    return m.JointState(time.monotonic_ns(), seq, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0, 0, 0)


def pong(svc: Service) -> int:
    pub = svc.publisher(t.JOINT_COMMAND)
    zero = m.JointTarget(0.0, 0.0, 0.0, 0.0, 0.0)

    def on_state(msg: m.JointState) -> None:
        pub.put(m.JointCommand(time.monotonic_ns(), pub.next_seq(), zero, zero, "staging", 0, msg.seq))

    svc.subscribe(t.JOINT_STATE, on_state)
    svc.wait()
    return 0


def _handshake(pub: Publisher[Any], replies: queue.Queue[m.JointCommand], timeout: float) -> bool:
    """Probe until pong answers: both directions are routed once one reply arrives."""
    deadline = time.monotonic() + timeout
    probe = PROBE_SEQ_BASE
    while time.monotonic() < deadline:
        pub.put(state(probe))
        probe += 1
        try:
            replies.get(timeout=0.05)
            return True
        except queue.Empty:
            continue
    return False


def ping(svc: Service, count: int, bad: int, timeout: float) -> int:
    replies: queue.Queue[m.JointCommand] = svc.fifo(t.JOINT_COMMAND)
    pub = svc.publisher(t.JOINT_STATE)
    if not _handshake(pub, replies, timeout):
        print(json.dumps({"error": "no answer from pong"}), flush=True)
        return 1
    every = max(1, count // max(1, bad))
    bad_sent = 0
    for i in range(count):
        pub.put(state(i))
        if bad_sent < bad and i % every == 0:
            pub.put_raw(BAD_PAYLOADS[bad_sent % len(BAD_PAYLOADS)])
            bad_sent += 1
    seen: list[int] = []
    deadline = time.monotonic() + timeout
    while len(seen) < count and time.monotonic() < deadline:
        try:
            cmd = replies.get(timeout=max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            break
        if cmd.source_seq < PROBE_SEQ_BASE:
            seen.append(cmd.source_seq)
    result = {"sent": count, "replies": len(seen), "in_order": seen == sorted(seen),
              "missing": sorted(set(range(count)) - set(seen))[:10], "bad_sent": bad_sent}
    print(json.dumps(result), flush=True)
    svc.wait()
    return 0 if len(seen) == count else 1


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("role", choices=["ping", "pong"])
    p.add_argument("--count", type=int, default=100)
    p.add_argument("--bad", type=int, default=0)
    p.add_argument("--timeout", type=float, default=30.0)
    add_zenoh_args(p)
    args = p.parse_args()
    setup_logging(args.role, "INFO")
    with Service(args.role, settings_from_args(args)) as svc:
        svc.install_signal_handlers()
        return pong(svc) if args.role == "pong" else ping(svc, args.count, args.bad, args.timeout)


if __name__ == "__main__":
    sys.exit(main())
