"""Simulated moteus servos: real moteus frames in, moteus-parsable replies out, firmware semantics."""

from __future__ import annotations

import math

import moteus
import pytest
from moteus import multiplex as mp
from moteus.protocol import Mode, Register, parse_registers

from services.sim.servos import (
    Readout,
    ServoParams,
    SimServo,
    decode_request,
    encode_reply,
    encoder_rev,
    register_values,
)
from shared.joint_units import JointUnits

PARAMS = ServoParams(kp_nm_per_rev=50.0, kd_nms_per_rev=1.0, max_torque_nm=5.0, default_timeout_s=0.1,
                     stall_torque_nm=7.6, no_load_speed_rps=6.86)
IDS = frozenset({1, 9})


def controller(servo_id: int = 9, **kw: object) -> moteus.Controller:
    return moteus.Controller(id=servo_id, transport=object(), **kw)  # frames are only built, never sent


def frame(cmd: moteus.Command) -> tuple[int, bytes]:
    """(arbitration id, data) exactly as moteus.transport puts the command on the bus."""
    arb = cmd.destination | (0x8000 if cmd.reply_required else 0) | (cmd.source << 8) | (cmd.can_prefix << 16)
    return arb, bytes(cmd.data)


def apply(servo: SimServo, cmd: moteus.Command, now_s: float = 0.0, pos_rev: float = 0.0) -> None:
    req = decode_request(*frame(cmd), IDS)
    assert req is not None
    servo.write(req.writes, now_s, pos_rev)


def position(servo: SimServo, now_s: float = 0.0, pos_rev: float = 0.0, **kw: object) -> None:
    apply(servo, controller().make_position(**kw), now_s, pos_rev)


# ------------------------------------------------------------------------------------------- frames
def test_reply_to_a_moteus_query_parses_with_the_library() -> None:
    qr = moteus.QueryResolution()
    qr._extra = {Register.ENCODER_1_POSITION: mp.F32, Register.ENCODER_2_VELOCITY: mp.INT16}
    arb, data = frame(controller(query_resolution=qr).make_position(position=math.nan, feedforward_torque=0.5,
                                                                    query=True))
    req = decode_request(arb, data, IDS)
    assert req is not None and req.reply_wanted and req.servo_id == 9 and req.source == 0
    servo = SimServo(PARAMS)
    servo.write(req.writes, 0.0, 0.25)
    readout = Readout(0.25, -1.5, 0.5, {int(Register.ENCODER_1_POSITION): 0.0123,
                                        int(Register.ENCODER_2_VELOCITY): 0.75})
    values = parse_registers(encode_reply(req.query, register_values(servo, readout))).response
    assert values[Register.MODE] == Mode.POSITION
    assert values[Register.POSITION] == pytest.approx(0.25, abs=1e-6)
    assert values[Register.VELOCITY] == pytest.approx(-1.5, abs=1e-6)
    assert values[Register.TORQUE] == pytest.approx(0.5, abs=1e-6)
    assert values[Register.FAULT] == 0
    assert values[Register.ENCODER_1_POSITION] == pytest.approx(0.0123, abs=1e-6)
    assert values[Register.ENCODER_2_VELOCITY] == pytest.approx(0.75, abs=0.00025)  # INT16 resolution
    assert req.reply_id() == (9 << 8) | 0


def test_int16_query_override_uses_the_register_scaling() -> None:
    qr = moteus.QueryResolution()
    qr.position = qr.velocity = qr.torque = mp.INT16
    req = decode_request(*frame(controller(query_resolution=qr).make_query()), IDS)
    assert req is not None
    readout = Readout(1.23456, 2.5, -3.21, {})
    values = parse_registers(encode_reply(req.query, register_values(SimServo(PARAMS), readout))).response
    assert values[Register.POSITION] == pytest.approx(1.2346, abs=1e-4)
    assert values[Register.TORQUE] == pytest.approx(-3.21, abs=0.01)


