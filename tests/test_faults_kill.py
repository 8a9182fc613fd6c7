"""Faults end safe, fast (issue 16): when the bridge or the router dies, nothing commands the servos any more and
only their own watchdog ends the torque; it is set with every command, so it trips within 50 ms of the last frame.
A process kill per clock mode (the rest of the matrix: ``bench/faults.py``): the router in lockstep (the servo
watchdog, in sim time) and the controller in real time (the bridge's damping, in wall time); ``hopper run`` names
the dead service (a killed router was reported as whichever liveliness token went first)."""

from __future__ import annotations

from pathlib import Path

import moteus
import pytest
from moteus.protocol import Mode

from hopper_cli import faults
from services.motor_bridge.core import ServoCommand
from services.motor_bridge.moteus_io import command_frame
from services.sim.servos import ServoParams, SimServo, decode_request
from shared.config import CONFIG_DIR, load_robot
from shared.errors import HopperError

LAST_GOOD_TO_SAFE_S = 0.05  # issue 16: zero torque or damping within 50 ms of the last good command


@pytest.mark.parametrize("robot_file", ["thesis_leg_v2", "sim_tuned"])
def test_servo_watchdog_damps_within_50_ms_of_the_bridges_last_frame(robot_file: str) -> None:
    """The bridge's own frame (moteus_io.command_frame, with servos.watchdog_timeout_s) into a simulated moteus: it
    holds the commanded torque until the watchdog, then damps (mode TIMEOUT); checked on the sim's 2 ms ticks,
    the clock of both clock modes' servos (lockstep: sim time; realtime: the sim runs on the wall clock)."""
    robot = load_robot(CONFIG_DIR / "robots" / f"{robot_file}.toml")
    sim = robot.sim
    servo = SimServo(ServoParams(kp_nm_per_rev=sim.servo_kp_nm_per_rev, kd_nms_per_rev=sim.servo_kd_nms_per_rev,
                                 max_torque_nm=robot.servos.torque_limit_nm, default_timeout_s=sim.servo_watchdog_s,
                                 stall_torque_nm=sim.servo_stall_torque_nm,
                                 no_load_speed_rps=sim.servo_no_load_speed_rps))
    ctl = moteus.Controller(id=robot.servos.hip.id, transport=object())
    cmd = command_frame(ctl, ServoCommand(stop=False, torque_nm=-5.19, max_torque_nm=10.0),
                        robot.servos.watchdog_timeout_s)
    arb = cmd.destination | (0x8000 if cmd.reply_required else 0) | (cmd.source << 8) | (cmd.can_prefix << 16)
    req = decode_request(arb, bytes(cmd.data), frozenset({robot.servos.hip.id}))
    assert req is not None
    t_last = 10.0
    servo.write(req.writes, t_last, 0.0)  # the last good command: hip -5.19 Nm, as in the run
    period = 1.0 / sim.rate_hz
    k = 0
    while servo.mode != Mode.TIMEOUT:
        k += 1
        tau = servo.torque_nm(0.0, 0.0, t_last + k * period)  # the leg at rest: damping gives 0 Nm
        assert k * period <= LAST_GOOD_TO_SAFE_S, f"torque {tau} Nm still on {k * period * 1e3:.0f} ms after"
    assert k * period <= LAST_GOOD_TO_SAFE_S and servo.torque_nm(0.0, 0.0, t_last + (k + 1) * period) == 0.0
    assert servo.torque_nm(0.0, 1.0, t_last + (k + 2) * period) == pytest.approx(-sim.servo_kd_nms_per_rev)
    print(f"{robot_file}: damping {k * period * 1e3:.0f} ms after the last frame "
          f"(watchdog {robot.servos.watchdog_timeout_s * 1e3:.0f} ms)")


def _kill_when_reached(service: str, clock: str, tmp_path: Path, at: str, attempts: int = 2) -> faults.Outcome:
    """``faults.kill_run``, once more if the run ended before the kill point: on a loaded 2-core box a real-time run
    sometimes latches (5 stale-command safe states) before its first push, or its start-up times out -- a run that
    never got to the fault."""
    for i in range(attempts):
        try:
            return faults.kill_run(service, clock, tmp_path / f"run{i}", at=at)
        except HopperError as exc:
            if not ("never entered" in str(exc) or "before its stack was up" in str(exc)) or i == attempts - 1:
                raise
            print(f"attempt {i + 1}: {exc}")
    raise AssertionError("unreachable")


@pytest.mark.slow
def test_killed_router_is_named_by_hopper_run(tmp_path: Path) -> None:
    """Lockstep, the router SIGKILLed in the push of jump 2: the CAN path dies with it, so only the servos' own
    watchdog ends the torque: within 50 ms of sim time after their last frame (the sim runs on at once when the bridge's
    token goes, instead of freezing with the torque on); ``hopper run`` names the router."""
    res = faults.kill_run("router", "lockstep", tmp_path, at="EXERTION:2")
    err = (tmp_path / "run.stderr").read_text()
    print(faults.table([res]))
    assert res.rc == 1 and "Traceback" not in err, err[-3000:]
    last = err.strip().splitlines()[-1]
    assert last.startswith("hopper run: FAILED:") and "the router died" in last and "code -9" in last, last
    assert res.safe.startswith("servo watchdog"), res.safe
    assert 0 < res.last_good_to_safe_ms <= LAST_GOOD_TO_SAFE_S * 1e3, res


@pytest.mark.slow
def test_killed_controller_in_real_time_damps_within_50_ms(tmp_path: Path) -> None:
    """Real time (sim_rt), the controller SIGKILLed 0.3 s after the arm (staging, the loop commanding; a later point
    is not reached reliably on a loaded box, where real-time runs still latch on stale commands): the bridge damps
    (its safe state, latched: a new controller needs an arm) within 50 ms of wall time after the last good command,
    and ``hopper run`` names the controller.  Measured on the bridge's clock: its safe-state event against the joint
    state the last command answered (run.mcap)."""
    res = _kill_when_reached("controller", "realtime", tmp_path, at="ARMED:300")
    err = (Path(res.out) / "run.stderr").read_text()
    print(faults.table([res]))
    assert res.rc == 1 and "Traceback" not in err, err[-3000:]
    assert res.message.startswith("hopper run: FAILED:") and res.names_service, res.message
    assert res.safe.startswith(("bridge safe_state (damping)", "bridge latched (damping)")), res.safe
    assert 0 < res.last_good_to_safe_ms <= LAST_GOOD_TO_SAFE_S * 1e3, res


def test_kill_points_parse_and_bad_ones_name_the_value() -> None:
    assert faults.parse_at("EXERTION:2") == ("EXERTION", 2)
    assert faults.parse_at("FLIGHT") == ("FLIGHT", 1)
    assert faults.parse_at("ARMED") == ("ARMED", 300) and faults.parse_at("ARMED:50") == ("ARMED", 50)
    for bad in ("JUMPING", "FLIGHT:0", "FLIGHT:x", "ARMED:soon"):
        with pytest.raises(HopperError, match=bad.split(":")[0]):
            faults.parse_at(bad)
    with pytest.raises(HopperError, match="unknown service"):
        faults.kill_run("nobody", "lockstep", Path("/nonexistent"))
