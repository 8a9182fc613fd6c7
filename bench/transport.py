"""Transport benchmark (prints figures; not a test).  Run: ``.venv/bin/python bench/transport.py``.

1. Round trip between two processes through the project's helpers (``Service`` publisher -> router
   -> ``Service`` subscriber that answers -> router -> FIFO), p50/p99, next to a raw UDP ping-pong on
   127.0.0.1 in the same run.
2. The recorder's sustained rate with zero loss: a sender blasts pre-encoded JointState payloads
   through the router at a running ``hopper-recorder``; the rate is messages / (first send -> last
   recorded), and the MCAP file is read back to check that every sequence number is there.

Everything stays on 127.0.0.1; every loop is bounded in count and time.
"""

from __future__ import annotations

import argparse
import queue
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import zenoh

from hopper_cli.procs import terminate
from shared import messages as m
from shared import stats
from shared import topics as t
from shared.errors import HopperError
from shared.mcap_io import read_log
from shared.runtime import Service, alive_services, query_status
from shared.zenoh_config import ZenohSettings, free_loopback_port, open_session

BIN = Path(sys.executable).parent
UDP_SIZE = 64
RAW_PING_KEY, RAW_PONG_KEY = "bench/raw/ping", "bench/raw/pong"  # outside hopper/**: not recorded




def percentiles(samples_ns: list[int]) -> tuple[float, float]:
    """(p50, p99) in µs."""
    p50, p99 = stats.percentiles(samples_ns, (0.5, 0.99))
    return p50 / 1e3, p99 / 1e3


def joint_state(seq: int) -> m.JointState:
    return m.JointState(time.monotonic_ns(), seq, 0.1, 0.2, 0.3, -0.4, 0.5, 0.6, 0.26, 0.01, 0.0, 0.0, 10, 10, 0, 0)


# ------------------------------------------------------------------------------------------ child roles
def udp_echo(port: int, count: int) -> None:
    """Echo ``count`` datagrams back to their sender, then exit (bounded by a 60 s socket timeout)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))
        s.settimeout(60.0)
        for _ in range(count):
            data, addr = s.recvfrom(2048)
            s.sendto(data, addr)


def bus_pong(endpoint: str, inline: bool) -> None:
    """Answer every JointState with a JointCommand (source_seq = the state's seq) until SIGTERM."""
    with Service("bench_pong", ZenohSettings(connect=(endpoint,))) as svc:
        svc.install_signal_handlers()
        pub = svc.publisher(t.JOINT_COMMAND)
        zero = m.JointTarget(0.0, 0.0, 0.0, 0.0, 0.0)
        svc.subscribe(t.JOINT_STATE, lambda s: pub.put(
            m.JointCommand(time.monotonic_ns(), pub.next_seq(), zero, zero, "staging", 0, s.seq)), inline=inline)
        svc.wait(120.0)


def raw_pong(endpoint: str) -> None:
    """Plain zenoh (no hopper codec, no Service): echo every payload from ping/raw to pong/raw for 120 s."""
    with open_session(ZenohSettings(connect=(endpoint,))) as s:
        pub = s.declare_publisher(RAW_PONG_KEY, congestion_control=zenoh.CongestionControl.BLOCK,
                                  priority=zenoh.Priority.REAL_TIME, express=True)
        s.declare_subscriber(RAW_PING_KEY, lambda smp: pub.put(smp.payload))
        time.sleep(120.0)  # the parent terminates this child when done


# ------------------------------------------------------------------------------------------ measurements
def _child(*args: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, __file__, *args], stdin=subprocess.DEVNULL)


def bench_udp(count: int, warmup: int) -> list[int]:
    port = free_loopback_port()
    child = _child("--role", "udp-echo", "--port", str(port), "--count", str(count + warmup))
    rtts = []
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(10.0)
            payload = b"x" * UDP_SIZE
            deadline = time.monotonic() + 30.0
            while True:  # the echo socket may not be bound yet: probe until it answers
                s.sendto(payload, ("127.0.0.1", port))
                try:
                    s.settimeout(0.05)
                    s.recvfrom(2048)
                    break
                except TimeoutError:
                    if time.monotonic() > deadline:
                        raise HopperError("UDP echo child never answered") from None
            s.settimeout(10.0)
            for i in range(count + warmup - 1):
                t0 = time.perf_counter_ns()
                s.sendto(payload, ("127.0.0.1", port))
                s.recvfrom(2048)
                if i >= warmup:
                    rtts.append(time.perf_counter_ns() - t0)
    finally:
        child.wait(10.0)
    return rtts


