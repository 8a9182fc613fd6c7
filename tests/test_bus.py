"""Processes on the bus: two exchange messages through the project's router, a third sees both tokens;
bad messages are dropped and counted, never crash a service."""

from __future__ import annotations

import json
import queue
import signal
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from shared import messages as m
from shared import topics as t
from shared.runtime import Service, alive_services, query_status
from shared.zenoh_config import ZenohSettings

BUS_NODE = Path(__file__).resolve().parent / "bus_node.py"
COUNT = 500
BAD = 20


def _json_lines(text: str) -> list[dict[str, Any]]:
    return [json.loads(line) for line in text.splitlines() if line.startswith("{")]


def test_two_processes_through_router_third_sees_tokens(spawn: Any, router_process: str,
                                                         wait_until: Callable[..., Any]) -> None:
    ep = router_process
    pong = spawn.script(BUS_NODE, "pong", "--connect", ep)
    ping = spawn.script(BUS_NODE, "ping", "--connect", ep, "--count", str(COUNT), "--bad", str(BAD))
    result = wait_until(lambda: _json_lines(ping.stdout()) or ping.poll() is not None, timeout=60.0,
                        what="ping's result")
    assert ping.poll() is None, f"ping exited early: {ping.stderr()[-2000:]}"
    assert result == [{"sent": COUNT, "replies": COUNT, "in_order": True, "missing": [], "bad_sent": BAD}]

    status = spawn("hopper", "status", "--connect", ep, "--wait", "ping", "--wait", "pong", "--timeout", "20",
                   "--json")
    assert status.wait(60.0) == 0, status.stderr()
    rows = {r["service"]: r for r in _json_lines(status.stdout())}
    assert {"ping", "pong", "router"} <= set(rows)
    assert rows["ping"]["alive"] and rows["pong"]["alive"]
    assert rows["pong"]["dropped_bad"] == BAD
    assert rows["pong"]["received"] >= COUNT and rows["pong"]["published"] >= COUNT
    assert rows["ping"]["dropped_bad"] == 0

    pong.signal(signal.SIGKILL)  # a crashed service's token goes away
    pong.wait(10.0)
    with Service("observer", ZenohSettings(connect=(ep,))) as obs:
        wait_until(lambda: "pong" not in alive_services(obs.session, timeout=0.5), timeout=20.0,
                   what="pong's token to vanish")
        assert "ping" in alive_services(obs.session, timeout=1.0)
    ping.signal(signal.SIGTERM)
    assert ping.wait(10.0) == 0, ping.stderr()
    assert "dropped bad message" in pong.stderr()
    assert spawn.procs[0].poll() is None  # the router survived it all


@pytest.mark.parametrize("inline", [False, True], ids=["thread", "inline"])
def test_bad_payloads_and_failing_handlers_are_counted(router: ZenohSettings, wait_until: Callable[..., Any],
                                                       inline: bool) -> None:
    """In one process: garbage, wrong types and a raising callback are dropped+counted; good messages flow on
    (also when the callback runs inline on zenoh's receive thread)."""
    got: queue.Queue[m.StopRequest] = queue.Queue()
    threads: list[str] = []

    def handler(msg: m.StopRequest) -> None:
        threads.append(type(threading.current_thread()).__name__)
        if msg.reason == "boom":
            raise RuntimeError("handler failure")
        got.put(msg)

    with Service("sink", router) as sink, Service("source", router) as source:
        sink.subscribe(t.STOP, handler, inline=inline)
        pub = source.publisher(t.STOP)
        wait_until(pub.has_subscribers, timeout=20.0, what="the subscription")
        for payload in (b"", b"\x00\x01", m.encode(m.SimTick(1, 1, 5, 5)), b"\x81\xa4type\xa4Nope"):
            pub.put_raw(payload)
        pub.put(m.StopRequest(1, pub.next_seq(), "boom"))
        pub.put(m.StopRequest(2, pub.next_seq(), "ok"))
        assert got.get(timeout=20.0).reason == "ok"
        st = sink.status()
        assert st.dropped_bad == 5
        assert "handler error" in st.last_error
        assert st.received["stop"] == 2  # both well-formed messages decoded

        replies = {s.service: s for s in query_status(source.session, timeout=2.0)}
        assert replies["sink"].dropped_bad == 5 and "router" in replies
    # inline: zenoh's own receive thread (Python did not start it); else the subscriber's Python thread
    assert threads == (["_DummyThread"] * 2 if inline else ["Thread"] * 2)


@pytest.mark.parametrize("inline", [False, True], ids=["thread", "inline"])
def test_latest_and_fifo_subscriptions(router: ZenohSettings, wait_until: Callable[..., Any], inline: bool) -> None:
    with Service("a", router) as a, Service("b", router) as b:
        latest = b.latest(t.SIM_TICK, inline=inline)
        fifo = b.fifo(t.SIM_TICK, inline=inline)
        pub = a.publisher(t.SIM_TICK)
        wait_until(pub.has_subscribers, timeout=20.0, what="the subscriptions")
        for i in range(50):
            pub.put(m.SimTick(i, pub.next_seq(), i, i * 2_000_000))
        assert [fifo.get(timeout=20.0).tick for _ in range(50)] == list(range(50))
        msg = latest.wait(timeout=20.0, after=49)
        assert msg is not None and msg.tick == 49 and latest.count == 50
        assert latest.age_s() < float("inf")


def test_an_inline_fifo_must_be_unbounded(router: ZenohSettings) -> None:
    with Service("a", router) as a, pytest.raises(ValueError, match="unbounded"):
        a.fifo(t.SIM_TICK, maxsize=4, inline=True)