def test_frames_for_other_ids_and_servo_replies_are_ignored() -> None:
    arb, data = frame(controller(servo_id=5).make_stop(query=True))
    assert decode_request(arb, data, IDS) is None
    assert decode_request((9 << 8) | 1, b"\x21\x00\x0a", IDS) is None  # a reply from servo 9 to "host" 1


def test_garbage_payload_raises_value_error() -> None:
    with pytest.raises(ValueError, match="bad moteus frame"):
        decode_request(0x8009, b"\x0f\xff\xff\xff\xff\xff", IDS)


# ------------------------------------------------------------------------------------------- control law
def test_pure_torque_command_gives_the_feedforward() -> None:
    servo = SimServo(PARAMS)
    position(servo, position=math.nan, kp_scale=0.0, kd_scale=0.0, feedforward_torque=1.25)
    assert servo.mode == Mode.POSITION
    assert servo.torque_nm(0.3, 0.0, 0.001) == pytest.approx(1.25)


def test_pd_law_with_scales_and_velocity_advance() -> None:
    servo = SimServo(PARAMS)
    position(servo, now_s=1.0, position=0.5, velocity=0.2, kp_scale=0.5, kd_scale=0.25, feedforward_torque=0.1,
             maximum_torque=100.0)
    tau = servo.torque_nm(0.48, 0.1, 1.05)
    expected = 50.0 * 0.5 * (0.5 + 0.2 * 0.05 - 0.48) + 1.0 * 0.25 * (0.2 - 0.1) + 0.1
    assert tau == pytest.approx(expected)


def test_nan_position_holds_the_position_at_the_command() -> None:
    servo = SimServo(PARAMS)
    position(servo, pos_rev=2.0, position=math.nan)  # kp_scale defaults to 1
    assert servo.torque_nm(2.0, 0.0, 0.001) == pytest.approx(0.0)
    assert servo.torque_nm(2.01, 0.0, 0.001) == pytest.approx(-50.0 * 0.01)


def test_torque_is_clipped_to_the_command_limit_and_the_configured_limit() -> None:
    servo = SimServo(PARAMS)
    position(servo, position=math.nan, kp_scale=0.0, kd_scale=0.0, feedforward_torque=3.0, maximum_torque=2.0)
    assert servo.torque_nm(0.0, 0.0, 0.0) == pytest.approx(2.0)
    position(servo, position=math.nan, kp_scale=0.0, kd_scale=0.0, feedforward_torque=-30.0, maximum_torque=20.0)
    assert servo.torque_nm(0.0, 0.0, 0.0) == pytest.approx(-PARAMS.max_torque_nm)


def test_a_negative_maximum_torque_allows_no_torque() -> None:
    servo = SimServo(PARAMS)
    position(servo, position=math.nan, kp_scale=0.0, kd_scale=0.0, feedforward_torque=1.0, maximum_torque=-1.0)
    assert servo.torque_nm(0.0, 0.0, 0.0) == 0.0


def test_torque_speed_line_limits_motoring_but_not_braking() -> None:
    servo = SimServo(PARAMS)
    position(servo, position=math.nan, kp_scale=0.0, kd_scale=0.0, feedforward_torque=5.0)
    cap = PARAMS.stall_torque_nm * (1.0 - 5.0 / PARAMS.no_load_speed_rps)
    assert servo.torque_nm(0.0, 5.0, 0.0) == pytest.approx(cap)  # pushing along the motion
    assert servo.torque_nm(0.0, -5.0, 0.0) == pytest.approx(5.0)  # braking: full torque
    assert servo.torque_nm(0.0, 8.0, 0.0) == 0.0  # beyond the no-load speed


def test_unwritten_registers_reset_to_defaults_on_each_position_command() -> None:
    servo = SimServo(PARAMS)
    position(servo, position=math.nan, kp_scale=0.0, kd_scale=0.0, feedforward_torque=1.0)
    position(servo, pos_rev=0.0, position=0.1)  # no kp/kd scale, no feedforward: defaults 1, 1, 0
    assert servo.torque_nm(0.0, 0.0, 0.0) == pytest.approx(50.0 * 0.1)


