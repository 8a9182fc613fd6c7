"""The pure stepping core: lockstep bookkeeping, servo physics through real moteus frames, determinism."""

from __future__ import annotations

import math

import moteus
import pytest
from moteus.protocol import Mode, Register, parse_registers

from services.sim.core import HIP, KNEE, SimCore
from services.sim.model import encoders_from_pose
from shared.config import load_course, load_robot

ROBOT = load_robot()
HIP_ID, KNEE_ID = ROBOT.servos.hip.id, ROBOT.servos.knee.id
QR = moteus.QueryResolution()
QR._extra = dict.fromkeys((Register.ENCODER_1_POSITION, Register.ENCODER_1_VELOCITY, Register.ENCODER_2_POSITION,
                           Register.ENCODER_2_VELOCITY), moteus.F32)
CTRL = {sid: moteus.Controller(id=sid, transport=object(), query_resolution=QR) for sid in (HIP_ID, KNEE_ID)}


def send(core: SimCore, cmd: moteus.Command) -> dict[int, float] | None:
    """One frame through the core; the parsed reply values (None if no reply)."""
    arb = cmd.destination | (0x8000 if cmd.reply_required else 0) | (cmd.source << 8)
    reply = core.handle_frame(arb, bytes(cmd.data))
    if reply is None:
        return None
    assert reply.arbitration_id == (cmd.destination << 8) | cmd.source
    return dict(parse_registers(reply.data).response)


def torque_cmd(sid: int, joint_nm: float, watchdog_s: float = 0.1) -> moteus.Command:
    servo = ROBOT.servos.hip if sid == HIP_ID else ROBOT.servos.knee
    return CTRL[sid].make_position(position=math.nan, kp_scale=0.0, kd_scale=0.0,
                                   feedforward_torque=servo.sign * joint_nm / servo.gear_ratio,
                                   maximum_torque=ROBOT.servos.torque_limit_nm / servo.gear_ratio,
                                   watchdog_timeout=watchdog_s, query=True)


def tick(core: SimCore, hip_nm: float, knee_nm: float) -> dict[int, dict[int, float] | None]:
    replies = {HIP_ID: send(core, torque_cmd(HIP_ID, hip_nm)), KNEE_ID: send(core, torque_cmd(KNEE_ID, knee_nm))}
    assert core.all_commanded
    core.step()
    return replies


def test_lockstep_advances_only_after_every_servo_had_its_frame() -> None:
    core = SimCore(ROBOT)
    send(core, CTRL[HIP_ID].make_query())
    assert not core.all_commanded
    send(core, CTRL[HIP_ID].make_query())
    assert not core.all_commanded
    send(core, CTRL[KNEE_ID].make_query())
    assert core.all_commanded
    core.step()
    assert not core.all_commanded
    assert core.tick == 1 and core.time_ns == round(1e9 / ROBOT.sim.rate_hz)


def test_replies_carry_joint_state_and_boom_encoders_in_servo_units() -> None:
    core = SimCore(ROBOT, load_course())
    for _ in range(50):
        tick(core, 0.2, 1.0)
    hip, knee = (send(core, CTRL[s].make_query()) for s in (HIP_ID, KNEE_ID))
    assert hip is not None and knee is not None
    d, truth = core.data, core.truth()
    two_pi = 2.0 * math.pi
    assert hip[Register.POSITION] == pytest.approx(d.qpos[HIP] / two_pi, abs=1e-6)
    assert knee[Register.POSITION] == pytest.approx(ROBOT.servos.knee.gear_ratio * d.qpos[KNEE] / two_pi, abs=1e-6)
    assert knee[Register.VELOCITY] == pytest.approx(ROBOT.servos.knee.gear_ratio * d.qvel[KNEE] / two_pi, abs=1e-5)
    assert knee[Register.TORQUE] == pytest.approx(1.0 / ROBOT.servos.knee.gear_ratio, abs=1e-6)
    pitch_pos, yaw_pos = encoders_from_pose(ROBOT, d.qpos[0], d.qpos[1])
    assert (pitch_pos, yaw_pos) == pytest.approx((truth.pitch_pos_rad, truth.yaw_pos_rad))
    boom = {1: hip[Register.ENCODER_1_POSITION], 2: hip[Register.ENCODER_2_POSITION]}
    assert two_pi * boom[ROBOT.servos.pitch_encoder.aux] == pytest.approx(pitch_pos, abs=1e-6)
    assert two_pi * boom[ROBOT.servos.yaw_encoder.aux] == pytest.approx(yaw_pos, abs=1e-6)
    assert two_pi * hip[Register.ENCODER_1_VELOCITY] == pytest.approx(-d.qvel[1], abs=1e-5)  # pitch: + = hip up


