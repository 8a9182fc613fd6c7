"""The bridge's moteus transports (services/motor_bridge/transport.py) and the simulated fdcanusb on a pty."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import moteus
import pytest
from moteus.protocol import Mode, Register
from pty_rig import PtyRig  # tests/ helper

from services.motor_bridge import transport as tr
from services.sim.fdcanusb_pty import FdcanusbPtyBus, format_rcv, parse_send
from shared.config import Servos, load_robot, resolve_robot_path
from shared.errors import HopperError
from shared.zenoh_config import ZenohSettings

ROBOT = load_robot(resolve_robot_path("sim_tuned"))
ZENOH = ZenohSettings.client(7447)


def servos(**kw: object) -> Servos:
    return dataclasses.replace(ROBOT.servos, **kw)  # type: ignore[arg-type]


def bridge_flags(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    tr.add_args(parser)
    return parser.parse_args(list(argv))


async def _cycle(transport: moteus.Transport, ids: tuple[int, ...], make: str = "make_stop") -> dict[int, dict]:
    cs = [moteus.Controller(id=i, transport=transport) for i in ids]
    frames = [c.make_query() if make == "make_query" else c.make_stop(query=True) for c in cs]
    results = await asyncio.wait_for(transport.cycle(frames), 2.0)
    return {r.id: r.values for r in results}


def _run(make: Callable[[], moteus.Transport], ids: tuple[int, ...]) -> dict[int, dict]:
    """Open the transport inside the event loop (as the bridge does: the fdcanusb reader needs the loop)."""
    async def go() -> dict[int, dict]:
        transport = make()
        try:
            return await _cycle(transport, ids)
        finally:
            transport.close()
    return asyncio.run(go())


# ------------------------------------------------------------------------------------------- selection
def test_robot_file_becomes_moteus_transport_flags() -> None:
    ns = tr.robot_file_args(servos(interface="fdcanusb", channel="/dev/ttyACM0"))
    assert ns.force_transport == "fdcanusb" and ns.fdcanusb == ["/dev/ttyACM0"]
    ns = tr.robot_file_args(servos(interface="fdcanusb", channel=""))
    assert ns.force_transport == "fdcanusb" and ns.fdcanusb is None  # moteus detects the device
    ns = tr.robot_file_args(servos(interface="socketcan", channel="can1"))
    assert ns.force_transport == "pythoncan" and ns.can_iface == "socketcan" and ns.can_chan == ["can1"]
    assert tr.robot_file_args(servos(interface="auto")).force_transport is None


def test_pi3hat_without_its_package_is_a_clear_error() -> None:
    pytest.importorskip("moteus")
    if "pi3hat" in [f.name for f in tr.transport_factory.get_transport_factories()]:
        pytest.skip("moteus-pi3hat is installed here")
    with pytest.raises(HopperError, match="moteus-pi3hat"):
        tr.make_transport(servos(interface="pi3hat", channel=""), ZENOH)


def test_unknown_python_can_interface_names_interface_and_channel() -> None:
    with pytest.raises(HopperError, match=r"'no_such_iface'.*'can7'"):
        tr.make_transport(servos(interface="no_such_iface", channel="can7"), ZENOH)


def test_missing_fdcanusb_device_is_a_clear_error(tmp_path: Path) -> None:
    async def go() -> None:
        tr.make_transport(servos(interface="fdcanusb", channel=str(tmp_path / "nothing")), ZENOH)
    with pytest.raises(HopperError, match=r"fdcanusb.*nothing"):
        asyncio.run(go())


def test_python_can_interface_from_the_robot_file_is_moteus_pythoncan() -> None:
    t = tr.make_transport(servos(interface="virtual", channel="rig-test"), ZENOH)
    try:
        assert isinstance(t, moteus.PythonCan)
    finally:
        t.close()


def test_flags_replace_the_robot_file(tmp_path: Path) -> None:
    assert not tr.flags_given(bridge_flags())
    flags = bridge_flags("--fdcanusb", str(tmp_path / "dev"))
    assert tr.flags_given(flags) and "fdcanusb" in tr.describe(ROBOT.servos, flags)
    with PtyRig(ROBOT, tmp_path / "dev"):
        # the robot file says hopper_zenoh (no router here): the flag alone decides
        values = _run(lambda: tr.make_transport(ROBOT.servos, ZENOH, flags),
                      (ROBOT.servos.hip.id, ROBOT.servos.knee.id))
    assert set(values) == {ROBOT.servos.hip.id, ROBOT.servos.knee.id}


# ------------------------------------------------------------------------------------------- the pty fdcanusb
def test_moteus_fdcanusb_runs_unmodified_against_simulated_servos(tmp_path: Path) -> None:
    link = tmp_path / "fdcanusb"
    hip, knee = ROBOT.servos.hip.id, ROBOT.servos.knee.id
    with PtyRig(ROBOT, link) as rig:
        assert os.path.realpath(link) == rig.bus.device and rig.bus.device.startswith("/dev/pts/")

        async def go() -> tuple[dict, dict, dict]:
            t = tr.make_transport(servos(interface="fdcanusb", channel=str(link)), ZENOH)
            try:
                first = await _cycle(t, (hip, knee))
                c = moteus.Controller(id=hip, transport=t)
                for _ in range(5):
                    await asyncio.wait_for(t.cycle([c.make_position(position=math.nan, kp_scale=0.0, kd_scale=0.0,
                                                                    feedforward_torque=0.0, watchdog_timeout=1.0,
                                                                    query=True),
                                                    moteus.Controller(id=knee, transport=t).make_stop(query=True)]),
                                           2.0)
                moving = await _cycle(t, (hip,), make="make_query")
                with rig.lock:
                    rig.core.inject_fault(knee, 33)
                faulted = await _cycle(t, (knee,), make="make_query")
                return first, moving, faulted
            finally:
                t.close()

        first, moving, faulted = asyncio.run(go())
        counts = dict(rig.bus.counts)
    assert first[hip][Register.MODE] == Mode.STOPPED and first[knee][Register.FAULT] == 0
    assert math.isfinite(first[hip][Register.POSITION]) and first[hip][Register.VOLTAGE] > 0
    assert moving[hip][Register.MODE] == Mode.POSITION
    assert faulted[knee][Register.MODE] == Mode.FAULT and faulted[knee][Register.FAULT] == 33
    # moteus treats a pty as a UART link: every line carried a checksum, all were valid
    assert counts["frames"] >= 10 and counts["errors"] == 0 and counts["replies"] == counts["frames"], counts


def test_pty_answers_bad_lines_with_err_and_keeps_serving(tmp_path: Path) -> None:
    bus = FdcanusbPtyBus(link=tmp_path / "dev")
    try:
        fd = os.open(bus.device, os.O_RDWR | os.O_NOCTTY)
        try:
            os.write(fd, b"hello\ncan send 8009 01000A *00\ncan send 8009 1100 BF\n")
            msgs = []
            deadline = time.monotonic() + 5.0
            while not msgs and time.monotonic() < deadline:
                m = bus.recv(0.1)
                if m is not None:
                    msgs.append(m)
            out = b""
            while out.count(b"\n") < 3 and time.monotonic() < deadline:
                out += os.read(fd, 4096)
        finally:
            os.close(fd)
    finally:
        bus.shutdown()
    lines = out.decode().splitlines()
    assert lines[0].startswith("ERR unknown command")
    assert lines[1].startswith("ERR checksum")
    assert lines[2] == "OK"
    assert len(msgs) == 1 and msgs[0].arbitration_id == 0x8009 and msgs[0].is_fd and msgs[0].bitrate_switch
    assert bus.counts["errors"] == 2 and not (tmp_path / "dev").exists()  # the link goes with the device


def test_rcv_line_round_trips_through_the_send_parser() -> None:
    msg = parse_send(b"can send 10901 2104000A BF")
    assert msg.arbitration_id == 0x10901 and msg.is_extended_id and bytes(msg.data) == bytes.fromhex("2104000A")
    line = format_rcv(msg, checksum=False)
    assert line == b"rcv 10901 2104000A E B F\n"
    padded = format_rcv(parse_send(b"can send 0109 " + b"21" * 9 + b" F"), checksum=False)
    assert padded.split()[2] == b"21" * 9 + b"50" * 3  # 9 bytes -> the next CAN-FD length, 12