def _start_router(endpoint: str) -> subprocess.Popen[bytes]:
    router = subprocess.Popen([str(BIN / "hopper-router"), "--listen", endpoint, "--log-level", "WARNING"],
                              stdin=subprocess.DEVNULL)
    deadline = time.monotonic() + 30.0
    while True:
        try:
            with open_session(ZenohSettings(connect=(endpoint,))) as s:
                if "router" in alive_services(s, timeout=1.0):
                    return router
        except HopperError:
            pass
        if time.monotonic() > deadline or router.poll() is not None:
            raise HopperError("hopper-router did not come up")
        time.sleep(0.05)


def _stop(proc: subprocess.Popen[bytes]) -> None:
    terminate(proc, 10.0)


def bench_bus_rtt(endpoint: str, count: int, warmup: int, inline: bool = False) -> tuple[list[int], int]:
    """Round trips JointState -> pong -> JointCommand; returns (RTTs in ns, payload bytes).

    ``inline``: both ends' subscriptions run on zenoh's receive thread (``Service.subscribe(inline=True)``).
    """
    pong = _child("--role", "bus-pong", "--endpoint", endpoint, *(["--inline"] if inline else []))
    rtts: list[int] = []
    try:
        with Service("bench_ping", ZenohSettings(connect=(endpoint,))) as svc:
            replies: queue.Queue[m.JointCommand] = svc.fifo(t.JOINT_COMMAND, inline=inline)
            pub = svc.publisher(t.JOINT_STATE)
            deadline = time.monotonic() + 30.0
            while True:  # handshake: pong's subscription and our reply path are both routed
                pub.put(joint_state(pub.next_seq()))
                try:
                    replies.get(timeout=0.05)
                    break
                except queue.Empty:
                    if time.monotonic() > deadline:
                        raise HopperError("bench_pong never answered") from None
            while not replies.empty():
                replies.get_nowait()
            size = len(m.encode(joint_state(0)))
            for i in range(count + warmup):
                msg = joint_state(pub.next_seq())
                t0 = time.perf_counter_ns()
                pub.put(msg)
                reply = replies.get(timeout=10.0)
                dt = time.perf_counter_ns() - t0
                if reply.source_seq != msg.seq:
                    raise HopperError(f"reply out of order: {reply.source_seq} != {msg.seq}")
                if i >= warmup:
                    rtts.append(dt)
    finally:
        _stop(pong)
    return rtts, size


def bench_raw_rtt(endpoint: str, count: int, warmup: int, size: int) -> list[int]:
    """Round trips of ``size``-byte payloads through the same router with plain zenoh (FIFO handler recv)."""
    pong = _child("--role", "raw-pong", "--endpoint", endpoint)
    rtts: list[int] = []
    try:
        with open_session(ZenohSettings(connect=(endpoint,))) as s:
            sub = s.declare_subscriber(RAW_PONG_KEY, zenoh.handlers.FifoChannel(16))
            pub = s.declare_publisher(RAW_PING_KEY, congestion_control=zenoh.CongestionControl.BLOCK,
                                      priority=zenoh.Priority.REAL_TIME, express=True)
            deadline = time.monotonic() + 30.0
            payload = b"x" * size
            while True:  # handshake until the echo path is routed
                pub.put(payload)
                if sub.try_recv() is not None:
                    break
                if time.monotonic() > deadline:
                    raise HopperError("raw pong never answered")
                time.sleep(0.05)
            while sub.try_recv() is not None:
                pass
            for i in range(count + warmup):
                t0 = time.perf_counter_ns()
                pub.put(payload)
                sub.recv()
                if i >= warmup:
                    rtts.append(time.perf_counter_ns() - t0)
    finally:
        _stop(pong)
    return rtts


def _recorded(session: Any) -> float:
    for st in query_status(session, timeout=1.0):
        if st.service == "recorder":
            return st.info.get("recorded", 0.0)
    return -1.0


