"""The CAN cycle link (shared/can_cycle.py): one bus message per moteus ``transport.cycle`` each way."""

from __future__ import annotations

import asyncio
import math
import threading
from collections.abc import Callable, Iterator
from typing import Any

import can
import moteus
import pytest
import zenoh
from moteus.protocol import Register

from services.sim.servos import decode_request, encode_reply
from shared import messages as m
from shared import topics as t
from shared.can_cycle import CycleServerBus, ZenohCycleDevice
from shared.zenoh_config import ZenohSettings, open_session

IDS = frozenset((1, 2))
TIMEOUT_S = 5.0
VALUES = {int(Register.MODE): 10, int(Register.POSITION): 0.25, int(Register.VELOCITY): -0.5,
          int(Register.TORQUE): 1.5, int(Register.FAULT): 0}


class Servos:
    """The simulator's frame loop in miniature: answer moteus queries for ``ids`` on ``bus`` in a thread."""

    def __init__(self, bus: can.BusABC, ids: frozenset[int] = IDS) -> None:
        self.bus = bus
        self.ids = ids
        self.frames: list[can.Message] = []
        self.bad = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.02)
            if msg is None:
                continue
            self.frames.append(msg)
            try:
                req = decode_request(msg.arbitration_id, bytes(msg.data), self.ids)
            except ValueError:
                self.bad += 1
                continue
            if req is not None and req.reply_wanted:
                self.bus.send(can.Message(arbitration_id=req.reply_id(), data=encode_reply(req.query, VALUES),
                                          is_extended_id=True, is_fd=True, bitrate_switch=True))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(TIMEOUT_S)


@pytest.fixture
def server(router: ZenohSettings) -> Iterator[tuple[CycleServerBus, Servos]]:
    inner = can.Bus(interface="hopper_zenoh", channel="can0", zenoh_connect=router.connect[0], sender="sim")
    bus = CycleServerBus("can0", router, inner=inner)
    servos = Servos(bus)
    try:
        yield bus, servos
    finally:
        servos.stop()
        bus.shutdown()


def commands(ctl: dict[int, moteus.Controller]) -> list[Any]:
    return [c.make_position(position=math.nan, velocity=0.0, feedforward_torque=0.5, kp_scale=0.0, kd_scale=0.0,
                            maximum_torque=2.0, watchdog_timeout=0.05, query=True) for c in ctl.values()]


