"""Motor-bridge core: units, reply parsing, encoder sources, limits and the safety state machine (no I/O)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import pytest
from moteus.protocol import Mode, Register

from services.motor_bridge.core import (
    SERVO_NAMES,
    STOP,
    AuxEncoderSource,
    BoomReading,
    BridgeCore,
    BridgeState,
    NoEncoderSource,
    ServoCommand,
    ServoReply,
    make_encoder_source,
)
from shared import messages as m
from shared.config import Servos, load_robot
from shared.errors import ConfigError
from shared.joint_units import JointUnits

MS = 1_000_000
PERIOD = 2 * MS  # 500 Hz, the sim rate


@pytest.fixture(scope="module")
def servos() -> Servos:
    return load_robot().servos


def reply(pos_rev: float = 0.0, vel_rps: float = 0.0, torque: float = 0.0, mode: int = int(Mode.POSITION),
          fault: int = 0, **extra: float) -> ServoReply:
    values: dict[int, float] = {Register.MODE: mode, Register.POSITION: pos_rev, Register.VELOCITY: vel_rps,
                                Register.TORQUE: torque, Register.FAULT: fault}
    values.update({int(Register[k]): v for k, v in extra.items()})
    return ServoReply.from_values(values)


def target(q: float = 0.0, qd: float = 0.0, kp: float = 0.0, kd: float = 0.0, ff: float = 0.0) -> m.JointTarget:
    return m.JointTarget(q_des_rad=q, qd_des_radps=qd, kp_nm_per_rad=kp, kd_nms_per_rad=kd, tau_ff_nm=ff)


def command(source_seq: int, hip: m.JointTarget | None = None, knee: m.JointTarget | None = None) -> m.JointCommand:
    return m.JointCommand(stamp_ns=0, seq=source_seq, hip=hip or target(), knee=knee or target(), state="staging",
                          jump=0, source_seq=source_seq)


class Rig:
    """A core driven tick by tick in lockstep units: tick k at k * PERIOD."""

    def __init__(self, servos: Servos, armed: bool = True, **cfg: object) -> None:
        self.core = BridgeCore(dataclasses.replace(servos, **cfg), AuxEncoderSource(servos.pitch_encoder,
                                                                                    servos.yaw_encoder), PERIOD)
        if armed:  # the operator's arm (issue 16); tests/test_safety_core.py covers arming itself
            assert self.core.on_arm(m.ArmRequest(stamp_ns=0, seq=0, operator="test", controller_session="",
                                                 reason="test")).kind == "armed"
        self.k = 0
        self.hip = reply()
        self.knee = reply()
        self.events: list[tuple[int, str, str]] = []

    def tick(self, cmd_for_last: bool = False, **cmd_targets: m.JointTarget) -> dict:
        """step + replies; optionally answer the state just produced with a command (for the next tick)."""
        now = self.k * PERIOD
        commands, events = self.core.step(now)
        state, more = self.core.on_replies({"hip": self.hip, "knee": self.knee}, now)
        self.events += [(self.k, e.kind, e.reason) for e in events + more]
        self.k += 1
        if cmd_for_last and state is not None:
            assert self.core.on_command(command(state.seq, **cmd_targets))
        return commands


# ------------------------------------------------------------------------------------------- units and parsing
def test_joint_map_converts_gear_sign_and_offset() -> None:
    jm = JointUnits(gear_ratio=2.0, sign=-1, zero_offset_rad=0.3)
    q = 0.7
    rev = (-1 * 2.0 * q + 0.3) / (2 * math.pi)  # the documented servo-side position
    assert jm.joint_rad(rev) == pytest.approx(q)
    assert jm.joint_radps(1.0) == pytest.approx(-math.pi)  # 1 rev/s at the servo = pi rad/s at the joint
    assert jm.joint_torque(1.5) == pytest.approx(-3.0)
    assert jm.servo_torque(jm.joint_torque(1.5)) == pytest.approx(1.5)


def test_reply_parsing_tolerates_missing_registers() -> None:
    r = ServoReply.from_values({Register.MODE: 10, Register.POSITION: 0.25})
    assert (r.mode, r.fault, r.position_rev) == (10, -1, 0.25)
    assert math.isnan(r.velocity_rps) and not r.complete
    assert reply().complete
    assert not ServoReply.from_values({Register.MODE: math.nan, Register.POSITION: 0, Register.VELOCITY: 0,
                                       Register.TORQUE: 0}).complete


# ------------------------------------------------------------------------------------------- encoders
def test_aux_encoders_query_and_convert(servos: Servos) -> None:
    pitch = dataclasses.replace(servos.pitch_encoder, servo="knee", aux=2, sign=-1, zero_offset_rad=0.1)
    yaw = dataclasses.replace(servos.yaw_encoder, servo="hip", aux=1)
    src = AuxEncoderSource(pitch, yaw)
    assert set(src.query_registers("knee")) == {Register.ENCODER_2_POSITION, Register.ENCODER_2_VELOCITY}
    assert set(src.query_registers("hip")) == {Register.ENCODER_1_POSITION, Register.ENCODER_1_VELOCITY}
    boom = src.read({"hip": reply(ENCODER_1_POSITION=0.5, ENCODER_1_VELOCITY=0.25),
                     "knee": reply(ENCODER_2_POSITION=0.125, ENCODER_2_VELOCITY=-1.0)})
    assert boom.pitch_rad == pytest.approx(-(2 * math.pi * 0.125 - 0.1))
    assert boom.pitch_vel_radps == pytest.approx(2 * math.pi)
    assert boom.yaw_rad == pytest.approx(math.pi)
    assert boom.yaw_vel_radps == pytest.approx(math.pi / 2)
    assert math.isnan(src.read({"hip": reply(), "knee": reply()}).pitch_rad)  # registers absent -> NaN


class FixedBoom(NoEncoderSource):
    """A plug-in source for a rig whose boom encoders are read elsewhere (here: constant angles)."""

    def __init__(self, servos: Servos) -> None:
        self.servos = servos

    def read(self, replies: Mapping[str, ServoReply]) -> BoomReading:
        return BoomReading(0.1, 0.2, 0.0, 0.0)


def test_encoder_source_specs(servos: Servos) -> None:
    assert isinstance(make_encoder_source("aux", servos), AuxEncoderSource)
    assert isinstance(make_encoder_source("none", servos), NoEncoderSource)
    plugged = make_encoder_source(f"{__name__}:FixedBoom", servos)
    assert isinstance(plugged, FixedBoom) and plugged.servos is servos
    core = BridgeCore(servos, plugged, PERIOD)
    state, _ = core.on_replies({"hip": reply(), "knee": reply()}, 0)
    assert state is not None and (state.pitch_pos_rad, state.yaw_pos_rad) == (0.1, 0.2)
    for bad in ("magic", "nosuchmodule:thing", "services.motor_bridge.core:nothing_here",
                "services.motor_bridge.core:NoEncoderSource"):  # the last one takes no servos argument
        with pytest.raises(ConfigError):
            make_encoder_source(bad, servos)


# ------------------------------------------------------------------------------------------- commands
def test_idle_until_a_fresh_command_from_a_live_controller(servos: Servos) -> None:
    rig = Rig(servos)
    assert rig.tick() == {"hip": STOP, "knee": STOP}
    assert not rig.core.on_command(command(source_seq=99))  # answers no published state
    assert rig.core.counters.unmatched == 1
    rig.core.on_command(command(source_seq=0, hip=target(ff=1.0)))
    assert rig.tick()["hip"] is STOP  # controller not alive yet
    rig.core.on_controller_alive(True)
    out = rig.tick()
    assert rig.core.state is BridgeState.ACTIVE and not out["hip"].stop


def test_pd_torque_goes_out_as_servo_side_torque(servos: Servos) -> None:
    rig = Rig(servos)
    rig.core.on_controller_alive(True)
    knee_map = JointUnits.from_config(servos.knee)
    # measured: hip at 0.1 rad moving 0.5 rad/s; knee at -2.0 rad
    rig.hip = reply(pos_rev=0.1 / (2 * math.pi), vel_rps=0.5 / (2 * math.pi))
    rig.knee = reply(pos_rev=-2.0 * knee_map.gear_ratio / (2 * math.pi))
    rig.tick(cmd_for_last=True, hip=target(q=0.3, qd=0.0, kp=11.0, kd=0.3, ff=0.25),
             knee=target(q=-2.1, kp=9.0, kd=0.5, ff=-0.5))
    out = rig.tick()
    hip_joint = 11.0 * (0.3 - 0.1) + 0.3 * (0.0 - 0.5) + 0.25
    knee_joint = 9.0 * (-2.1 + 2.0) - 0.5
    assert out["hip"].torque_nm == pytest.approx(hip_joint / servos.hip.gear_ratio * servos.hip.sign)
    assert out["knee"].torque_nm == pytest.approx(knee_joint / servos.knee.gear_ratio * servos.knee.sign)
    assert out["knee"].max_torque_nm == pytest.approx(servos.torque_limit_nm / servos.knee.gear_ratio)
    assert rig.core.counters.torque_clamps == 0


def test_torque_and_position_limits_are_clamped_and_counted(servos: Servos) -> None:
    rig = Rig(servos)
    rig.core.on_controller_alive(True)
    hi = servos.position_limits_rad[1]
    rig.tick(cmd_for_last=True, hip=target(ff=3 * servos.torque_limit_nm), knee=target(q=hi + 5.0, kp=1.0))
    out = rig.tick(cmd_for_last=True, hip=target(ff=3 * servos.torque_limit_nm), knee=target(q=hi + 5.0, kp=1.0))
    assert out["hip"].torque_nm == pytest.approx(servos.torque_limit_nm / servos.hip.gear_ratio)
    assert out["knee"].torque_nm == pytest.approx(1.0 * hi / servos.knee.gear_ratio)  # q_des clamped to hi
    rig.tick()
    c = rig.core.counters
    assert (c.torque_clamps, c.position_clamps) == (2, 2)
    assert [e[1] for e in rig.events] == ["clamp"]  # one event per clamped episode, not per tick
    assert rig.core.on_command(command(2, hip=target(kp=-1.0))) is False and c.rejected == 1


def test_overflowing_commands_never_reach_the_servos(servos: Servos) -> None:
    rig = Rig(servos)
    rig.core.on_controller_alive(True)
    rig.hip = reply(vel_rps=1.0)
    huge = target(q=2.0, qd=-1.0, kp=1e308, kd=1e308)  # kp term +inf, kd term -inf: NaN
    rig.tick(cmd_for_last=True, hip=huge, knee=target(q=1.0, kp=1e308))
    out = rig.tick()
    assert out["hip"].torque_nm == 0.0
    assert out["knee"].torque_nm == pytest.approx(servos.torque_limit_nm / servos.knee.gear_ratio)
    assert all(math.isfinite(c.torque_nm) for c in out.values()) and rig.core.counters.torque_clamps == 2


# ------------------------------------------------------------------------------------------- safety
def run_until_safe(rig: Rig, ticks: int = 30) -> int:
    for _ in range(ticks):
        rig.tick()
        if rig.core.state is not BridgeState.ACTIVE:
            return rig.k - 1
    raise AssertionError("never left ACTIVE")


def _servo_law(cmd: ServoCommand, kp_per_rev: float, kd_per_rev: float, pos_rev: float, vel_rps: float) -> float:
    """moteus position mode at the instant of the command (services/sim/servos.py implements the same law)."""
    target_rev = cmd.position_rev if math.isfinite(cmd.position_rev) else pos_rev  # NaN: hold where it is
    return (kp_per_rev * cmd.kp_scale * (target_rev - pos_rev) + kd_per_rev * cmd.kd_scale
            * (cmd.velocity_rps - vel_rps) + cmd.torque_nm)


def test_pd_in_servo_sends_targets_and_scales_that_give_the_joint_pd(servos: Servos) -> None:
    """servos.pd_in = "servo": the same joint PD, evaluated by the servo's own loop on its own measurement, gives
    the torque the bridge would have computed (servo side), for a geared and a direct joint."""
    rig = Rig(servos, pd_in="servo")
    rig.core.on_controller_alive(True)
    hip_t, knee_t = target(q=0.3, qd=0.2, kp=20.0, kd=0.3, ff=0.25), target(q=-2.1, kp=9.0, kd=0.5, ff=-0.5)
    rig.tick(cmd_for_last=True, hip=hip_t, knee=knee_t)
    out = rig.tick()
    for name, t_, (q, qd) in (("hip", hip_t, (0.1, 0.5)), ("knee", knee_t, (-2.0, -1.0))):
        jm, cmd = JointUnits.from_config(getattr(servos, name)), out[name]
        assert not cmd.stop and math.isfinite(cmd.position_rev)
        assert cmd.position_rev == pytest.approx(jm.servo_rev(t_.q_des_rad))
        servo_nm = _servo_law(cmd, servos.pid_kp_nm_per_rev, servos.pid_kd_nms_per_rev, jm.servo_rev(q),
                              jm.servo_rps(qd))
        joint_nm = t_.kp_nm_per_rad * (t_.q_des_rad - q) + t_.kd_nms_per_rad * (t_.qd_des_radps - qd) + t_.tau_ff_nm
        assert jm.joint_torque(servo_nm) == pytest.approx(joint_nm)
        assert cmd.max_torque_nm == pytest.approx(servos.torque_limit_nm / jm.gear_ratio)


def test_pd_in_servo_safe_state_damps_in_the_servo(servos: Servos) -> None:
    rig = Rig(servos, pd_in="servo")
    rig.core.on_controller_alive(True)
    rig.tick(cmd_for_last=True, hip=target(ff=2.0))
    run_until_safe(rig)
    out = rig.tick()
    for name in SERVO_NAMES:
        jm, cmd = JointUnits.from_config(getattr(servos, name)), out[name]
        assert cmd.kp_scale == 0.0 and cmd.torque_nm == 0.0 and cmd.velocity_rps == 0.0
        servo_nm = _servo_law(cmd, servos.pid_kp_nm_per_rev, servos.pid_kd_nms_per_rev, 0.0, jm.servo_rps(1.5))
        assert jm.joint_torque(servo_nm) == pytest.approx(-servos.damping_kd * 1.5)


def test_stale_command_enters_damping_within_the_staleness(servos: Servos) -> None:
    rig = Rig(servos)
    rig.core.on_controller_alive(True)
    rig.hip = reply(vel_rps=1.0)
    rig.tick(cmd_for_last=True, hip=target(ff=2.0))  # answers state 0 (t = 0); the controller then goes quiet
    safe_tick = run_until_safe(rig)
    assert safe_tick * PERIOD == round(servos.command_staleness_s * 1e9)  # exactly 20 ms after the state it answered
    assert rig.events[-1][1] == "safe_state" and "stale" in rig.events[-1][2]
    out = rig.tick()
    hip_joint_vel = 2 * math.pi * 1.0 / servos.hip.gear_ratio * servos.hip.sign
    assert out["hip"].torque_nm == pytest.approx(-servos.damping_kd * hip_joint_vel / servos.hip.gear_ratio
                                                 * servos.hip.sign)
    assert out["knee"].torque_nm == 0.0


def test_dead_controller_enters_safe_at_once_and_stop_mode_stops(servos: Servos) -> None:
    rig = Rig(servos, safe_mode="stop")
    rig.core.on_controller_alive(True)
    for _ in range(3):
        rig.tick(cmd_for_last=True, hip=target(ff=1.0))
    rig.core.on_controller_alive(False)
    assert rig.tick() == {"hip": STOP, "knee": STOP}
    assert rig.events[-1][1:] == ("safe_state", "controller liveliness token gone")


def test_recovery_needs_a_command_newer_than_the_safe_entry(servos: Servos) -> None:
    rig = Rig(servos)
    rig.core.on_controller_alive(True)
    rig.tick(cmd_for_last=True)
    run_until_safe(rig)
    safe_entry_seq = rig.k - 1
    assert rig.core.on_command(command(safe_entry_seq - 3, hip=target(ff=5.0)))  # answers a state before the entry
    rig.tick()
    assert rig.core.state is BridgeState.SAFE
    rig.tick(cmd_for_last=True, hip=target(ff=1.0))  # answers the state of this (safe) tick
    out = rig.tick()
    assert rig.core.state is BridgeState.ACTIVE and out["hip"].torque_nm == pytest.approx(1.0)
    assert rig.events[-1][1] == "recovered" and rig.core.counters.recoveries == 1


def test_servo_fault_and_watchdog_timeout_latch_the_safe_state(servos: Servos) -> None:
    rig = Rig(servos)
    rig.core.on_controller_alive(True)
    rig.tick(cmd_for_last=True)
    rig.knee = reply(mode=int(Mode.FAULT), fault=33)
    rig.tick(cmd_for_last=True)
    assert rig.core.state is BridgeState.FAULTED
    kind, reason = rig.events[-1][1:]
    assert kind == "fault" and f"id {servos.knee.id}" in reason and "fault 33" in reason
    rig.knee = reply()
    for _ in range(5):
        out = rig.tick(cmd_for_last=True, hip=target(ff=1.0))  # fresh commands keep coming: still latched
    assert rig.core.state is BridgeState.FAULTED and out["hip"].torque_nm == 0.0  # damping at rest
    rig2 = Rig(servos)
    rig2.hip = reply(mode=int(Mode.TIMEOUT))
    rig2.tick()
    assert rig2.events[-1][1] == "fault" and "watchdog timeout" in rig2.events[-1][2]


def test_missing_reply_while_active_enters_safe(servos: Servos) -> None:
    rig = Rig(servos)
    rig.core.on_controller_alive(True)
    rig.tick(cmd_for_last=True)
    rig.tick(cmd_for_last=True)
    assert rig.core.state is BridgeState.ACTIVE
    state, events = rig.core.on_replies(None, rig.k * PERIOD)
    assert state is None and events[0].kind == "safe_state" and rig.core.counters.no_reply == 1


def test_joint_state_in_joint_units(servos: Servos) -> None:
    core = BridgeCore(servos, AuxEncoderSource(servos.pitch_encoder, servos.yaw_encoder), PERIOD)
    g = servos.knee.gear_ratio
    state, _ = core.on_replies({"hip": reply(pos_rev=0.25, vel_rps=-0.5, torque=1.0, ENCODER_1_POSITION=0.01,
                                             ENCODER_2_POSITION=-0.02, ENCODER_2_VELOCITY=0.1),
                                "knee": reply(pos_rev=-0.5, torque=-2.0)}, 7 * PERIOD)
    assert state is not None and (state.seq, state.stamp_ns) == (0, 7 * PERIOD)
    assert state.hip_pos_rad == pytest.approx(math.pi / 2 * servos.hip.sign / servos.hip.gear_ratio)
    assert state.hip_vel_radps == pytest.approx(-math.pi * servos.hip.sign / servos.hip.gear_ratio)
    assert state.knee_pos_rad == pytest.approx(-math.pi / g * servos.knee.sign)
    assert state.knee_tau_nm == pytest.approx(-2.0 * g * servos.knee.sign)
    assert state.pitch_pos_rad == pytest.approx(0.02 * math.pi)
    assert state.yaw_pos_rad == pytest.approx(-0.04 * math.pi) and state.yaw_vel_radps == pytest.approx(0.2 * math.pi)
    assert (state.hip_mode, state.knee_fault) == (int(Mode.POSITION), 0)
    info = core.info()
    assert info["state_idle"] == 1.0 and info["no_reply"] == 0.0