# ------------------------------------------------------------------------------------------- watchdog, faults
def test_watchdog_from_the_command_register() -> None:
    servo = SimServo(PARAMS)
    position(servo, now_s=1.0, position=math.nan, kp_scale=0.0, kd_scale=0.0, feedforward_torque=1.0,
             watchdog_timeout=0.05)
    assert servo.torque_nm(0.0, 0.0, 1.049) == pytest.approx(1.0)
    servo.torque_nm(0.0, 0.0, 1.051)
    assert servo.mode == Mode.TIMEOUT
    assert servo.torque_nm(0.0, 2.0, 1.06) == pytest.approx(-PARAMS.kd_nms_per_rev * 2.0)  # damps


def test_watchdog_default_and_disabled() -> None:
    servo = SimServo(PARAMS)
    position(servo, position=math.nan, watchdog_timeout=0.0)  # 0 = the configured default (0.1 s)
    servo.check_watchdog(0.099)
    assert servo.mode == Mode.POSITION
    servo.check_watchdog(0.101)
    assert servo.mode == Mode.TIMEOUT
    never = SimServo(PARAMS)
    position(never, position=math.nan, watchdog_timeout=math.nan)
    never.check_watchdog(1e6)
    assert never.mode == Mode.POSITION


def test_timeout_latches_until_stopped() -> None:
    servo = SimServo(PARAMS)
    position(servo, position=math.nan, watchdog_timeout=0.01)
    servo.check_watchdog(0.02)
    position(servo, now_s=0.03, position=math.nan)
    assert servo.mode == Mode.TIMEOUT and servo.refused == 1
    apply(servo, controller().make_stop(), 0.04)
    assert servo.mode == Mode.STOPPED
    position(servo, now_s=0.05, position=math.nan)
    assert servo.mode == Mode.POSITION


def test_injected_fault_zero_torque_reported_and_cleared_by_stop() -> None:
    servo = SimServo(PARAMS)
    position(servo, position=math.nan, kp_scale=0.0, feedforward_torque=2.0)
    servo.inject_fault(33)
    assert (servo.mode, servo.fault) == (Mode.FAULT, 33)
    assert servo.torque_nm(0.0, 0.0, 0.0) == 0.0
    req = decode_request(*frame(controller().make_query()), IDS)
    assert req is not None
    values = parse_registers(encode_reply(req.query, register_values(servo, Readout(0, 0, 0, {})))).response
    assert (values[Register.MODE], values[Register.FAULT]) == (Mode.FAULT, 33)
    position(servo, position=math.nan)
    assert servo.mode == Mode.FAULT
    apply(servo, controller().make_stop())
    assert (servo.mode, servo.fault) == (Mode.STOPPED, 0)


def test_unsupported_mode_is_counted_and_ignored() -> None:
    servo = SimServo(PARAMS)
    apply(servo, controller().make_current(q_A=1.0, d_A=0.0))
    assert servo.mode == Mode.STOPPED and servo.unsupported == 1


# ------------------------------------------------------------------------------------------- units
@pytest.mark.parametrize(("gear", "sign", "zero"), [(1.0, 1, 0.0), (2.0, -1, 0.3)])
def test_joint_units_follow_the_bridge_convention(gear: float, sign: int, zero: float) -> None:
    u = JointUnits(gear, sign, zero)
    q = 0.7
    assert u.servo_rev(q) == pytest.approx((sign * gear * q + zero) / (2 * math.pi))
    assert u.servo_rps(q) == pytest.approx(sign * gear * q / (2 * math.pi))
    assert u.joint_torque(1.5) == pytest.approx(sign * gear * 1.5)
    assert encoder_rev(q, sign, zero) == pytest.approx((sign * q + zero) / (2 * math.pi))
