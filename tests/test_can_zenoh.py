"""The ``hopper_zenoh`` python-can interface: frames between buses over a loopback zenoh router."""

from __future__ import annotations

import asyncio
import io
import time
from collections.abc import Callable, Iterator
from typing import Any

import can
import moteus
import pytest
from moteus import multiplex as mp
from moteus.protocol import Register, Writer, parse_registers

from shared import messages as m
from shared import topics as t
from shared.can_zenoh import ZenohCanBus
from shared.runtime import Service
from shared.zenoh_config import ZenohSettings

TIMEOUT_S = 5.0
PING_ID = 0x7FF


def link_up(a: can.BusABC, b: can.BusABC, timeout: float = TIMEOUT_S) -> None:
    """Wait until frames flow both ways (zenoh declarations take a few ms to reach the peer), then drain."""
    for src, dst in ((a, b), (b, a)):
        deadline = time.monotonic() + timeout
        while True:
            src.send(can.Message(arbitration_id=PING_ID, is_extended_id=False, data=b""))
            if dst.recv(0.01) is not None:
                break
            assert time.monotonic() < deadline, "hopper_zenoh link did not come up"
    for bus in (a, b):
        while bus.recv(0.05) is not None:
            pass


@pytest.fixture
def pair(router_endpoint: str) -> Iterator[tuple[can.BusABC, can.BusABC]]:
    a = can.Bus(interface="hopper_zenoh", channel="can0", zenoh_connect=router_endpoint, sender="a")
    b = can.Bus(interface="hopper_zenoh", channel="can0", zenoh_connect=router_endpoint, sender="b")
    link_up(a, b)
    try:
        yield a, b
    finally:
        a.shutdown()
        b.shutdown()


def test_plugin_entry_point_gives_the_zenoh_bus(pair: tuple[can.BusABC, can.BusABC]) -> None:
    a, _ = pair
    assert isinstance(a, ZenohCanBus)
    assert a.protocol == can.CanProtocol.CAN_FD


def test_fd_frame_round_trip_keeps_every_attribute(pair: tuple[can.BusABC, can.BusABC]) -> None:
    a, b = pair
    data = bytes(range(64))
    a.send(can.Message(arbitration_id=0x18001, is_extended_id=True, is_fd=True, bitrate_switch=True, data=data))
    got = b.recv(TIMEOUT_S)
    assert got is not None
    assert (got.arbitration_id, got.is_extended_id, got.is_fd, got.bitrate_switch) == (0x18001, True, True, True)
    assert bytes(got.data) == data and got.dlc == 64 and got.is_rx
    a.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02"))
    got = b.recv(TIMEOUT_S)
    assert got is not None
    assert (got.arbitration_id, got.is_extended_id, got.is_fd, got.bitrate_switch) == (0x123, False, False, False)
    assert bytes(got.data) == b"\x01\x02"


def test_frames_keep_their_order_and_own_frames_are_not_echoed(pair: tuple[can.BusABC, can.BusABC]) -> None:
    a, b = pair
    for i in range(200):
        a.send(can.Message(arbitration_id=i, is_extended_id=False, data=bytes([i % 256])))
    got = [b.recv(TIMEOUT_S) for _ in range(200)]
    assert [g.arbitration_id for g in got if g is not None] == list(range(200))
    assert a.recv(0.05) is None
    b.send(can.Message(arbitration_id=7, is_extended_id=False, data=b""))
    got_a = a.recv(TIMEOUT_S)
    assert got_a is not None and got_a.arbitration_id == 7


def test_receive_own_messages(router_endpoint: str) -> None:
    with can.Bus(interface="hopper_zenoh", channel="can1", zenoh_connect=router_endpoint, sender="solo",
                 receive_own_messages=True) as bus:
        bus.send(can.Message(arbitration_id=5, is_extended_id=False, data=b"x"))
        got = bus.recv(TIMEOUT_S)  # local delivery inside the session: no propagation delay
        assert got is not None and got.arbitration_id == 5 and not got.is_rx


def test_channels_are_separate(router_endpoint: str) -> None:
    def bus(channel: str, sender: str) -> can.BusABC:
        return can.Bus(interface="hopper_zenoh", channel=channel, zenoh_connect=router_endpoint, sender=sender)

    with bus("can0", "w") as a, bus("can0", "x") as a_peer, bus("can1", "y") as b, bus("can1", "z") as c:
        link_up(a, a_peer)
        link_up(b, c)
        a.send(can.Message(arbitration_id=1, is_extended_id=False, data=b"a"))
        c.send(can.Message(arbitration_id=2, is_extended_id=False, data=b"c"))
        got_a, got_b = a_peer.recv(TIMEOUT_S), b.recv(TIMEOUT_S)
        assert got_a is not None and got_a.arbitration_id == 1
        assert got_b is not None and got_b.arbitration_id == 2
        assert b.recv(0.05) is None


def test_bad_payloads_are_dropped_and_counted(router: ZenohSettings, pair: tuple[can.BusABC, can.BusABC],
                                              wait_until: Callable[..., Any]) -> None:
    a, b = pair
    key = t.CAN_FRAMES.key(None, channel="can0")
    bad_frame = m.CanFrame(stamp_ns=0, seq=0, sender="evil", arbitration_id=0x10, data=b"\x00" * 9,
                           is_extended_id=False, is_fd=False, bitrate_switch=False)
    with Service("evil", router) as svc:
        pub = svc.session.declare_publisher(key)
        deadline = time.monotonic() + TIMEOUT_S
        while not pub.matching_status.matching:  # this session has no subscriber: a match is remote
            assert time.monotonic() < deadline, "no subscriber seen"
            time.sleep(0.005)
        pub.put(b"\xc1not msgpack")
        pub.put(m.encode(m.StopRequest(stamp_ns=0, seq=0, reason="wrong type")))
        pub.put(m.encode(bad_frame))  # 9 bytes in a classic frame
        pub.undeclare()
    assert isinstance(b, ZenohCanBus)
    wait_until(lambda: b.dropped_bad >= 3, TIMEOUT_S, what="three bad frames counted")
    a.send(can.Message(arbitration_id=0x42, is_extended_id=False, data=b"ok"))
    got = b.recv(TIMEOUT_S)
    assert got is not None and got.arbitration_id == 0x42  # the bus still works
    assert b.dropped_bad == 3 and b.recv(0.05) is None


