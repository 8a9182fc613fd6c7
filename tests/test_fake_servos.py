"""The bridge core through the servo-transport protocol against in-process fake servos (no bus, no router): a
normal cycle, and the injected faults (a fault code, a servo that stops answering, a late answer, the watchdog)."""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import Awaitable
from typing import Any

import pytest
from moteus.protocol import Mode

from services.motor_bridge.core import SERVO_NAMES, STOP, AuxEncoderSource, BridgeCore, BridgeState, Event
from services.motor_bridge.fake_servos import FakeServos
from services.motor_bridge.servo_transport import ServoTransport, tick
from shared import messages as m
from shared.config import Servos, load_robot
from shared.joint_units import JointUnits
from tests.test_bridge_core import PERIOD, command, target

BOUND_S = 0.05  # wall-time bound of one cycle (the shell's servos.call_timeout_s)


def bound(aw: Awaitable[Any]) -> Awaitable[Any]:
    return asyncio.wait_for(aw, BOUND_S)


@pytest.fixture(scope="module")
def servos() -> Servos:
    return load_robot().servos


class Bench:
    """An armed core with a live controller, ticking through :class:`FakeServos` as the shell does."""

    def __init__(self, servos: Servos, **cfg: object) -> None:
        self.cfg = dataclasses.replace(servos, **cfg)
        encoders = AuxEncoderSource(servos.pitch_encoder, servos.yaw_encoder)
        self.core = BridgeCore(self.cfg, encoders, PERIOD)
        self.fake = FakeServos(self.cfg, PERIOD * 1e-9, encoders)
        self.link: ServoTransport = self.fake  # the shell sees only the protocol
        assert self.core.on_arm(m.ArmRequest(stamp_ns=0, seq=0, operator="test", controller_session="",
                                             reason="test")).kind == "armed"
        self.core.on_controller_alive(True)
        self.k = 0
        self.states: list[m.JointState | None] = []
        self.events: list[Event] = []

    async def run(self, ticks: int, answer: bool = True, hip_ff: float = 1.0, knee_ff: float = -0.5) -> None:
        """``ticks`` ticks; each published state answered by the controller's command (feedforward torques)."""
        for _ in range(ticks):
            state, events = await tick(self.core, self.link, bound, self.k * PERIOD)
            self.k += 1
            self.states.append(state)
            self.events += events
            if answer and state is not None:
                assert self.core.on_command(command(state.seq, hip=target(ff=hip_ff), knee=target(ff=knee_ff)))

    def joint_torque(self, name: str, k: int = -1) -> float:
        """The joint-side torque the bridge sent servo ``name`` in cycle ``k``."""
        return JointUnits.from_config(getattr(self.cfg, name)).joint_torque(self.fake.sent[k][name].torque_nm)

    def damping(self, name: str, state: m.JointState) -> float:
        return -self.cfg.damping_kd * getattr(state, f"{name}_vel_radps")


def test_a_normal_cycle_round_trips_commands_to_replies(servos: Servos) -> None:
    b = Bench(servos)

    async def body() -> None:
        await b.run(20)
    asyncio.run(body())
    assert b.core.state is BridgeState.ACTIVE and not b.events
    assert all(s is not None for s in b.states) and b.fake.info()["cycles"] == 20
    assert [s.seq for s in b.states if s] == list(range(20))
    last = b.states[-1]
    assert last is not None
    assert b.joint_torque("hip") == pytest.approx(1.0) and b.joint_torque("knee") == pytest.approx(-0.5)
    # the fake's torque echoes the command: the joint state reads back the commanded joint torques ...
    assert (last.hip_tau_nm, last.knee_tau_nm) == (pytest.approx(1.0), pytest.approx(-0.5))
    assert (last.hip_mode, last.knee_mode, last.hip_fault, last.knee_fault) == (int(Mode.POSITION),) * 2 + (0, 0)
    # ... and the joints accelerate along their torque: the positions integrate growing velocities
    hip_q = [s.hip_pos_rad for s in b.states if s]
    assert last.hip_vel_radps > 0 > last.knee_vel_radps and hip_q[-1] > hip_q[5] > hip_q[1]