async def first_cycle(transport: moteus.Transport, ctl: dict[int, moteus.Controller]) -> list[Any]:
    """Retry until the link is up (zenoh declarations take a few ms to reach the router)."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + TIMEOUT_S
    while True:
        try:
            return list(await asyncio.wait_for(transport.cycle(commands(ctl)), 0.2))
        except TimeoutError:
            assert loop.time() < deadline, "the cycle link did not come up"


def run_then_close(transport: moteus.Transport, coro: Any) -> Any:
    try:
        return asyncio.run(coro)
    finally:
        transport.close()


def cycle_messages(router: ZenohSettings) -> tuple[zenoh.Session, list[m.CanCycle]]:
    """A third session that records every CanCycle on the link."""
    seen: list[m.CanCycle] = []
    s = open_session(router, "probe")
    s.declare_subscriber(t.CAN_CYCLE.key(channel="can0"), lambda smp: seen.append(m.decode(smp.payload.to_bytes())))
    return s, seen


def test_a_cycle_is_one_message_each_way_with_real_moteus_frames(router: ZenohSettings,
                                                                server: tuple[CycleServerBus, Servos],
                                                                wait_until: Callable[..., Any]) -> None:
    bus, servos = server
    probe, seen = cycle_messages(router)
    device = ZenohCycleDevice(router, "can0")
    transport = moteus.Transport(device)
    ctl = {i: moteus.Controller(id=i, transport=transport) for i in sorted(IDS)}

    def answered(cycle: int) -> bool:
        return any(x.sender == "sim" and x.cycle == cycle for x in seen)

    async def run() -> list[Any]:
        await first_cycle(transport, ctl)
        results = list(await asyncio.wait_for(transport.cycle(commands(ctl)), TIMEOUT_S))
        wait_until(lambda: answered(device._cycle), timeout=TIMEOUT_S, what="both messages at the probe")
        return results

    try:
        results = run_then_close(transport, run())
    finally:
        probe.close()
    assert sorted(r.id for r in results) == [1, 2]
    for r in results:
        assert r.values[Register.MODE] == 10 and r.values[Register.POSITION] == pytest.approx(0.25)
        assert r.values[Register.TORQUE] == pytest.approx(1.5)
    (request,) = [x for x in seen if x.sender == "motor_bridge" and x.cycle == device._cycle]
    (reply,) = [x for x in seen if x.sender == "sim" and x.cycle == request.cycle]  # one message each way
    assert [f.arbitration_id for f in request.frames] == [0x8001, 0x8002]  # both servos' frames, one message
    assert [f.arbitration_id for f in reply.frames] == [0x100, 0x200]  # servo -> host 0
    for f in request.frames:  # padded to a CAN-FD length with 0x50 as moteus.PythonCan pads
        assert len(f.data) in (8, 12, 16, 20, 24, 32, 48, 64) and f.is_fd and f.bitrate_switch and f.is_extended_id
        assert moteus.parse_registers(f.data).command[Register.COMMAND_FEEDFORWARD_TORQUE] == pytest.approx(0.5)
    assert [f.arbitration_id for f in servos.frames[-2:]] == [0x8001, 0x8002]
    assert bus.cycles >= 2 and bus.dropped_bad == 0


def test_the_server_answers_the_per_frame_link_too(router: ZenohSettings,
                                                   server: tuple[CycleServerBus, Servos]) -> None:
    transport = moteus.PythonCan(interface="hopper_zenoh", channel="can0", zenoh_connect=router.connect[0],
                                 sender="bridge")
    ctl = {i: moteus.Controller(id=i, transport=transport) for i in sorted(IDS)}
    results = run_then_close(transport, first_cycle(transport, ctl))
    assert sorted(r.id for r in results) == [1, 2]
    assert all(r.values[Register.POSITION] == pytest.approx(0.25) for r in results)
    assert server[0].cycles == 0  # it all went over the inner bus


def test_a_missing_servo_times_out_and_the_next_cycle_works(router: ZenohSettings,
                                                            server: tuple[CycleServerBus, Servos]) -> None:
    device = ZenohCycleDevice(router, "can0")
    transport = moteus.Transport(device)
    ctl = {i: moteus.Controller(id=i, transport=transport) for i in sorted(IDS)}
    ghost = {9: moteus.Controller(id=9, transport=transport)}

    async def run() -> list[Any]:
        await first_cycle(transport, ctl)
        with pytest.raises(TimeoutError):  # servo 9 never answers: like any moteus transport, wait_for ends it
            await asyncio.wait_for(transport.cycle(commands({**ctl, **ghost})), 0.3)
        return list(await asyncio.wait_for(transport.cycle(commands(ctl)), TIMEOUT_S))

    results = run_then_close(transport, run())
    assert sorted(r.id for r in results) == [1, 2]


def test_bad_messages_are_dropped_and_counted_at_both_ends(router: ZenohSettings,
                                                           server: tuple[CycleServerBus, Servos],
                                                           wait_until: Callable[..., Any]) -> None:
    bus, _ = server
    device = ZenohCycleDevice(router, "can0")
    transport = moteus.Transport(device)
    ctl = {i: moteus.Controller(id=i, transport=transport) for i in sorted(IDS)}
    key = t.CAN_CYCLE.key(channel="can0")
    good = m.CanCycle(stamp_ns=0, seq=0, sender="evil", cycle=1, frames=())
    too_many = m.CanCycle(stamp_ns=0, seq=0, sender="evil", cycle=1,
                          frames=(m.CanFrameData(0x8001, b"\x50" * 8, True, True, True),) * 65)
    with open_session(router, "evil") as evil:
        async def run() -> list[Any]:
            await first_cycle(transport, ctl)
            for payload in (b"", b"\x81\xa4type\xa4Nope", m.encode(m.StopRequest(0, 0, "x")), m.encode(too_many)):
                evil.put(key, payload)
            evil.put(key, m.encode(good))  # well-formed and empty: no frames to answer, no harm
            wait_until(lambda: bus.dropped_bad == 4 and device.dropped_bad == 4, timeout=TIMEOUT_S,
                       what="4 drops at each end")
            return list(await asyncio.wait_for(transport.cycle(commands(ctl)), TIMEOUT_S))

        results = run_then_close(transport, run())
    assert sorted(r.id for r in results) == [1, 2]
    assert bus.dropped_bad == 4 and device.dropped_bad == 4
