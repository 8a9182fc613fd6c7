"""Arming, the latched safe state and the divergence guard of the motor-bridge core (issue 16); no I/O.

The bridge moves the servos only once the operator armed it, and disarms itself (latches its safe state) on a
controller restart, a second controller, a safe state that flips, or a runaway the guard sees.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
from moteus.protocol import Mode, Register

from services.motor_bridge.core import STOP, AuxEncoderSource, BridgeCore, BridgeState, ServoReply
from shared import messages as m
from shared.config import RobotConfig, Safety, load_robot
from shared.kinematics import RigKinematics

MS = 1_000_000
TAU = 2 * math.pi


@pytest.fixture(scope="module")
def robot() -> RobotConfig:
    return load_robot()


def arm_request(session: str = "", disarm: bool = False) -> m.ArmRequest:
    return m.ArmRequest(stamp_ns=0, seq=0, operator="test", controller_session=session, reason="test",
                        disarm=disarm)


def target(ff: float = 0.0) -> m.JointTarget:
    return m.JointTarget(q_des_rad=0.0, qd_des_radps=0.0, kp_nm_per_rad=0.0, kd_nms_per_rad=0.0, tau_ff_nm=ff)


class Rig:
    """A core ticked at ``period_ns``; every joint state is answered by a fresh command (``answer``) from
    controller session ``session``; the measured motion is set per tick with :meth:`move`."""

    def __init__(self, robot: RobotConfig, period_ns: int = 2 * MS, safety: Safety | None = None) -> None:
        self.servos = robot.servos
        kin = RigKinematics.from_config(robot.geometry)
        self.core = BridgeCore(robot.servos, AuxEncoderSource(robot.servos.pitch_encoder, robot.servos.yaw_encoder),
                               period_ns, safety or robot.safety, kin)
        self.core.on_controller_alive(True)
        self.period_ns = period_ns
        self.radius_m = robot.geometry.parkour_radius_m
        self.k = 0
        self.session = "A"
        self.answer = True
        self.events: list[tuple[int, str, str]] = []
        self.hip_radps = self.knee_radps = self.boom_mps = 0.0
        self.yaw_rad = 0.0
        self.hip_rad, self.knee_rad = 1.43, -2.11  # a crouched leg (the thesis start pose)

    @property
    def t_s(self) -> float:
        return self.k * self.period_ns * 1e-9

    def move(self, hip_radps: float = 0.0, knee_radps: float = 0.0, boom_mps: float = 0.0) -> None:
        self.hip_radps, self.knee_radps, self.boom_mps = hip_radps, knee_radps, boom_mps

    def replies(self) -> dict[str, ServoReply]:
        hip_map, knee_map = self.core.maps["hip"], self.core.maps["knee"]
        yaw_rps = self.boom_mps / self.radius_m / TAU
        hip = {Register.MODE: int(Mode.POSITION), Register.FAULT: 0, Register.TORQUE: 0.0,
               Register.POSITION: (hip_map.sign * hip_map.gear_ratio * self.hip_rad) / TAU,
               Register.VELOCITY: hip_map.sign * hip_map.gear_ratio * self.hip_radps / TAU,
               Register.ENCODER_1_POSITION: 0.0, Register.ENCODER_1_VELOCITY: 0.0,
               Register.ENCODER_2_POSITION: self.yaw_rad / TAU, Register.ENCODER_2_VELOCITY: yaw_rps}
        knee = {Register.MODE: int(Mode.POSITION), Register.FAULT: 0, Register.TORQUE: 0.0,
                Register.POSITION: (knee_map.sign * knee_map.gear_ratio * self.knee_rad) / TAU,
                Register.VELOCITY: knee_map.sign * knee_map.gear_ratio * self.knee_radps / TAU}
        return {"hip": ServoReply.from_values(hip), "knee": ServoReply.from_values(knee)}

    def tick(self, ff: float = 1.0) -> dict:
        now = self.k * self.period_ns
        commands, events = self.core.step(now)
        state, more = self.core.on_replies(self.replies(), now)
        self.events += [(self.k, e.kind, e.reason) for e in events + more]
        self.yaw_rad += self.boom_mps / self.radius_m * self.period_ns * 1e-9
        self.k += 1
        if self.answer and state is not None:
            self.core.on_command(m.JointCommand(stamp_ns=now, seq=state.seq, hip=target(ff), knee=target(),
                                                state="staging", jump=0, source_seq=state.seq, session=self.session))
        return commands

    def ticks(self, n: int) -> list[BridgeState]:
        out = []
        for _ in range(n):
            self.tick()
            out.append(self.core.state)
        return out

    def kinds(self) -> list[str]:
        return [e[1] for e in self.events]


# ------------------------------------------------------------------------------------------- arming
def test_starts_disarmed_and_moves_only_once_armed(robot: RobotConfig) -> None:
    rig = Rig(robot)
    for _ in range(50):  # fresh commands from a live controller: not enough
        assert rig.tick() == {"hip": STOP, "knee": STOP}
    assert rig.core.state is BridgeState.IDLE and rig.core.info()["armed"] == 0.0
    ev = rig.core.on_arm(arm_request())
    assert ev.kind == "armed" and "session 'A'" in ev.reason  # bound to the session that commands now
    rig.tick()
    out = rig.tick()
    assert rig.core.state is BridgeState.ACTIVE and out["hip"].torque_nm == pytest.approx(1.0)
    assert rig.core.info()["armed"] == 1.0 and rig.core.counters.arms == 1


def test_a_second_controller_session_latches_until_rearmed(robot: RobotConfig) -> None:
    rig = Rig(robot)
    rig.core.on_arm(arm_request("A"))
    assert set(rig.ticks(10)[1:]) == {BridgeState.ACTIVE}
    rig.session = "B"  # a restarted controller (or a foreign one) that answers every state
    states = rig.ticks(100)
    assert BridgeState.ACTIVE not in states[1:] and rig.core.state is BridgeState.SAFE
    assert rig.core.counters.foreign_session == 1 and not rig.core.armed  # counted while armed
    latched = [e for e in rig.events if e[1] == "latched"]
    assert len(latched) == 1 and "session 'B'" in latched[0][2]
    rig.session = "A"  # the old session coming back does not move it either: the arm was dropped
    assert BridgeState.ACTIVE not in rig.ticks(50)
    assert rig.core.on_arm(arm_request("B")).kind == "armed"
    rig.session = "B"
    assert rig.ticks(3)[-1] is BridgeState.ACTIVE and rig.kinds()[-1] == "recovered"


def test_controller_restart_latches_until_rearmed(robot: RobotConfig) -> None:
    rig = Rig(robot)
    rig.core.on_arm(arm_request())
    rig.ticks(10)
    rig.core.on_controller_alive(False)  # killed: its liveliness token goes
    rig.tick()
    assert rig.core.state is BridgeState.SAFE and rig.kinds()[-2:] == ["latched", "safe_state"]
    rig.core.on_controller_alive(True)  # restarted, same session even: still needs an arm
    assert set(rig.ticks(100)) == {BridgeState.SAFE}
    rig.core.on_arm(arm_request())
    assert rig.ticks(3)[-1] is BridgeState.ACTIVE


def test_a_flapping_safe_state_latches_after_max_entries_in_the_window(robot: RobotConfig) -> None:
    safety = dataclasses.replace(robot.safety, max_safe_entries=3, safe_entry_window_s=1.0)
    rig = Rig(robot, safety=safety)
    rig.core.on_arm(arm_request())

    def flap() -> None:  # the controller misses its staleness once, then answers again
        rig.answer = False
        while rig.core.state is not BridgeState.SAFE:
            rig.tick()
        rig.answer = True
        rig.ticks(3)

    rig.ticks(5)
    for _ in range(2):
        flap()
        assert rig.core.state is BridgeState.ACTIVE and rig.core.armed
    flap()  # the third entry within 1 s
    assert rig.core.state is BridgeState.SAFE and not rig.core.armed
    assert "3 safe-state entries within 1 s" in rig.core.latch_reason
    assert set(rig.ticks(100)) == {BridgeState.SAFE}


def test_safe_entries_spread_beyond_the_window_do_not_latch(robot: RobotConfig) -> None:
    safety = dataclasses.replace(robot.safety, max_safe_entries=2, safe_entry_window_s=0.1)
    rig = Rig(robot, safety=safety)
    rig.core.on_arm(arm_request())
    for _ in range(5):
        rig.ticks(60)  # 120 ms active between two entries: each window holds one
        rig.answer = False
        while rig.core.state is not BridgeState.SAFE:
            rig.tick()
        rig.answer = True
    rig.ticks(3)
    assert rig.core.armed and rig.core.state is BridgeState.ACTIVE and rig.core.counters.safe_entries == 5


def test_a_faulted_bridge_refuses_an_arm_and_a_disarm_latches(robot: RobotConfig) -> None:
    rig = Rig(robot)
    rig.core.on_arm(arm_request())
    rig.ticks(5)
    ev = rig.core.on_arm(arm_request(disarm=True))
    assert ev.kind == "latched" and "disarmed by test" in ev.reason
    assert rig.ticks(5)[-1] is BridgeState.SAFE
    rig.core.state = BridgeState.FAULTED  # as after a servo fault (tests/test_bridge_core.py)
    ev = rig.core.on_arm(arm_request())
    assert ev.kind == "arm_refused" and not rig.core.armed and rig.core.counters.arm_refusals == 1


# ------------------------------------------------------------------------------------------- divergence guard
def test_guard_catches_the_realtime_runaway_within_half_a_second(robot: RobotConfig) -> None:
    """Issue 16's realtime run: the leg flailed in STAGING (the controller answering every state) and the boom ran
    backwards 70 m in 60 s.  A synthetic one at the realtime rate: the boom speeds up backwards to the run's mean
    1.17 m/s within 0.3 s while the joints swing +-15 rad/s at 6 Hz.  Caught within 0.5 s, then SAFE and latched."""
    period = round(1e9 / robot.control.rate_hz)
    rig = Rig(robot, period_ns=period)
    rig.core.on_arm(arm_request())
    rig.ticks(20)
    assert rig.core.state is BridgeState.ACTIVE
    t0 = rig.t_s
    while rig.t_s - t0 < 3.0:
        t = rig.t_s - t0
        swing = 15.0 * math.sin(TAU * 6.0 * t)
        rig.move(hip_radps=swing, knee_radps=-swing, boom_mps=-1.17 * min(1.0, t / 0.3))
        rig.tick()
        if not rig.core.armed:
            break
    trip = rig.t_s - t0
    assert not rig.core.armed and trip <= 0.5, f"guard tripped after {trip:.3f} s"
    assert "divergence guard: boom running backwards" in rig.core.latch_reason
    assert rig.core.counters.guard_trips == 1
    out = rig.tick()  # the next tick is the safe state: damping against the measured joint speed
    assert rig.core.state is BridgeState.SAFE and abs(out["hip"].torque_nm) <= robot.servos.damping_kd * 15.0 + 1e-9
    assert set(rig.ticks(300)) == {BridgeState.SAFE}  # and it stays there while the commands keep coming


def test_guard_lets_a_normal_jump_through(robot: RobotConfig) -> None:
    """The speeds of a normal run (over 0.1 s the thesis runs and the sim stay well within the limits, see
    shared/config.py Safety): short peaks over the limits do not trip it; sustained ones do."""
    safety = robot.safety
    rig = Rig(robot)
    rig.core.on_arm(arm_request())
    persist_ticks = round(safety.guard_persist_s * 1e9 / rig.period_ns)
    for _ in range(20):  # launches, flights and landings: knee spikes, forward flight, a slide back on landing
        rig.move(knee_radps=1.2 * safety.max_joint_speed_radps)
        rig.ticks(persist_ticks // 2)
        rig.move(boom_mps=0.9)
        rig.ticks(3 * persist_ticks)
        rig.move(boom_mps=-1.5 * safety.max_reverse_speed_mps)
        rig.ticks(persist_ticks // 2)
        rig.move()
        rig.ticks(persist_ticks)
    assert rig.core.armed and rig.core.counters.guard_trips == 0
    for case in ({"knee_radps": -1.1 * safety.max_joint_speed_radps},
                 {"boom_mps": 1.1 * safety.max_boom_speed_mps}):
        rig.core.on_arm(arm_request())
        rig.move(**case)
        rig.ticks(persist_ticks + 2)
        assert not rig.core.armed, case
        rig.move()


def test_guard_trips_on_a_foot_far_from_every_plan(robot: RobotConfig) -> None:
    rig = Rig(robot)
    rig.core.on_arm(arm_request())
    rig.ticks(100)  # no plan yet: nothing to compare with
    assert rig.core.armed
    jump = m.PlanJump(t_s=0.5, v_mps=2.0, theta_deg=70.0, x_takeoff_m=0.0, z_takeoff_m=0.0, x_land_m=1.4,
                      z_land_m=0.0, surface=0, surface_height_m=0.0, staging_theta_deg=110.0)
    rig.core.on_plan(m.Plan(stamp_ns=0, seq=0, plan_id=1, course_name="c", status="optimal", objective_s=0.5,
                            bound_s=0.5, gap=0.0, solve_time_s=0.0, start_x_m=0.0, start_z_m=0.0, first_jump=0,
                            jumps=(jump,), message=""))
    rig.ticks(100)
    foot0 = rig.core.guard.foot_x_m
    assert rig.core.armed and -0.5 < foot0 < 1.9
    # slid back slowly (under the speed limits) to 0.3 m behind the plan: within the margin
    rig.yaw_rad = (-0.3 - foot0) / rig.radius_m
    rig.ticks(100)
    assert rig.core.armed
    rig.yaw_rad = (-robot.safety.plan_margin_m - 0.3 - foot0) / rig.radius_m  # 0.8 m behind every plan
    rig.ticks(round(robot.safety.guard_persist_s * 1e9 / rig.period_ns) + 2)
    assert not rig.core.armed and "outside every plan" in rig.core.latch_reason


def test_a_command_flood_from_a_foreign_session_latches_and_never_reaches_the_servos(robot: RobotConfig) -> None:
    """Issue 16's intruder put JointCommands with the source_seq copied from the joint state it read.  Now its
    first command latches the safe state; 10,000 more between two ticks change nothing."""
    rig = Rig(robot)
    rig.core.on_arm(arm_request())
    rig.ticks(10)
    seq = rig.core.command_source_seq
    forged = m.JointCommand(stamp_ns=0, seq=0, hip=target(2.0), knee=target(2.0), state="x", jump=0,
                            source_seq=seq, session="intruder")
    assert not rig.core.on_command(forged)
    for _ in range(10_000):
        rig.core.on_command(forged)
    assert not rig.core.armed and "intruder" in rig.core.latch_reason and rig.core.counters.latches == 1
    out = rig.tick()
    assert rig.core.state is BridgeState.SAFE and out["hip"].torque_nm == 0.0  # damping of a leg at rest
    assert set(rig.ticks(100)) == {BridgeState.SAFE}
    rig.core.on_arm(arm_request("A"))  # the operator re-arms for the real controller's session
    assert rig.ticks(3)[-1] is BridgeState.ACTIVE
    assert not rig.core.on_command(forged) and not rig.core.armed  # and the intruder latches it again