@pytest.mark.parametrize("msg", [
    can.Message(arbitration_id=1, is_extended_id=False, data=bytes(9)),
    can.Message(arbitration_id=1, is_extended_id=False, is_fd=True, data=bytes(65)),
    can.Message(arbitration_id=0x800, is_extended_id=False, data=b""),
    can.Message(arbitration_id=1, is_extended_id=False, is_remote_frame=True),
])
def test_frames_that_cannot_be_carried_are_refused(pair: tuple[can.BusABC, can.BusABC], msg: can.Message) -> None:
    with pytest.raises(can.CanOperationError):
        pair[0].send(msg)


def test_bad_channel_and_dead_router_fail_to_open(free_port: int) -> None:
    with pytest.raises(can.CanInitializationError, match="key chunk"):
        can.Bus(interface="hopper_zenoh", channel="can/0", zenoh_connect=f"tcp/127.0.0.1:{free_port}")
    with pytest.raises(can.CanInitializationError, match="cannot join"):
        can.Bus(interface="hopper_zenoh", channel="can0", zenoh_connect=f"tcp/127.0.0.1:{free_port}")
    with pytest.raises(can.CanInitializationError, match="cannot join"):
        can.Bus(interface="hopper_zenoh", channel="can0", zenoh_connect="udp/127.0.0.1:7446")


def test_shutdown_is_idempotent_and_final(router_endpoint: str) -> None:
    bus = can.Bus(interface="hopper_zenoh", channel="can0", zenoh_connect=router_endpoint)
    bus.shutdown()
    bus.shutdown()
    with pytest.raises(can.CanOperationError):
        bus.send(can.Message(arbitration_id=1, is_extended_id=False, data=b""))


class _EchoServo(can.Listener):
    """Minimal moteus responder: replies to queries with MODE and a POSITION equal to the commanded one."""

    def __init__(self, bus: can.BusABC, servo_id: int) -> None:
        self.bus, self.id, self.position = bus, servo_id, 0.0

    def on_message_received(self, msg: can.Message) -> None:
        arb = msg.arbitration_id
        if arb & 0x7F != self.id or (arb >> 8) & 0x7F == self.id:
            return
        regs = parse_registers(bytes(msg.data))
        self.position = float(regs.command.get(Register.COMMAND_POSITION, self.position))
        if not arb & 0x8000:
            return
        want = dict(regs.query)
        lo, hi = min(want), max(want)
        buf = io.BytesIO()
        w = Writer(buf)
        comb = mp.WriteCombiner(w, mp.REPLY_BASE, lo, [want.get(r, mp.IGNORE) for r in range(lo, hi + 1)])
        for r in range(lo, hi + 1):
            if comb.maybe_write():
                if r == Register.POSITION:
                    w.write_position(self.position, want[r])
                else:
                    w.write_int(10 if r == Register.MODE else 0, want[r])
        self.bus.send(can.Message(arbitration_id=(self.id << 8) | ((arb >> 8) & 0x7F), is_extended_id=True,
                                  is_fd=True, bitrate_switch=True, data=buf.getvalue()))


def test_moteus_transport_cycles_over_the_link(router_endpoint: str) -> None:
    """moteus.PythonCan on hopper_zenoh: one cycle with two servos, replies parsed by the library."""
    servo_bus = can.Bus(interface="hopper_zenoh", channel="can0", zenoh_connect=router_endpoint, sender="servos")
    notifier = can.Notifier(servo_bus, [_EchoServo(servo_bus, 1), _EchoServo(servo_bus, 9)])

    async def go() -> list[moteus.Result]:
        transport = moteus.PythonCan(interface="hopper_zenoh", channel="can0", zenoh_connect=router_endpoint,
                                     sender="host")
        try:
            c1 = moteus.Controller(id=1, transport=transport)
            c9 = moteus.Controller(id=9, transport=transport)
            deadline = time.monotonic() + TIMEOUT_S
            while True:  # the first frames may go out before the servo's subscription reached us
                try:
                    await asyncio.wait_for(transport.cycle([c1.make_query(), c9.make_query()]), 0.05)
                    break
                except TimeoutError:
                    assert time.monotonic() < deadline, "servos never answered"
            out: list[moteus.Result] = []
            for k in range(20):
                out = await asyncio.wait_for(transport.cycle([
                    c1.make_position(position=0.01 * k, watchdog_timeout=0.1, query=True),
                    c9.make_position(position=-0.02 * k, watchdog_timeout=0.1, query=True)]), TIMEOUT_S)
            return out
        finally:
            transport.close()

    try:
        results = asyncio.run(go())
    finally:
        notifier.stop()
        servo_bus.shutdown()
    by_id = {r.id: r.values for r in results}
    assert by_id[1][Register.POSITION] == pytest.approx(0.19)
    assert by_id[9][Register.POSITION] == pytest.approx(-0.38)
    assert by_id[1][Register.MODE] == 10