def bench_recorder(endpoint: str, count: int, express: bool, out: Path) -> dict[str, float]:
    """Blast ``count`` JointStates at a recorder; returns rates and the loss found in the file."""
    rec = subprocess.Popen([str(BIN / "hopper-recorder"), "-o", str(out), "--connect", endpoint,
                            "--log-level", "WARNING"], stdin=subprocess.DEVNULL)
    try:
        with Service("bench_sender", ZenohSettings(connect=(endpoint,))) as svc:
            # the sender's QoS is the variable under test, so it declares its own publisher
            pub = svc.session.declare_publisher(t.JOINT_STATE.key(), encoding="application/msgpack",
                                                congestion_control=zenoh.CongestionControl.BLOCK,
                                                priority=zenoh.Priority.REAL_TIME, express=express)
            deadline = time.monotonic() + 30.0
            while not pub.matching_status.matching:  # type: ignore[attr-defined]  # stub says bool
                if time.monotonic() > deadline or rec.poll() is not None:
                    raise HopperError("the recorder never subscribed")
                time.sleep(0.01)
            payloads = [m.encode(joint_state(i)) for i in range(count)]  # encode outside the timed loop
            t0 = time.perf_counter()
            for p in payloads:
                pub.put(p)
            t_sent = time.perf_counter()
            deadline = time.monotonic() + 120.0
            while _recorded(svc.session) < count:
                if time.monotonic() > deadline:
                    break
                time.sleep(0.02)
            t_done = time.perf_counter()
            pub.undeclare()
    finally:
        _stop(rec)
    seqs = [r.sequence for r in read_log(out, [t.JOINT_STATE.key()], decode=False)]
    missing = count - len(set(seqs) & set(range(count)))
    return {"sent_per_s": count / (t_sent - t0), "recorded_per_s": count / (t_done - t0),
            "in_file": float(len(seqs)), "missing": float(missing), "bytes_per_msg": out.stat().st_size / count}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--role", choices=["main", "udp-echo", "bus-pong", "raw-pong"], default="main",
                   help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--endpoint", default="", help=argparse.SUPPRESS)
    p.add_argument("--inline", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--count", type=int, default=5000, help="round trips per transport (default %(default)s)")
    p.add_argument("--warmup", type=int, default=200, help="round trips not counted (default %(default)s)")
    p.add_argument("--recorder-count", type=int, default=200_000, help="messages in the recorder run (0: skip it)")
    args = p.parse_args()
    if args.role == "udp-echo":
        udp_echo(args.port, args.count)
        return 0
    if args.role == "bus-pong":
        bus_pong(args.endpoint, args.inline)
        return 0
    if args.role == "raw-pong":
        raw_pong(args.endpoint)
        return 0

    print(f"bench/transport.py: {args.count} round trips after {args.warmup} warm-up; 127.0.0.1 only")
    udp = bench_udp(args.count, args.warmup)
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = _start_router(endpoint)
    try:
        bus, size = bench_bus_rtt(endpoint, args.count, args.warmup)
        raw = bench_raw_rtt(endpoint, args.count, args.warmup, size)
        inline, _ = bench_bus_rtt(endpoint, args.count, args.warmup, inline=True)
        rows = [(f"raw UDP ping-pong, {UDP_SIZE} B", udp),
                (f"plain zenoh client -> router -> client and back, {size} B", raw),
                (f"hopper Service -> router -> Service and back, {size} B msgpack", bus),
                ("  same, subscriptions inline (zenoh's receive thread)", inline)]
        print(f"{'transport':<62} {'p50 µs':>8} {'p99 µs':>8}")
        for label, rtt in rows:
            print(f"{label:<62} {percentiles(rtt)[0]:8.1f} {percentiles(rtt)[1]:8.1f}")
        with tempfile.TemporaryDirectory() as tmp:
            for express in (True, False) if args.recorder_count else ():
                r = bench_recorder(endpoint, args.recorder_count, express, Path(tmp) / f"rec{express}.mcap")
                print(f"recorder, {args.recorder_count} JointStates, sender express={express}: "
                      f"sent {r['sent_per_s']:,.0f} msg/s, recorded {r['recorded_per_s']:,.0f} msg/s sustained, "
                      f"{int(r['in_file'])} in file, {int(r['missing'])} missing, {r['bytes_per_msg']:.1f} B/msg "
                      f"on disk")
    finally:
        _stop(router)
    return 0


if __name__ == "__main__":
    sys.exit(main())