def test_startup_waits_for_stopped_without_fault(servos: Servos) -> None:
    b = Bench(servos)
    stop_all = dict.fromkeys(SERVO_NAMES, STOP)

    async def body() -> list[str]:
        out = []
        b.fake.inject_fault("knee", 33, sticky=True)
        replies = await b.link.cycle(stop_all, bound)
        assert replies is not None
        out.append(b.core.on_startup_replies(replies))
        b.fake.servo["knee"].sticky_fault = False  # the fault's cause gone: the next stop clears it
        replies = await b.link.cycle(stop_all, bound)
        assert replies is not None
        out.append(b.core.on_startup_replies(replies))
        return out
    assert asyncio.run(body()) == [f"knee mode {int(Mode.FAULT)} fault 33", ""]


def test_a_fault_on_one_servo_latches_faulted_with_damping(servos: Servos) -> None:
    b = Bench(servos)

    async def body() -> None:
        await b.run(10)
        b.fake.inject_fault("knee", 33)
        await b.run(10)
    asyncio.run(body())
    assert b.core.state is BridgeState.FAULTED and b.core.counters.faults == 1
    assert [e.kind for e in b.events][:1] == ["fault"]
    assert f"knee (id {servos.knee.id})" in b.events[0].reason and "fault 33" in b.events[0].reason
    assert b.core.on_arm(m.ArmRequest(stamp_ns=0, seq=1, operator="test", controller_session="",
                                      reason="test")).kind == "arm_refused"
    # fresh commands kept coming; the hip got damping on its measured velocity, never the commanded 1 Nm again
    for k in range(11, 20):
        state = b.states[k - 1]
        assert state is not None
        assert b.joint_torque("hip", k) == pytest.approx(b.damping("hip", state))
        assert b.joint_torque("hip", k) != pytest.approx(1.0)


@pytest.mark.parametrize("fault", ["silent", "late"])
def test_a_servo_that_does_not_answer_leads_to_the_safe_state(servos: Servos, fault: str) -> None:
    b = Bench(servos)

    async def body() -> None:
        await b.run(10)
        if fault == "silent":
            b.fake.silence("hip")
        else:
            b.fake.late_s = 20 * BOUND_S  # the cycle's bound gives up long before
        await b.run(5)
        b.fake.silence("hip", False)
        b.fake.late_s = 0.0
        await b.run(5)
    asyncio.run(body())
    assert b.states[10:15] == [None] * 5 and b.core.counters.no_reply == 5
    assert b.events[0] == Event("safe_state", "no complete reply from both servos")
    last_seen = b.states[9]
    assert last_seen is not None
    for k in range(11, 16):  # safe: damping on the last measured velocity, not the last command repeated
        assert b.joint_torque("hip", k) == pytest.approx(b.damping("hip", last_seen))
        assert b.joint_torque("knee", k) == pytest.approx(b.damping("knee", last_seen))
        assert b.joint_torque("hip", k) != pytest.approx(1.0)
    # answers again: the first state is published, the command answering it brings the bridge back
    assert b.core.state is BridgeState.ACTIVE and [e.kind for e in b.events] == ["safe_state", "recovered"]
    assert b.joint_torque("hip") == pytest.approx(1.0)


def test_the_servo_watchdog_times_out_a_stalled_bridge(servos: Servos) -> None:
    b = Bench(servos)

    async def body() -> None:
        await b.run(5)
        b.fake.advance(2 * servos.watchdog_timeout_s)  # no cycle for two watchdog periods
        await b.run(5)
    asyncio.run(body())
    assert b.fake.servo["hip"].mode == b.fake.servo["knee"].mode == int(Mode.TIMEOUT)
    assert b.core.state is BridgeState.FAULTED
    assert b.events[0].kind == "fault" and b.events[0].reason.count("watchdog timeout") == 2
    state = b.states[-1]
    assert state is not None and state.hip_tau_nm == 0.0  # TIMEOUT ignores the position commands that follow

    async def stop() -> None:
        await b.link.cycle(dict.fromkeys(SERVO_NAMES, STOP), bound)
    asyncio.run(stop())
    assert b.fake.servo["hip"].mode == int(Mode.STOPPED)  # a stop clears the timeout, as on moteus


def test_the_fake_rejects_a_bad_period(servos: Servos) -> None:
    with pytest.raises(ValueError, match="period_s 0"):
        FakeServos(servos, 0.0)