def test_torque_over_the_limit_is_clipped_in_the_physics() -> None:
    core = SimCore(ROBOT)
    reply = send(core, torque_cmd(KNEE_ID, 25.0))
    assert reply is not None
    limit = ROBOT.servos.torque_limit_nm
    assert reply[Register.TORQUE] * ROBOT.servos.knee.gear_ratio == pytest.approx(limit)
    send(core, torque_cmd(HIP_ID, 0.0))
    core.step()
    assert 0.0 < core.data.qfrc_applied[KNEE] <= limit + 1e-9


def test_gear_ratio_scales_the_joint_torque() -> None:
    core = SimCore(ROBOT)
    tick(core, 0.0, 3.0)
    knee = send(core, CTRL[KNEE_ID].make_query())
    assert knee is not None
    assert knee[Register.TORQUE] * ROBOT.servos.knee.gear_ratio == pytest.approx(core.data.qfrc_applied[KNEE])


def test_servo_watchdog_fires_in_sim_time() -> None:
    core = SimCore(ROBOT)
    send(core, torque_cmd(HIP_ID, 0.5, watchdog_s=0.02))
    send(core, torque_cmd(KNEE_ID, 0.5, watchdog_s=0.02))
    steps = round(0.02 * ROBOT.sim.rate_hz)
    for _ in range(steps - 1):
        core.step()
    assert core.servos[HIP_ID].mode == Mode.POSITION
    core.step()
    core.step()
    assert core.servos[HIP_ID].mode == Mode.TIMEOUT and core.servos[KNEE_ID].mode == Mode.TIMEOUT
    reply = send(core, CTRL[HIP_ID].make_query())
    assert reply is not None and reply[Register.MODE] == Mode.TIMEOUT


def test_injected_fault_is_visible_to_the_bridge() -> None:
    core = SimCore(ROBOT)
    tick(core, 0.0, 1.0)
    assert core.inject_fault(KNEE_ID, 39)
    assert not core.inject_fault(77, 39)
    knee = send(core, torque_cmd(KNEE_ID, 1.0))
    assert knee is not None and (knee[Register.MODE], knee[Register.FAULT]) == (Mode.FAULT, 39)
    assert knee[Register.TORQUE] == 0.0


def test_bad_frames_raise_value_error_and_change_nothing() -> None:
    core = SimCore(ROBOT)
    before = core.servos[HIP_ID].mode
    with pytest.raises(ValueError):
        core.handle_frame(0x8000 | HIP_ID, b"\x0f\xff\xff\xff\xff\xff")
    assert core.servos[HIP_ID].mode == before and not core.all_commanded


def test_two_runs_with_the_same_frames_are_identical() -> None:
    def run() -> list[bytes]:
        core = SimCore(ROBOT, load_course())
        out = []
        for k in range(400):
            hip, knee = 0.3 * math.sin(k / 40.0), 4.0 if 100 <= k < 130 else -0.5
            for sid, nm in ((HIP_ID, hip), (KNEE_ID, knee)):
                cmd = torque_cmd(sid, nm)
                reply = core.handle_frame(cmd.destination | 0x8000, bytes(cmd.data))
                assert reply is not None
                out.append(reply.data)
            core.step()
            out.append(repr(core.truth()).encode())
        return out

    first, second = run(), run()
    assert first == second
    assert len(set(first[2::3])) > 300  # the runs really moved


def test_real_time_stepping_answers_a_frame_with_the_state_of_now() -> None:
    """Real time: the sim steps physics up to the frame's arrival (step_substeps), so a frame mid-tick gets the
    state of that moment and its command acts from then on; a tick stepped in pieces is the tick stepped whole."""
    whole, pieces = SimCore(ROBOT), SimCore(ROBOT)
    for core in (whole, pieces):
        send(core, torque_cmd(HIP_ID, 2.0))
        send(core, torque_cmd(KNEE_ID, -3.0))
    whole.step()
    n = pieces.substeps
    assert not pieces.step_substeps(n // 2)
    assert pieces.tick == 0 and pieces.time_ns == (n // 2) * pieces.substep_ns
    mid = send(pieces, CTRL[KNEE_ID].make_query())  # a query mid-tick: the state of now, not of the tick's start
    start = send(SimCore(ROBOT), CTRL[KNEE_ID].make_query())
    assert mid is not None and start is not None
    assert mid[int(Register.VELOCITY)] != start[int(Register.VELOCITY)]
    assert pieces.step_substeps(n)  # at most to the end of this tick
    assert pieces.tick == 1 and pieces.substep_in_tick == 0 and pieces.time_ns == whole.time_ns
    assert pieces.data.qpos.tolist() == whole.data.qpos.tolist()
    assert pieces.data.qvel.tolist() == whole.data.qvel.tolist()
