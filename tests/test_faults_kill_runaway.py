"""The real-time runaway (issue 16) is caught by the bridge's divergence guard within 0.5 s, then SAFE and latched.

Injected with ``--set control.fault_flip_torque=true``: the controller negates every torque it commands at the state
it answers (positive feedback on position and velocity).  In real time (``hopper run --realtime --robot sim_rt``) the
leg flails at +-40 rad/s -- joint speeds whose sign changes too often to stay over ``max_joint_speed_radps`` for
``guard_persist_s`` (one of three runs went 4.5 s uncaught before the joint range check) -- and spins past any angle a
course uses; the guard's joint ranges catch that."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
from moteus.protocol import Mode, Register

from hopper_cli import faults, hardware
from services.controller.command import flipped, limited_command
from services.motor_bridge.core import BridgeCore, BridgeState, NoEncoderSource, ServoReply
from shared import messages as m
from shared.config import CONFIG_DIR, Safety, load_robot
from shared.errors import ConfigError
from shared.joint_units import JointUnits
from shared.typed_config import override

GUARD_BOUND_S = 0.5  # issue 16: the runaway caught within 0.5 s


def test_flipped_negates_the_pd_torque_at_the_measured_state() -> None:
    t = m.JointTarget(q_des_rad=1.2, qd_des_radps=0.5, kp_nm_per_rad=20.0, kd_nms_per_rad=0.4, tau_ff_nm=0.7)
    f = flipped(t, 0.9, -2.0)
    assert f.torque_nm(0.9, -2.0) == pytest.approx(-t.torque_nm(0.9, -2.0))
    assert (f.kp_nm_per_rad, f.kd_nms_per_rad) == (20.0, 0.4)  # the bridge refuses negative gains
    cmd = limited_command("STAGING", 0, t, t, q=(0.9, 0.9), qd=(-2.0, -2.0), limit_nm=100.0, flip=True)
    assert cmd.hip.torque_nm(0.9, -2.0) == pytest.approx(-t.torque_nm(0.9, -2.0))
    nan = limited_command("STAGING", 0, t, t, q=(math.nan, 0.9), qd=(-2.0, -2.0), limit_nm=100.0, flip=True)
    assert nan.hip == t  # no measurement: nothing to mirror about


def test_fault_injection_is_refused_on_the_rig_and_ranges_are_checked() -> None:
    thesis = load_robot(CONFIG_DIR / "robots" / "thesis_leg_v2.toml")
    rig = dataclasses.replace(thesis, servos=dataclasses.replace(thesis.servos, interface="fdcanusb"))
    hardware.check(rig, [], rehearsal=False)
    flip = override(rig, "control.fault_flip_torque", "true")
    with pytest.raises(ConfigError, match="fault_flip_torque"):
        hardware.check(flip, [], rehearsal=False)
    for bad in ((0.5, -0.5), (-30.0, 1.0), (math.nan, 1.0)):
        with pytest.raises(ConfigError, match="knee_range_rad"):
            Safety(knee_range_rad=bad).validate()


def test_guard_catches_a_flail_whose_speed_never_stays_over_the_limit() -> None:
    """The flail of a flipped-torque run (bench/faults.py --runaway, the run the speed checks missed for 4.5 s):
    joints swinging +-40 rad/s at 5 Hz (under max_joint_speed_radps at every sample) while the hip winds forward past
    2.5 rad and the knee folds past -3.3 rad within 0.2 s.  Caught by the joint ranges within 0.5 s, then SAFE."""
    robot = load_robot(CONFIG_DIR / "robots" / "sim_rt.toml")
    period = round(1e9 / robot.control.rate_hz)
    core = BridgeCore(robot.servos, NoEncoderSource(), period, robot.safety)
    units = {name: JointUnits.from_config(getattr(robot.servos, name)) for name in ("hip", "knee")}

    def reply(name: str, q: float, qd: float) -> ServoReply:
        u = units[name]
        return ServoReply.from_values({Register.MODE: int(Mode.POSITION), Register.POSITION: u.servo_rev(q),
                                       Register.VELOCITY: u.servo_rps(qd), Register.TORQUE: 0.0, Register.FAULT: 0})

    core.on_controller_alive(True)
    core.on_arm(m.ArmRequest(stamp_ns=0, seq=0, operator="test", controller_session="", reason="test"))
    target = m.JointTarget(q_des_rad=1.4, qd_des_radps=0.0, kp_nm_per_rad=5.0, kd_nms_per_rad=0.1, tau_ff_nm=0.0)
    k, onset = 0, 20
    while core.armed and k < onset + 1000:
        t = max(0, k - onset) * period * 1e-9
        swing = 40.0 * math.sin(2 * math.pi * 5.0 * t) if k >= onset else 0.0
        hip, knee = 1.44 + min(t / 0.2, 1.0) * 4.0, -2.14 - min(t / 0.2, 1.0) * 4.0
        assert abs(swing) < robot.safety.max_joint_speed_radps
        core.step(k * period)
        state, _ = core.on_replies({"hip": reply("hip", hip, swing), "knee": reply("knee", knee, -swing)}, k * period)
        assert state is not None
        core.on_command(m.JointCommand(stamp_ns=0, seq=k, hip=target, knee=target, state="STAGING", jump=0,
                                       source_seq=state.seq, session="s"))
        k += 1
    trip_s = (k - onset) * period * 1e-9
    assert not core.armed and trip_s <= GUARD_BOUND_S, f"guard tripped after {trip_s:.3f} s"
    assert "outside its range" in core.latch_reason, core.latch_reason
    core.step(k * period)
    assert core.state is BridgeState.SAFE


@pytest.mark.slow
def test_realtime_runaway_is_caught_within_half_a_second_then_safe_and_latched(tmp_path: Path) -> None:
    """``hopper run --realtime --robot sim_rt --course course0 --set control.fault_flip_torque=true``: from the arm
    (the flipped loop's first torque) to the guard's latch on the bridge's clock, then a safe state and no arm or
    recovery until the end; ``hopper run`` fails naming the latch."""
    res = faults.runaway_run("realtime", tmp_path)
    err = (tmp_path / "run.stderr").read_text()
    print(res)
    assert res.rc == 1 and "Traceback" not in err, err[-3000:]
    assert "latched its safe state: divergence guard" in res.message, res.message
    assert 0.0 < res.armed_to_trip_s <= GUARD_BOUND_S, res
    assert res.safe_after and res.stayed_latched, res


def test_a_late_repeat_of_an_honoured_arm_never_re_arms_after_a_latch() -> None:
    """The operator re-sends its arm until the bridge answers (shared/arming.py); on a loaded box a repeat arrived a
    second late, after the guard had latched, and re-armed the runaway (a real-time run of this file's slow test).
    Each request keeps its first stamp: the bridge honours it once; a new request arms again."""
    robot = load_robot(CONFIG_DIR / "robots" / "sim_rt.toml")
    core = BridgeCore(robot.servos, NoEncoderSource(), round(1e9 / robot.control.rate_hz), robot.safety)

    def arm(stamp_ns: int, seq: int) -> str:
        return core.on_arm(m.ArmRequest(stamp_ns=stamp_ns, seq=seq, operator="hopper run", controller_session="",
                                        reason="go")).kind

    assert arm(1000, 0) == "armed" and arm(1000, 1) == "armed" and core.armed  # a quick repeat: still armed
    core.latch("divergence guard: test")
    assert arm(1000, 2) == "arm_refused" and not core.armed  # the late repeat
    assert core.counters.arm_refusals == 1
    assert arm(5000, 0) == "armed" and core.armed  # the operator's new arm
